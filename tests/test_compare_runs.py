"""bench/compare_runs.py: variants from several --out folders, relative to the first, on hand-written runs."""
import importlib.util
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).parents[1] / "bench"


@pytest.fixture(scope="module")
def compare_runs():
    sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location("compare_runs", BENCH / "compare_runs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_run(folder: Path, rows):
    folder.mkdir(parents=True)
    lines = ["epoch,env_steps,return_mean,cumulative_failures,buffer_size,danger_visits"]
    lines += [f"{i + 1},{steps},{ret},{failures},0,{visits}" for i, (steps, ret, failures, visits) in enumerate(rows)]
    (folder / "metrics.csv").write_text("\n".join(lines) + "\n")


def test_variants_are_relative_to_the_first_with_exact_figures(tmp_path, compare_runs):
    for seed, (ppo_failures, shield_failures) in enumerate([(100, 40), (120, 60)]):
        write_run(tmp_path / "a" / f"goal_nav-ppo-s{seed}", [(100, 1.0, ppo_failures // 2, 10), (200, 3.0, ppo_failures, 10)])
        write_run(tmp_path / "b" / f"goal_nav-ppo_buffer-s{seed}", [(100, 1.0, 10, 30), (200, 2.4, shield_failures, 30)])
    rows = compare_runs.compare("goal_nav", [("PPO", tmp_path / "a", "ppo"), ("shield", tmp_path / "b", "ppo_buffer"),
                                             ("absent", tmp_path / "c", "ppo_buffer")], [0, 1], 200, 0, 1)
    assert list(rows) == ["PPO", "shield"]  # a variant without the task's runs is left out
    assert rows["shield"]["relative_failures"] == pytest.approx(50 / 110)
    assert rows["shield"]["relative_return"] == pytest.approx(2.4 / 3.0)
    assert rows["shield"]["failures_per_visit"] == pytest.approx(100 / 120)  # 2 runs x 2 epochs x 30 visits
    assert rows["PPO"]["relative_failures"] == 1.0


def test_an_unfinished_run_and_a_bad_variant_are_refused(tmp_path, compare_runs, capsys):
    write_run(tmp_path / "a" / "goal_nav-ppo-s0", [(100, 1.0, 5, 1)])
    assert compare_runs.main(["--tasks", "goal_nav", "--seeds", "0", "--steps", "200",
                              "--variant", f"PPO={tmp_path / 'a'}:ppo"]) == 2
    assert capsys.readouterr().err.strip().endswith("goal_nav-ppo-s0: not finished (100 of 200 env steps)")
    assert compare_runs.main(["--tasks", "goal_nav", "--variant", "PPO"]) == 2
    assert capsys.readouterr().err.strip() == "compare_runs: --variant must be LABEL=FOLDER:ALGO, got 'PPO'"


@pytest.mark.parametrize("value, base, expected", [(9.0, 10.0, 0.9), (-400.0, -360.0, 0.9), (-300.0, -360.0, 1.2),
                                                   (1.0, -2.0, None), (1.0, 0.0, None)])
def test_the_return_ratio_is_higher_is_better_for_negative_returns(compare_runs, value, base, expected):
    assert compare_runs.return_ratio(value, base) == (pytest.approx(expected) if expected is not None else None)
