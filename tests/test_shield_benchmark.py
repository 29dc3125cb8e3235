"""The shield benchmark's own options: clustering features from a file, and the stale-label figure."""
import json

import numpy as np
import pytest

from safeplan_shield.core.benchmark import main


def test_features_from_a_file_set_the_dimension_and_cap_the_sizes(tmp_path, capsys):
    path = tmp_path / "features.npz"
    np.savez(path, features=np.random.default_rng(0).normal(size=(60, 3)))
    assert main(["--features", str(path), "--sizes", "40", "100", "--dims", "16", "--rules", "sqrt", "--episodes", "2",
                 "--queries", "20"]) == 0
    rows = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"]
    assert [(r["n"], r["dim"], r["clusters"]) for r in rows] == [(40, 3, 6)]  # 100 > 60 rows: skipped
    assert rows[0]["stale_pct"] == 0.0 and rows[0]["inertia_ratio"] > 0


def test_a_features_file_without_rows_is_refused(tmp_path, capsys):
    path = tmp_path / "empty.npz"
    np.savez(path, features=np.zeros((0, 3)))
    with pytest.raises(SystemExit) as info:
        main(["--features", str(path)])
    assert info.value.code == 2 and "need a non-empty (rows, d) 'features' array" in capsys.readouterr().err


def run_rows(capsys, argv):
    assert main(argv) == 0
    out = capsys.readouterr().out.strip().splitlines()
    return out, json.loads(out[-1])["rows"]


def test_rows_carry_the_query_floor_the_batched_decide_and_the_reference_used(capsys):
    out, rows = run_rows(capsys, ["--sizes", "300", "--dims", "4", "--rules", "sqrt", "brute_force", "--episodes", "2",
                                  "--queries", "50", "--batch", "4"])
    sqrt, brute = rows
    for key in ("floor_p50_us", "floor_p99_us", "floor_ratio", "batch_floor_p99_us", "batch_ratio"):
        assert sqrt[key] > 0 and brute[key] is None
    assert sqrt["floor_ratio"] == round(sqrt["query_p99_us"] / sqrt["floor_p99_us"], 2)
    assert sqrt["batch"] == brute["batch"] == 4 and sqrt["batch_p99_us"] > 0 and brute["batch_p99_us"] > 0
    assert sqrt["stalls_per_s"] >= 0 and (sqrt["stall_us"] is None or sqrt["stall_us"] > 10)
    assert sqrt["reference_used"] == "n_init=10 max_iter=100" and brute["reference_used"] is None
    assert sqrt["reference"]["n_init"] == 10 and sqrt["reference"]["seconds"] >= 0
    assert "floor_p99" in out[0] and "reference" in out[0] and out[1].endswith("n_init=10 max_iter=100")


def test_the_reference_falls_back_to_one_seeding_where_ten_cost_too_much(capsys, monkeypatch):
    import safeplan_shield.core.benchmark as benchmark
    monkeypatch.setattr(benchmark, "REFERENCE_BUDGET_FLOPS", 0.0)
    _, [row] = run_rows(capsys, ["--sizes", "300", "--dims", "4", "--rules", "sqrt", "--episodes", "2", "--queries", "20"])
    assert row["reference_used"] == "n_init=1 max_iter=20 (n_init=10 unaffordable at this size)"
    assert row["reference"]["n_init"] == 1 and row["reference"]["max_iter"] == 20
    _, [row] = run_rows(capsys, ["--sizes", "300", "--dims", "4", "--rules", "sqrt", "--episodes", "2", "--queries", "20",
                                 "--reference-n-init", "2", "--reference-max-iter", "5"])
    assert row["reference_used"] == "n_init=2 max_iter=5 (chosen by --reference-n-init)"


def test_the_default_budget_keeps_n_init_10_at_1e5_and_not_at_1e6():
    from safeplan_shield.core.benchmark import REFERENCE_BUDGET_FLOPS, reference_flops
    assert reference_flops(100_000, 316, 64, 100, 10) <= REFERENCE_BUDGET_FLOPS < reference_flops(1_000_000, 1000, 64, 20, 10)
