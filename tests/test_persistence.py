import json

import numpy as np
import pytest

from safeplan_shield import BufferFileError, DiscreteActions, GridActions, SafetyShield, ShieldConfig
from safeplan_shield.core.persistence import FORMAT_VERSION


def filled(rule="sqrt", n=30, seed=0):
    rng = np.random.default_rng(seed)
    shield = SafetyShield(3, DiscreteActions(4), ShieldConfig(cluster_rule=rule))
    for _ in range(n):
        shield.record(rng.normal(size=3), int(rng.integers(0, 4)), float(rng.normal()), 0.9, 0.1)
    shield.end_episode()
    return shield


@pytest.mark.parametrize("rule", ["sqrt", "brute_force"])
def test_round_trip_restores_tuples_clusters_and_decisions(tmp_path, rule):
    original = filled(rule)
    path = original.save(tmp_path / "buffer.npz")
    restored = SafetyShield(3, DiscreteActions(4), ShieldConfig(cluster_rule=rule))
    restored.load(path)
    for a, b in zip(original.buffer.view(), restored.buffer.view()):
        np.testing.assert_array_equal(a, b)
    queries = np.random.default_rng(1).normal(size=(50, 3))
    assert [original.decide(0, q, 0.9) for q in queries] == [restored.decide(0, q, 0.9) for q in queries]


def test_save_is_atomic_and_leaves_no_temporary_files(tmp_path):
    path = tmp_path / "buffer.npz"
    filled().save(path)
    filled(n=10).save(path)  # overwrite through a rename
    assert [p.name for p in tmp_path.iterdir()] == ["buffer.npz"]
    shield = SafetyShield(3, DiscreteActions(4))
    shield.load(path)
    assert len(shield.buffer) == 10


def test_failed_save_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "buffer.npz"
    filled(n=5).save(path)
    before = path.read_bytes()

    def explode(*args, **kwargs):
        raise OSError("disk full")
    monkeypatch.setattr(np, "savez", explode)
    with pytest.raises(OSError, match="disk full"):
        filled(n=20).save(path)
    assert path.read_bytes() == before and len(list(tmp_path.iterdir())) == 1


def rewrite(path, tmp_path, **changes):
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays.update(changes)
    target = tmp_path / "edited.npz"
    np.savez(target, **arrays)
    return target


@pytest.mark.parametrize("make_file, message", [
    (lambda p, t: (t / "junk.npz").write_bytes(b"not a zip") and t / "junk.npz", "not a readable safety buffer file"),
    (lambda p, t: (t / "cut.npz").write_bytes(p.read_bytes()[:200]) and t / "cut.npz", "not a readable safety buffer file"),
    (lambda p, t: t / "missing.npz", "no such safety buffer file"),
    (lambda p, t: rewrite(p, t, meta=np.array(str(_meta(p)).replace(f'"version": {FORMAT_VERSION}', '"version": 99'))), "format version 99"),
    (lambda p, t: rewrite(p, t, rewards=np.zeros(3)), "inconsistent array shapes"),
    (lambda p, t: rewrite(p, t, features=np.full((30, 3), np.nan, np.float32)), "NaN or Inf"),
    (lambda p, t: rewrite(p, t, actions=np.full((30, 1), 9.0)), "outside Discrete"),
])
def test_bad_files_raise_one_line_naming_the_file_and_change_nothing(tmp_path, make_file, message):
    good = filled().save(tmp_path / "good.npz")
    bad = make_file(good, tmp_path)
    shield = filled(n=7, seed=3)
    before = [a.copy() for a in shield.buffer.view()]
    with pytest.raises(BufferFileError, match=message) as info:
        shield.load(bad)
    assert str(bad) in str(info.value) and "\n" not in str(info.value)
    for a, b in zip(before, shield.buffer.view()):
        np.testing.assert_array_equal(a, b)


def _meta(path):
    with np.load(path) as data:
        return str(data["meta"])


def test_a_file_for_another_action_space_or_feature_size_is_refused(tmp_path):
    path = filled().save(tmp_path / "b.npz")
    with pytest.raises(BufferFileError, match="stores actions of Discrete\\(4\\)"):
        SafetyShield(3, GridActions((-1.0,), (1.0,))).load(path)
    with pytest.raises(BufferFileError, match="features of size 3, the shield expects 5"):
        SafetyShield(5, DiscreteActions(4)).load(path)


def test_saved_buffers_hold_h_step_scores_and_name_the_horizon(tmp_path):
    shield = SafetyShield(1, DiscreteActions(3), ShieldConfig(rank_horizon=3))
    shield.record([0.0], 1, 1.0, 0.9, 0.1)
    shield.record([0.0], 0, 2.0, 0.1, 0.1)
    shield.record([0.0], 0, 4.0, 0.1, 0.1)
    shield.record([5.0], 2, 8.0, 0.9, 0.1)  # still waiting for its rewards: not in D, not saved
    shield.end_episode()  # no stream given: a rebuild only, nothing flushed
    path = shield.save(tmp_path / "b.npz")
    assert json.loads(_meta(path))["rank_horizon"] == 3
    restored = SafetyShield(1, DiscreteActions(3), ShieldConfig(rank_horizon=3))
    restored.load(path)
    assert restored.buffer.view().rewards.tolist() == [7.0] and restored.decide(0, [0.0], 0.9).action == 1
