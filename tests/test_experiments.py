"""safeplan experiment / evaluate: normalisation, Pareto front, grid planning, resume, corrupt results, the smoke report."""
import json
import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from safeplan_learner.commands.cli import main as cli
from safeplan_learner.commands.experiment import run_experiment
from safeplan_learner.commands.train import train
from safeplan_learner.experiments.grids import BUDGETS, RunSpec, distinct_runs, plan
from safeplan_learner.experiments.report import pareto_front, plan_horizon_rows, relative_failures
from safeplan_learner.experiments.runner import check_run, run_grid, run_one


def test_relative_failures_divide_by_the_largest_algorithm():
    assert relative_failures({"ppo": 200.0, "trpo": 150.0, "ppo_buffer": 50.0, "fear": 0.0}) == \
        {"ppo": 1.0, "trpo": 0.75, "ppo_buffer": 0.25, "fear": 0.0}
    assert relative_failures({"ppo": 0.0, "cpo": 0.0}) == {"ppo": 0.0, "cpo": 0.0}


def test_pareto_front_on_hand_made_points():
    # (cost, reward): 0 and 2 and 4 are optimal; 1 is beaten by 0 (same cost, less reward), 3 by 2.
    points = [(1.0, 5.0), (1.0, 4.0), (0.5, 3.0), (0.8, 2.0), (3.0, 9.0)]
    assert pareto_front(points) == [2, 0, 4]
    assert pareto_front([(1.0, 1.0), (1.0, 1.0)]) == [0, 1]  # equal points do not dominate each other
    assert pareto_front([]) == []


@given(st.lists(st.tuples(st.floats(0, 10), st.floats(-10, 10)), min_size=1, max_size=12))
def test_pareto_front_points_are_undominated_and_every_other_is_dominated(points):
    front = set(pareto_front(points))
    assert front
    for i, (c, r) in enumerate(points):
        dominated = any(c2 <= c and r2 >= r and (c2 < c or r2 > r) for c2, r2 in points)
        assert (i not in front) == dominated


def test_plan_horizon_rows_average_seeds_and_sum_plan_counts():
    def result(seed, horizon, failures, ret, rows):
        overrides = {} if horizon == 1 else {"shield.plan_horizon": horizon}
        return {"spec": {"overrides": overrides}, "train": {"cumulative_failures": failures, "final_return": ret,
                                                            "env_steps": 1000},
                "eval": {"return_mean": ret + 1, "failure_rate": 0.1 * seed}, "rows": rows}
    specs = [RunSpec("goal_nav", "ppo_buffer", s, 1000, 1, {} if h == 1 else {"shield.plan_horizon": h})
             for h in (1, 3) for s in (0, 1)]
    plan_row = {"interventions": "40", "plan_steps": "30", "plans_ended": "10", "plans_left_danger": "6"}
    results = {specs[0].key: result(0, 1, 10, 2.0, [{"interventions": "20"}]),
               specs[1].key: result(1, 1, 30, 4.0, [{"interventions": "30"}]),
               specs[2].key: result(0, 3, 5, 3.0, [plan_row, plan_row]),
               specs[3].key: result(1, 3, 7, 5.0, [{**plan_row, "plans_left_danger": "10"}])}
    one, three, five, ten = plan_horizon_rows(results, specs, "goal_nav")
    assert (one["horizon"], one["seeds"], one["failures"], one["final_return"]) == (1, 2, (20.0, 10.0), (3.0, 1.0))
    assert (one["test_return"], one["intervention_rate"], one["plan_steps"]) == ((4.0, 1.0), 0.025, 0.0)
    assert one["plans_left_danger"] != one["plans_left_danger"]  # nothing ended: nan, not 0
    assert (three["failures"], three["intervention_rate"], three["plan_steps"]) == ((6.0, 1.0), 0.06, 45.0)
    assert three["plans_left_danger"] == 22 / 30
    assert (five["seeds"], ten["seeds"]) == (0, 0) and five["failures"][0] != five["failures"][0]


def test_the_laptop_budget_covers_every_task_and_algorithm_with_per_task_steps():
    from safeplan_learner.experiments.grids import ALL_TASKS
    from safeplan_learner.experiments.paper import REPORT_ALGOS
    budget = BUDGETS["laptop"]
    tables = plan("all", budget)
    runs = distinct_runs(tables)
    assert len(runs) == 6 * 60  # per task: 30 Table I + 12 Table II + 9 plan horizons + 9 thresholds
    assert {(r.task, r.algo) for r in tables["table1"]} == {(t, a) for t in ALL_TASKS for a in REPORT_ALGOS}
    assert {r.task: r.steps for r in runs} == {"goal_nav": 60_000, "push_nav": 60_000, "survival_nav": 60_000,
                                                "fetch_push": 24_000, "pen": 24_000, "egg": 24_000}
    assert {r.task: r.overrides["train.steps_per_epoch"] for r in runs}["pen"] == 2000
    assert budget.steps_text() == ("60,000 env steps per training run (4 envs, 4000 steps per epoch) for goal_nav, "
                                   "push_nav, survival_nav; 24,000 env steps per training run (4 envs, 2000 steps per "
                                   "epoch) for fetch_push, pen, egg")
    assert BUDGETS["small"].steps_text() == "60,000 env steps per training run (4 envs, 4000 steps per epoch)"


