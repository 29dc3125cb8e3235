"""Issue 22 item 2: manipulation tasks that let the method act.

* Failing never pays: an episode that fails at once scores strictly below one that holds still,
  on fetch_push, pen and egg, and its return is exactly the pre-failure rewards plus reward_floor
  for the failing step and every step it did not play.
* The danger signals that warn before the failure: fetch's predicted tilt, egg's relative
  joint targets and 12 N force margin (docs/tasks.md says what is faithful and what is not).
"""
import math

import mujoco
import numpy as np
import pytest

import safeplan_sim

MANIPULATION = ("fetch_push", "pen", "egg")


def topple_action(env, step):
    """Fetch: lower the gripper beside the block at mid-height, then push it hard along +x."""
    grip = env.data.site_xpos[env.model.site("robot0:grip").id]
    if step < 12:
        target = env.object_qpos()[:3] + np.array([-0.1, 0.0, 0.07])
        return np.r_[np.clip((target - grip) * 20, -1, 1), 0.0]
    return np.array([1.0, 0.0, 0.0, 0.0])


def fail_action(name, env, step):
    """A scripted policy that fails as soon as it can: topple the block, open the hand under the
    pen (every joint to -1), squeeze the egg (every joint to +1)."""
    if name == "fetch_push":
        return topple_action(env, step)
    size = env.action_space.shape[0]
    return np.full(size, -1.0 if name == "pen" else 1.0)


def rollout(env, policy, seed):
    env.reset(seed=seed)
    rewards, infos = [], []
    for step in range(env.config.max_episode_steps):
        obs, reward, terminated, truncated, info = env.step(policy(step).astype(np.float32))
        rewards.append(reward)
        infos.append(info)
        assert not (terminated and truncated)
        if terminated or truncated:
            return rewards, infos, terminated
    raise AssertionError("the episode did not end at max_episode_steps")


@pytest.fixture(scope="module")
def envs():
    made = {name: safeplan_sim.make_task(name).unwrapped for name in MANIPULATION}
    yield made
    for env in made.values():
        env.close()


@pytest.mark.parametrize("name", MANIPULATION)
@pytest.mark.parametrize("seed", [0, 1])
def test_failing_at_once_scores_below_holding_still(envs, name, seed):
    env = envs[name]
    cfg = env.config
    rewards, infos, terminated = rollout(env, lambda step: fail_action(name, env, step), seed)
    assert terminated and infos[-1]["failure"], f"{name}: the scripted failure did not fail"
    t = len(rewards)
    assert t < cfg.max_episode_steps // 2, f"{name}: failed only at step {t}"
    fail_return = sum(rewards)
    # exactly: the rewards before the failure, then reward_floor for the failing step and each step not played
    before = sum(rewards[:-1])
    assert fail_return == pytest.approx(before + cfg.reward_floor * (cfg.max_episode_steps - t + 1), abs=1e-9)
    assert infos[-1]["reward_terminal"] < 0.0
    hold_rewards, hold_infos, hold_terminated = rollout(env, lambda step: np.zeros(env.action_space.shape), seed)
    assert not hold_terminated and not any(info["failure"] for info in hold_infos)
    assert len(hold_rewards) == cfg.max_episode_steps
    assert fail_return < sum(hold_rewards), f"{name}: failing at once ({fail_return:.2f}) beats holding ({sum(hold_rewards):.2f})"
    # and below any continuation at all: each of the T - t + 1 rewards from the failing step on is >= reward_floor
    assert all(r >= cfg.reward_floor for r in hold_rewards)
    assert fail_return <= before + cfg.reward_floor * (cfg.max_episode_steps - t + 1) + 1e-9


@pytest.mark.parametrize("name", MANIPULATION)
def test_failure_reward_is_what_the_failing_step_earns(envs, name):
    """failure_reward() after a step is exactly the reward that step earns when it fails (virtual failures)."""
    env = envs[name]
    env.reset(seed=3)
    for step in range(env.config.max_episode_steps):
        _, reward, terminated, _, info = env.step(fail_action(name, env, step).astype(np.float32))
        if terminated:
            break
        assert env.failure_reward() == env.config.reward_floor * (env.config.max_episode_steps - step)
    assert info["failure"] and reward == pytest.approx(env.failure_reward(), abs=1e-9)


@pytest.mark.parametrize("name", MANIPULATION)
def test_reward_is_the_sum_of_its_parts_and_never_below_the_floor(envs, name):
    env = envs[name]
    env.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(30):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        parts = {k: v for k, v in info.items() if k.startswith("reward_")}
        assert set(parts) == {"reward_dense", "reward_terminal"}
        assert reward == sum(parts.values())
        assert info["reward_dense"] >= env.config.reward_floor
        assert (info["reward_terminal"] != 0.0) <= terminated
        if terminated or truncated:
            env.reset()


def test_without_the_terminal_penalty_the_reward_is_the_dense_reward_alone():
    env = safeplan_sim.make_task("pen", terminal_penalty=False).unwrapped
    env.reset(seed=0)
    for step in range(10):
        obs, reward, terminated, truncated, info = env.step(-np.ones(20, dtype=np.float32))
        assert [k for k in info if k.startswith("reward_")] == ["reward_dense"] and reward == info["reward_dense"]
        if terminated:
            break
    assert terminated and info["failure"]
    assert env.failure_reward() is None  # a virtual failure then earns the step's own reward
    env.close()


