"""The shield benchmark's own options: clustering features from a file, and the stale-label figure."""
import json

import numpy as np
import pytest

from safeplan_shield.benchmark import main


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
