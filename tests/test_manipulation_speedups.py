"""The manipulation speed-ups (issue 14) change no behaviour.

Each task is stepped side by side with a frozen copy of the pre-speed-up code
(tests/data/manipulation_reference.py) under the same config, seeds and actions, and
every observation, reward, flag and info entry (cost, cost parts, feature b(s),
action_clipped, ...) must be identical, bit for bit and type for type. The configs
include "sensitive" ones whose danger zones are wide enough that costs, failures and
drops actually happen within the rollout.
"""
import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import safeplan_sim

_SPEC = importlib.util.spec_from_file_location("manipulation_reference", Path(__file__).parent / "data" / "manipulation_reference.py")
reference = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = reference  # dataclasses look their module up there
_SPEC.loader.exec_module(reference)

REFERENCE = {"fetch_push": reference.FetchPushNoTopple, "pen": reference.PenNoFall, "egg": reference.EggNoCrush}
# The frozen code predates issue 22's task changes (terminal penalty, fetch's tilt danger, egg's relative
# control and 12 N margin); these options restore the earlier definitions, which the speed-ups must keep.
LEGACY = {"fetch_push": {"terminal_penalty": False, "danger_signal": "height"},
          "pen": {"terminal_penalty": False},
          "egg": {"terminal_penalty": False, "control": "absolute", "force_margin": 1.0}}
CASES = [
    ("fetch_push", {}),
    ("fetch_push", {"height_margin": 0.08, "max_tilt_deg": 20.0, "max_episode_steps": 30}),
    ("pen", {}),
    ("pen", {"height_margin": 0.1, "max_episode_steps": 30}),
    ("egg", {}),
    ("egg", {"force_limit": 1.0, "force_margin": 0.9, "max_episode_steps": 30}),
]


def actions(shape, n, seed):
    """Random actions, some outside the box (clipped), in float32, float64 and list form."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        a = rng.uniform(-1.3, 1.3, shape)
        out.append(a.astype(np.float32) if i % 3 == 0 else (a.tolist() if i % 7 == 0 else a))
    return out


def assert_same(a, b, where):
    assert type(a) is type(b), f"{where}: {type(a)} vs {type(b)}"
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, dict):
        assert list(a) == list(b), f"{where}: keys {list(a)} vs {list(b)}"
        for key in a:
            assert_same(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, float) and math.isnan(a):
        assert math.isnan(b), where
    else:
        assert a == b, f"{where}: {a!r} vs {b!r}"


@pytest.mark.parametrize("name,overrides", CASES)
def test_same_trajectory_as_the_pre_speedup_code(name, overrides):
    ours = safeplan_sim.make_task(name, **{**LEGACY[name], **overrides}).unwrapped
    ref = REFERENCE[name](config=ours.config)
    try:
        assert ours.observation_space == ref.observation_space and ours.action_space == ref.action_space
        assert ours.feature_bounds == ref.feature_bounds
        seen = {"cost": 0, "terminated": 0, "truncated": 0, "clipped": 0}
        for episode_seed in (5, None):
            assert_same(ours.reset(seed=episode_seed), ref.reset(seed=episode_seed), f"reset({episode_seed})")
        for i, action in enumerate(actions(ours.action_space.shape, 70, seed=len(overrides))):
            out, expected = ours.step(action), ref.step(action)
            assert_same(out, expected, f"{name} step {i}")
            # the inner env underneath: full simulator state, its goal-aware obs, reward and success
            for field in ("qpos", "qvel", "ctrl", "sensordata", "mocap_pos"):
                assert_same(getattr(ours.data, field), getattr(ref.data, field), f"{name} step {i} data.{field}")
            inner_obs = ours.inner._get_obs()
            assert_same(inner_obs, ref.inner._get_obs(), f"{name} step {i} inner obs")
            goals = (inner_obs["achieved_goal"], ours.inner.goal)
            assert_same(ours.inner.compute_reward(*goals, {}), ref.inner.compute_reward(*goals, {}), "reward")
            assert_same(ours.inner._is_success(*goals), ref.inner._is_success(*goals), "success")
            seen["cost"] += expected[4]["cost"] > 0
            seen["clipped"] += expected[4]["action_clipped"] > 0
            seen["terminated"] += expected[2]
            seen["truncated"] += expected[3]
            if expected[2] or expected[3]:
                assert_same(ours.reset(), ref.reset(), f"{name} reset after step {i}")
        assert seen["clipped"]
        if overrides:  # short episodes and wide danger zones: costs and episode ends do happen
            assert seen["cost"] and (seen["terminated"] or seen["truncated"]), seen
        # the object state helpers still return independent copies
        for method in ("object_qpos", "object_qvel"):
            value = getattr(ours, method)()
            assert_same(value, getattr(ref, method)(), method)
            value[:] = 123.0
            assert not np.any(getattr(ours, method)() == 123.0)
    finally:
        ours.close()
        ref.close()


@pytest.mark.parametrize("name", ["fetch_push", "pen", "egg"])
def test_bad_actions_raise_the_same_errors(name):
    ours = safeplan_sim.make_task(name, **LEGACY[name]).unwrapped
    ref = REFERENCE[name](config=ours.config)
    try:
        ours.reset(seed=0)
        ref.reset(seed=0)
        n = ours.action_space.shape[0]
        for bad in (np.zeros(n + 1), np.zeros((1, n)), np.full(n, np.nan), np.full(n, np.inf), 0.0):
            with pytest.raises(ValueError) as got:
                ours.step(bad)
            with pytest.raises(ValueError) as want:
                ref.step(bad)
            assert str(got.value) == str(want.value)
        # after the refused actions both still step identically
        action = np.linspace(-1, 1, n)
        assert_same(ours.step(action), ref.step(action), "step after refusals")
    finally:
        ours.close()
        ref.close()