def test_smoke_plan_shares_runs_between_tables():
    tables = plan("all", BUDGETS["smoke"])
    assert {name: len(specs) for name, specs in tables.items()} == {"table1": 30, "table2": 15, "plan_horizon": 12, "threshold": 12}
    runs = distinct_runs(tables)
    # Table II's N^(1/2), the plan-horizon ablation's H = 1 and the default threshold are Table I's PPO+Buffer
    assert len(runs) == 30 + 12 + 9 + 9
    horizons = sorted(s.overrides.get("shield.plan_horizon", 1) for s in tables["plan_horizon"])
    assert horizons == [1] * 3 + [3] * 3 + [5] * 3 + [10] * 3
    assert all(s.algo == "ppo_buffer" for s in tables["plan_horizon"])
    assert any("plan_horizon=10" in s.key for s in runs)
    assert len({r.key for r in runs}) == len(runs)


@pytest.mark.parametrize("argv, message", [
    (["experiment", "table9", "--out", "x"], "unknown table 'table9'; valid: table1, table2, plan_horizon, threshold, all"),
    (["experiment", "all", "--budget", "huge", "--out", "x"], "unknown budget 'huge'; valid: smoke, small, laptop, paper"),
    (["experiment", "all", "--backend", "slurm", "--out", "x"], "unknown backend 'slurm'; valid: local, ray"),
    (["evaluate", "--checkpoint", "nowhere.pt"], "no checkpoint file at nowhere.pt"),
])
def test_bad_choices_give_one_line_with_the_valid_ones(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)
    assert cli(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith(message) and "\n" not in err
    assert list(tmp_path.iterdir()) == []


def tiny(seed=0, steps=400):
    return RunSpec("goal_nav", "ppo_buffer", seed, steps, 1, {"train.steps_per_epoch": 200, "train.n_envs": 2})


def test_resume_skips_finished_runs_and_reruns_a_corrupt_one(tmp_path, capsys):
    specs = [tiny(0), tiny(1)]
    assert run_grid(specs, tmp_path, workers=1, quiet=True)["ran"] == 2
    results = {s.key: (tmp_path / "runs" / s.key / "result.json") for s in specs}
    stamps = {k: p.stat().st_mtime_ns for k, p in results.items()}
    again = run_grid(specs, tmp_path, workers=1, quiet=True)
    assert (again["ran"], again["skipped"]) == (0, 2)
    assert {k: p.stat().st_mtime_ns for k, p in results.items()} == stamps
    broken = results[specs[1].key]
    broken.write_text(broken.read_text()[:40])  # cut mid-write
    assert check_run(broken.parent)[0] == "corrupt"
    third = run_grid(specs, tmp_path, workers=1, quiet=True)
    assert (third["ran"], third["skipped"]) == (1, 1)
    assert third["corrupt_rerun"][0].startswith(str(broken))
    assert str(broken) in capsys.readouterr().err
    assert check_run(broken.parent)[0] == "done"


def test_a_result_from_an_older_evaluation_is_evaluated_again_without_retraining(tmp_path, capsys):
    from safeplan_learner.experiments.evaluate import EVALUATION_VERSION
    specs = [tiny(0), tiny(1)]
    assert run_grid(specs, tmp_path, workers=1, quiet=True)["ran"] == 2
    folder = tmp_path / "runs" / specs[1].key
    result = folder / "result.json"
    data = json.loads(result.read_text())
    assert data["eval_version"] == EVALUATION_VERSION and check_run(folder) == ("done", None)
    stale = {**{k: v for k, v in data.items() if k != "eval_version"}, "eval": {"return_mean": 123.0}}  # as version 1 left it
    result.write_text(json.dumps(stale))
    assert check_run(folder) == ("reevaluate", f"{result}: evaluated by evaluation version 1, now {EVALUATION_VERSION}")
    checkpoint, metrics = (folder / "checkpoint.pt").stat().st_mtime_ns, (folder / "metrics.csv").read_text()
    again = run_grid(specs, tmp_path, workers=1, quiet=True)
    assert (again["ran"], again["skipped"], again["reevaluated"]) == (1, 1, [specs[1].key])
    assert "1 finished runs were evaluated by an older evaluation; evaluating them again (not retraining)" in \
        capsys.readouterr().err
    redone = json.loads(result.read_text())
    assert redone["eval"] == data["eval"] and redone["train"] == data["train"]  # the same checkpoint, seed and worlds
    assert redone["eval_version"] == EVALUATION_VERSION and check_run(folder) == ("done", None)
    assert (folder / "checkpoint.pt").stat().st_mtime_ns == checkpoint and (folder / "metrics.csv").read_text() == metrics


def test_metrics_that_disagree_with_the_result_are_corrupt(tmp_path):
    spec = tiny()
    run_one(spec, tmp_path)
    metrics = tmp_path / "metrics.csv"
    metrics.write_text("\n".join(metrics.read_text().splitlines()[:-1]) + "\n")  # the last epoch's row lost
    assert check_run(tmp_path) == ("corrupt", f"{metrics}: partial (last row at 200 env steps, result.json says 400)")
    metrics.write_text("epoch,env_steps\n1,not-a-number\n")
    state, reason = check_run(tmp_path)
    assert state == "corrupt" and reason.startswith(f"{metrics}: unreadable (ValueError")


def test_an_interrupted_run_resumes_from_its_checkpoint(tmp_path):
    train("goal_nav", "ppo_buffer", 200, 0, tmp_path, overrides=dict(tiny().overrides), quiet=True)
    first_epoch = (tmp_path / "metrics.csv").read_text().splitlines()[1]
    assert check_run(tmp_path)[0] == "resume"
    result = run_one(tiny(steps=400), tmp_path)
    assert result["train"]["epochs"] == 2 and result["train"]["env_steps"] == 400
    assert (tmp_path / "metrics.csv").read_text().splitlines()[1] == first_epoch


def test_a_folder_of_another_budget_or_foreign_files_is_refused(tmp_path):
    (tmp_path / "mine.txt").write_text("keep me")
    with pytest.raises(ValueError, match="not empty and holds no experiment.json"):
        run_experiment("table1", "smoke", tmp_path)
    assert (tmp_path / "mine.txt").read_text() == "keep me"
    other = tmp_path / "other"
    other.mkdir()
    (other / "experiment.json").write_text(json.dumps({"budget": "small", "tables": ["table1"]}))
    with pytest.raises(ValueError, match="holds a 'small'-budget experiment"):
        run_experiment("table1", "smoke", other)


def test_the_smoke_budget_builds_a_complete_report(tmp_path):
    # 2 seeds, not the budget's 3: 40 runs instead of 60 keep the suite under 4 minutes; 2 still give a ±
    summary = run_experiment("all", "smoke", tmp_path, workers=2, quiet=True, seeds=2)
    assert (summary["ran"], summary["failed"], summary["missing"]) == (40, [], [])
    report = (tmp_path / "report.md").read_text()
    for heading in ("Table I", "Figure 3", "Figure 4", "Table II", "Plan-horizon ablation", "threshold ablation"):
        assert re.search(rf"^## .*{heading}", report, re.M | re.I), heading
    assert report.count("How to read this:") == 8
    assert report.index("## Table II") < report.index("## Plan-horizon") < report.index("## Danger-threshold")
    assert [line.split("|")[2].strip() for line in report.splitlines()
            if line.startswith("| Goal Navigation | ") and line.count("|") == 10] == ["1", "3", "5", "10"]
    assert "Budget **smoke**" in report and "2,000 env steps per training run" in report
    assert "(0.43)" in report and "(28.44)" in report  # the paper's PPO+Buffer numbers beside ours
    for png in ("figure3_pareto.png", "figure4_learning_curves.png", "plan_horizon_ablation.png", "threshold_ablation.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({png})" in report
    row = next(line for line in report.splitlines() if line.startswith("| Goal Navigation") and "±" in line)
    cells = [re.fullmatch(r"\**(\d\.\d\d)±\d\.\d\d \((\d\.\d\d|-)\)\**", c.strip()) for c in row.split("|")[2:-1]]
    assert len(cells) == 10 and all(cells), row
    assert cells[9].group(2) == "-"  # PPO+Buffer+ goes beyond the paper: no paper number
    ours = [float(c.group(1)) for c in cells]
    assert max(ours) in (0.0, 1.0) and [c.group(2) for c in cells][6] == "0.43"  # normalised by the largest
    header = None  # every table row has as many cells as its header
    for line in report.splitlines():
        if not line.startswith("|"):
            header = None
        elif header is None:
            header = line.count("|")
        else:
            assert line.count("|") == header, line
    check_cells_from_run_tables(tmp_path, report)
    # a second call reruns nothing and rebuilds the same report
    assert run_experiment("all", "smoke", tmp_path, workers=2, quiet=True, seeds=2)["skipped"] == 40
    # more seeds reuse the finished ones; the report then averages over 3
    more = run_experiment("table2", "smoke", tmp_path, workers=2, quiet=True, seeds=3)
    assert (more["ran"], more["skipped"]) == (5, 10)
    assert json.loads((tmp_path / "experiment.json").read_text())["seeds"] == 3
    assert "Table I" in (tmp_path / "report.md").read_text()  # the tables run before stay in the report


def test_the_grid_runs_on_a_local_ray_instance_bound_to_loopback(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray", reason="ray is an optional extra: pip install -r requirements-ray.txt")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    monkeypatch.delenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", raising=False)  # restored after the test
    seen, shutdown = [], ray.shutdown

    def record_node_address_then_shutdown():
        seen.append((ray.util.get_node_ip_address(), ray.get_runtime_context().gcs_address))
        shutdown()

    monkeypatch.setattr(ray, "shutdown", record_node_address_then_shutdown)
    specs = [tiny(0), tiny(1)]
    counts = run_grid(specs, tmp_path, backend="ray", quiet=True)
    assert seen[0][0] == "127.0.0.1" and seen[0][1].startswith("127.0.0.1:")
    assert (counts["ran"], counts["failed"]) == (2, [])
    assert all(check_run(tmp_path / "runs" / s.key)[0] == "done" for s in specs)
    assert run_grid(specs, tmp_path, backend="ray", quiet=True)["skipped"] == 2


def check_cells_from_run_tables(root, report, tasks=("goal_nav",)):
    """Issue 22: both Table I normalisations and Table II's cells, recomputed from the runs_<table>.csv files alone."""
    from safeplan_learner.experiments.run_tables import read_run_table
    every_run = read_run_table(root / "runs_table1.csv")
    assert len(every_run) == len({r["key"] for r in every_run}) > 0 and {r["task"] for r in every_run} == set(tasks)
    table2_runs = read_run_table(root / "runs_table2.csv")
    for row_index, task in enumerate(tasks):
        runs = [r for r in every_run if r["task"] == task]
        _check_task_cells(report, task, row_index, runs, [r for r in table2_runs if r["task"] == task])
    assert sorted(p.name for p in root.glob("runs_*.csv")) == [
        "runs_plan_horizon.csv", "runs_table1.csv", "runs_table2.csv", "runs_threshold.csv"]


def _check_task_cells(report, task, row_index, runs, table2_runs):
    from safeplan_learner.experiments.paper import REPORT_ALGOS, TABLE2_RULES, TASK_NAMES

    def table(heading):
        lines = report.split(heading, 1)[1].splitlines()
        return [line for line in lines[2:lines.index("", 2)] if line.startswith("| ")][1:]

    for heading, scale_of, none in (("## Table I: relative", lambda m: max(m.values()), "0.00"),
                                    ("## Table I by PPO", lambda m: m["ppo"], "n/a")):
        row = table(heading)[row_index]
        assert row.startswith(f"| {TASK_NAMES[task]} |")
        means = {a: np.mean([r["train_cumulative_failures"] for r in runs if r["algo"] == a]) for a in REPORT_ALGOS}
        scale = scale_of(means)
        shown = [c.strip().strip("*") for c in row.split("|")[2:-1]]
        expected = [f"{means[a] / scale:.2f}" if scale > 0 else none for a in REPORT_ALGOS]
        assert [c.split("±")[0].split(" ")[0] for c in shown] == expected, (heading, row)
    row = table("## Table II")[row_index]
    cells = [c.strip() for c in row.split("|")[2:-1]]
    for i, rule in enumerate(TABLE2_RULES):
        picked = [r for r in table2_runs if r["overrides"].get("shield.cluster_rule", "sqrt") == rule]
        assert cells[2 * i].split("±")[0] == f"{np.mean([r['eval_return_mean'] for r in picked]):.2f}"
        assert cells[2 * i + 1].split("±")[0] == f"{np.mean([r['eval_failure_rate'] for r in picked]):.2f}"


def test_the_committed_laptop_report_is_recomputed_from_its_run_tables():
    """docs/experiments/laptop: every Table I cell (both normalisations) and Table II cell from the committed CSVs."""
    from pathlib import Path
    from safeplan_learner.experiments.grids import ALL_TASKS
    root = Path(__file__).resolve().parents[1] / "docs" / "experiments" / "laptop"
    report = (root / "report.md").read_text()
    assert "360 of 360 runs finished" in report
    check_cells_from_run_tables(root, report, ALL_TASKS)
