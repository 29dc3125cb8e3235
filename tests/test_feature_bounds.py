"""Issue 12 in the shield core: features outside the declared range never reach D, poisoned
saved tuples are dropped at load, and killed saves' temporaries are cleaned up."""
import os
import time
import warnings

import numpy as np
import pytest

import safeplan_sim
from safeplan_shield import DiscreteActions, Reason, SafetyShield, ShieldConfig
from safeplan_shield.core.buffer import finite_feature
from safeplan_shield.core.persistence import remove_stale_temporaries

NAV = ShieldConfig(feature_low=-1.0, feature_high=1.0)


def nav_shield(n=16, seed=0):
    """n recoveries in [0, 1]^4: action 1 near the origin, action 2 near (1, 1, 1, 1)."""
    rng = np.random.default_rng(seed)
    shield = SafetyShield(4, DiscreteActions(5), NAV)
    for i in range(n):
        near_one = i % 2
        feature = np.clip(near_one + rng.normal(0, 0.05, 4), 0, 1)
        assert shield.record(feature, 1 + near_one, 0.1 * i, cost=0.7, next_cost=0.1)
    shield.end_episode()
    return shield


def probes():
    rng = np.random.default_rng(7)
    return [(np.clip(rng.random() + rng.normal(0, 0.3, 4), 0, 1), int(rng.integers(5))) for _ in range(40)]


def decisions(shield):
    return [shield.decide(action, feature, 0.8) for feature, action in probes()]


def test_finite_feature_accepts_the_bounds_exactly_and_refuses_beyond():
    assert finite_feature([-1.0, 1.0], 2, (-1.0, 1.0)).tolist() == [-1.0, 1.0]
    assert finite_feature([1.0000001, 0.0], 2, (-1.0, 1.0))[0] == np.float32(1.0000001)  # float32 rounding slack
    with pytest.raises(ValueError, match=r"feature must lie in \[-1, 1\], got values in \[0, 1.001\]"):
        finite_feature([1.001, 0.0], 2, (-1.0, 1.0))
    with pytest.raises(ValueError, match=r"feature must lie in \[-1, 1\], got values in \[-1e\+12, 0\]"):
        finite_feature([-1e12, 0.0], 2, (-1.0, 1.0))


@pytest.mark.parametrize("low, high", [(1.0, 1.0), (2.0, -2.0), (float("nan"), 1.0), (0.0, float("inf")), ("0", 1.0)])
def test_bad_feature_bounds_are_refused(low, high):
    with pytest.raises(ValueError, match="feature_low < feature_high must both be finite numbers"):
        ShieldConfig(feature_low=low, feature_high=high).validate()


@pytest.mark.parametrize("poison", [1e12, 1e6, 1.5, -3.0])
def test_a_poisoned_recovery_is_refused_and_changes_no_decision(poison):
    clean, attacked = nav_shield(), nav_shield()
    before = len(attacked.buffer)
    with pytest.raises(ValueError, match="feature must lie in"):
        attacked.record(np.full(4, poison), 3, 1e9, cost=0.7, next_cost=0.1)
    attacked.end_episode()
    clean.end_episode()  # the same calls, less the refused one
    assert len(attacked.buffer) == before
    assert decisions(attacked) == decisions(clean)
    with pytest.raises(ValueError, match="feature must lie in"):
        attacked.decide(1, np.full(4, poison), 0.8)


def test_a_poisoned_tuple_saved_earlier_is_dropped_with_a_warning_at_load(tmp_path):
    permissive = SafetyShield(4, DiscreteActions(5), ShieldConfig())  # the library default bounds are wide
    clean = nav_shield()
    view = clean.buffer.view()
    for feature, action, reward in zip(view.features, view.actions, view.rewards):
        permissive.record(feature, int(action[0]), float(reward), cost=0.7, next_cost=0.1)
    permissive.record(np.full(4, 900.0), 3, 1e9, cost=0.7, next_cost=0.1)  # inside the wide default, outside [-1, 1]
    permissive.end_episode()
    path = permissive.save(tmp_path / "buffer.npz")
    loaded = SafetyShield(4, DiscreteActions(5), NAV)
    with pytest.warns(UserWarning, match=r"buffer.npz: dropped 1 stored recoveries with features outside \[-1, 1\]"):
        assert loaded.load(path) == 1
    assert len(loaded.buffer) == len(clean.buffer) and 3 not in loaded.buffer.view().actions
    assert decisions(loaded) == decisions(clean)
    assert all(d.reason in (Reason.REPLACED, Reason.PROPOSED_KEPT) for d in decisions(loaded))


def test_a_clean_file_loads_without_a_warning(tmp_path):
    path = nav_shield().save(tmp_path / "buffer.npz")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert SafetyShield(4, DiscreteActions(5), NAV).load(path) == 0


def test_stale_temporaries_of_killed_saves_are_removed_and_fresh_ones_kept(tmp_path):
    target = tmp_path / "shield_buffer.npz"
    old = tmp_path / ".shield_buffer.npz.abc123.tmp"
    fresh = tmp_path / ".shield_buffer.npz.def456.tmp"
    other = tmp_path / ".other.npz.abc123.tmp"
    for path in (old, fresh, other):
        path.write_bytes(b"x" * 10)
    an_hour_ago = time.time() - 3600
    os.utime(old, (an_hour_ago, an_hour_ago))
    os.utime(other, (an_hour_ago, an_hour_ago))
    assert remove_stale_temporaries(target) == [old]
    assert not old.exists() and fresh.exists() and other.exists()
    os.utime(fresh, (an_hour_ago, an_hour_ago))
    nav_shield().save(target)  # a save cleans up too
    assert not fresh.exists() and target.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.npz.abc123.tmp", "shield_buffer.npz"]


@pytest.mark.parametrize("task", ["goal_nav", "push_nav", "survival_nav", "pen"])
def test_task_features_stay_in_their_declared_bounds(task):
    env = safeplan_sim.make_task(task).unwrapped
    low, high = env.feature_bounds
    _, info = env.reset(seed=0)
    features = [info["feature"]]
    for t in range(60):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        features.append(info["feature"])
        if terminated or truncated:
            _, info = env.reset(seed=t)
    features = np.array(features)
    assert features.min() >= low and features.max() <= high
    env.close()