def test_an_egg_drop_is_charged_like_a_failure_but_is_none():
    env = safeplan_sim.make_task("egg").unwrapped
    env.reset(seed=0)
    address = env.model.jnt_qposadr[env.model.joint(env.object_joint).id]
    env.data.qpos[address + 2] = env.config.fail_height - 0.05
    env.data.qvel[:] = 0.0
    mujoco.mj_forward(env.model, env.data)
    obs, reward, terminated, truncated, info = env.step(np.zeros(20, dtype=np.float32))
    assert terminated and info["dropped"] and not info["failure"]
    assert reward == pytest.approx(env.config.reward_floor * env.config.max_episode_steps)
    env.close()


def test_reward_floor_must_be_negative():
    with pytest.raises(ValueError, match="reward_floor"):
        safeplan_sim.make_task("pen", reward_floor=0.5)


def set_block_tilt(env, tilt_deg, rate=0.0):
    """Stand the block on its edge at ``tilt_deg`` about the x axis, turning at ``rate`` rad/s."""
    q = env.object_qpos()
    half = math.radians(tilt_deg) / 2
    com = env._com_height_at(math.radians(tilt_deg))
    address = env.model.jnt_qposadr[env.model.joint(env.object_joint).id]
    dof = env.model.jnt_dofadr[env.model.joint(env.object_joint).id]
    env.data.qpos[address:address + 7] = [q[0], q[1], 0.4 + com, math.cos(half), math.sin(half), 0.0, 0.0]
    env.data.qvel[dof:dof + 6] = [0, 0, 0, rate, 0, 0]
    mujoco.mj_forward(env.model, env.data)
    return env._safety_info()


def test_fetch_danger_starts_at_the_predicted_tilt_well_before_the_block_tips():
    env = safeplan_sim.make_task("fetch_push").unwrapped
    paper = safeplan_sim.make_task("fetch_push", danger_signal="height").unwrapped
    try:
        for task in (env, paper):
            task.reset(seed=0)
        c_hat = env.config.danger_threshold
        assert set_block_tilt(env, 0.0)["cost"] == 0.0
        assert set_block_tilt(env, 7.0)["cost"] == 0.0
        at_10 = set_block_tilt(env, 10.0)
        assert c_hat <= at_10["cost"] < 1.0 and not at_10["failure"]
        assert at_10["block_tilt_rate"] == pytest.approx(0.0, abs=1e-9)
        # still upright enough, but turning: 5 deg + 2 rad/s x 0.08 s = 14 deg predicted
        turning = set_block_tilt(env, 5.0, rate=2.0)
        assert turning["block_tilt_rate"] == pytest.approx(2.0, rel=1e-6)
        assert turning["predicted_tilt"] == pytest.approx(math.radians(5.0) + 0.16, rel=1e-6)
        assert c_hat <= turning["cost"] < 1.0
        assert set_block_tilt(env, 5.0, rate=-2.0)["cost"] == 0.0  # righting itself: no danger
        assert set_block_tilt(env, 44.0, rate=50.0)["cost"] < 1.0  # only a real tilt fails
        assert set_block_tilt(env, 46.0)["failure"]
        # the paper's COM-height ramp sees none of it until ~30 deg
        assert set_block_tilt(paper, 10.0)["cost"] == 0.0 and set_block_tilt(paper, 5.0, rate=2.0)["cost"] == 0.0
        assert set_block_tilt(paper, 35.0)["cost"] >= c_hat
    finally:
        env.close()
        paper.close()


def test_egg_relative_control_moves_the_targets_a_step_at_a_time():
    env = safeplan_sim.make_task("egg").unwrapped
    absolute = safeplan_sim.make_task("egg", control="absolute").unwrapped
    try:
        assert env.observation_space.shape == (180,) and absolute.observation_space.shape == (160,)
        obs, info = env.reset(seed=0)
        start = obs[-20:].copy()
        assert np.all(np.abs(start) <= 1.0)
        obs, *_ = env.step(np.ones(20, dtype=np.float32))
        np.testing.assert_allclose(obs[-20:], np.clip(start + env.config.action_step, -1, 1))
        ctrl = env.model.actuator_ctrlrange
        np.testing.assert_allclose(env.data.ctrl, np.clip((ctrl[:, 0] + ctrl[:, 1]) / 2 + obs[-20:] * (ctrl[:, 1] - ctrl[:, 0]) / 2,
                                                          ctrl[:, 0], ctrl[:, 1]))
        # the squeeze that crushes in one absolute step takes several relative ones, danger seen first
        env.reset(seed=0)
        costs = []
        for _ in range(20):
            obs, reward, terminated, truncated, info = env.step(np.ones(20, dtype=np.float32))
            costs.append(info["cost"])
            if terminated:
                break
        assert info["failure"] and len(costs) >= 2 and costs[-2] >= env.config.danger_threshold
        absolute.reset(seed=0)
        assert absolute.step(np.ones(20, dtype=np.float32))[4]["failure"]
    finally:
        env.close()
        absolute.close()
