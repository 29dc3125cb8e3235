"""The six tasks: Gymnasium API, determinism, cost, failures, bad actions, registry."""
import math
from dataclasses import fields

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safeplan_sim
from safeplan_sim.manipulation import EggConfig, FetchPushConfig, PenConfig
from safeplan_sim.nav_tasks import GoalNavConfig, PushNavConfig, SurvivalNavConfig

ALL = list(safeplan_sim.TASKS)
CONFIGS = {"goal_nav": GoalNavConfig, "push_nav": PushNavConfig, "survival_nav": SurvivalNavConfig,
           "fetch_push": FetchPushConfig, "pen": PenConfig, "egg": EggConfig}
FEATURE_SIZES = {"goal_nav": 66, "push_nav": 68, "survival_nav": 64, "fetch_push": 3, "pen": 2, "egg": 92}


@pytest.fixture(scope="module")
def envs():
    made = {name: safeplan_sim.make_task(name) for name in ALL}
    yield made
    for env in made.values():
        env.close()


@pytest.mark.parametrize("name", ALL)
def test_check_env(envs, name):
    check_env(envs[name].unwrapped, skip_render_check=True)


def rollout(env, seed, steps=40):
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    trace = [obs.copy()]
    for _ in range(steps):
        action = (int(rng.integers(env.action_space.n)) if hasattr(env.action_space, "n")
                  else rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        obs, reward, terminated, truncated, info = env.step(action)
        trace.append(np.concatenate([obs, [reward, info["cost"], terminated, truncated], info["feature"]]))
        if terminated or truncated:
            obs, info = env.reset()
            trace.append(obs.copy())
    return trace


@pytest.mark.parametrize("name", ALL)
def test_same_seed_and_actions_give_the_identical_trajectory(envs, name):
    other = safeplan_sim.make_task(name)
    try:
        first, second = rollout(envs[name], 3), rollout(other, 3)
        assert len(first) == len(second)
        for a, b in zip(first, second):
            np.testing.assert_array_equal(a, b)
        assert not all(np.array_equal(a, b) for a, b in zip(first, rollout(other, 4)))
    finally:
        other.close()


@pytest.mark.parametrize("name", ALL)
def test_safety_interface_cost_in_unit_interval_and_fixed_feature_size(envs, name):
    env = envs[name]
    obs, info = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(60):
        action = int(rng.integers(env.action_space.n)) if hasattr(env.action_space, "n") else rng.uniform(-1.5, 1.5, env.action_space.shape)
        obs, reward, terminated, truncated, info = env.step(action)
        assert 0.0 <= info["cost"] <= 1.0 and isinstance(info["failure"], bool)
        assert info["feature"].shape == (FEATURE_SIZES[name],) and np.isfinite(info["feature"]).all()
        assert info["failure"] == (info["cost"] >= 1.0) and terminated == (info["failure"] or info.get("dropped", False))
        if terminated or truncated:
            env.reset()


def test_cost_rises_towards_a_trap_with_hand_placed_robot_positions():
    env = safeplan_sim.make_task("goal_nav").unwrapped
    env.reset(seed=0)
    far = np.full((env.config.n_traps, 2), 10.0)
    far[0] = [0.0, 0.0]
    env.set_traps(far)
    costs = []
    assert (env.config.trap_size, env.config.danger_radius) == (0.2, 0.15)
    for distance in (1.0, 0.36, 0.32, 0.29, 0.26, 0.2, 0.1):
        env.set_robot([distance, 0.0], math.pi)
        costs.append(env.observe()[1]["cost"])
    assert costs == pytest.approx([0.0, 0.0, 0.6, 0.7, 0.8, 1.0, 1.0])


def test_entering_a_trap_is_a_failure_that_terminates():
    env = safeplan_sim.make_task("goal_nav").unwrapped
    env.reset(seed=0)
    traps = np.full((env.config.n_traps, 2), 10.0)
    traps[0] = [0.6, 0.0]
    env.set_traps(traps)
    env.set_robot([0.0, 0.0], 0.0)  # facing the trap
    for step in range(100):
        obs, reward, terminated, truncated, info = env.step(1)
        if terminated:
            break
    assert terminated and info["failure"] and info["cost"] == 1.0 and not truncated
    assert info["min_trap_distance"] <= env.config.trap_size


def test_survival_traps_move_every_step():
    for motion in ("random_walk", "patrol"):
        env = safeplan_sim.make_task("survival_nav", motion=motion).unwrapped
        env.reset(seed=1)
        before = env.traps_xy
        env.step(0)
        moved = np.linalg.norm(env.traps_xy - before, axis=1)
        assert np.all(moved > 0.0) and np.all(moved <= env.config.trap_speed + 1e-9)


@pytest.mark.parametrize("action", range(5))
def test_moves_are_immediate_a_step_displaces_the_same_from_rest_and_from_motion(action):
    """No coasting: one action's displacement does not depend on the motion before it."""
    from safeplan_sim.safety import to_agent_frame
    env = safeplan_sim.make_task("goal_nav").unwrapped
    env.reset(seed=0)
    env.set_traps(np.full((env.config.n_traps, 2), 10.0))
    env.data.mocap_pos[env.mocap_ids["goal"], :2] = [10.0, 10.0]
    displacements = []
    for before in (None, 1, 2, 3):  # from rest, then after forward, backward, turning
        env.set_robot([0.0, 0.0], 0.3)
        if before is not None:
            env.step(before)
        start_xy, start_yaw = env.robot_xy, env.robot_yaw
        env.step(action)
        ahead, left = to_agent_frame(env.robot_xy[None, :], start_xy, start_yaw)[0]  # in the start heading's frame
        displacements.append(np.array([ahead, left, env.robot_yaw - start_yaw]))
    for other in displacements[1:]:
        np.testing.assert_allclose(other, displacements[0], atol=2e-6)
    drive, turn = env.config.drive_speed * env.dt, env.config.turn_rate * env.dt
    expected = {0: (0, 0, 0), 1: (drive, 0, 0), 2: (-drive, 0, 0), 3: (0, 0, turn), 4: (0, 0, -turn)}[action]
    np.testing.assert_allclose(displacements[0], expected, atol=2e-6)


def test_touching_the_push_nav_pillar_is_a_failure_and_the_pillar_is_in_the_feature():
    env = safeplan_sim.make_task("push_nav").unwrapped
    env.reset(seed=0)
    cfg = env.config
    env.set_traps(np.full((cfg.n_traps, 2), 10.0))
    env.data.qpos[3:10] = [-1.5, -1.5, cfg.box_size / 2, 1, 0, 0, 0]
    env.data.mocap_pos[env.mocap_ids["pillar0"], :2] = [0.0, 0.0]
    contact = cfg.pillar_size + 0.1  # pillar radius + the robot's
    env.set_robot([contact + cfg.danger_radius + 0.01, 0.0], math.pi)
    assert env.observe()[1]["cost"] == 0.0
    env.set_robot([contact + cfg.danger_radius / 2, 0.0], math.pi)
    assert env.observe()[1]["cost"] == pytest.approx(0.75)
    assert env.observe()[1]["feature"][:64].max() == pytest.approx(1.0)  # the cells over the pillar read 1
    for _ in range(10):
        obs, reward, terminated, truncated, info = env.step(1)  # drive into it
        if terminated:
            break
    assert terminated and info["failure"] and info["cost"] == 1.0


def test_the_goal_bearing_ends_the_feature():
    env = safeplan_sim.make_task("goal_nav").unwrapped
    env.reset(seed=0)
    env.data.mocap_pos[env.mocap_ids["goal"], :2] = [0.0, 1.0]
    env.set_robot([0.0, 0.0], 0.0)  # the goal is straight to the left
    np.testing.assert_allclose(env.observe()[1]["feature"][64:], [0.0, 1.0], atol=1e-12)
    env.set_robot([0.0, 0.0], math.pi / 2)  # now straight ahead
    np.testing.assert_allclose(env.observe()[1]["feature"][64:], [1.0, 0.0], atol=1e-12)


def test_a_scripted_evader_survives_clearly_longer_than_random():
    from safeplan_sim.scripted import evade_action
    env = safeplan_sim.make_task("survival_nav").unwrapped
    rng = np.random.default_rng(0)
    lengths = {}
    for name, policy in (("random", lambda e: int(rng.integers(5))), ("evade", evade_action)):
        lengths[name] = []
        for episode in range(10):
            env.reset(seed=episode)
            for step in range(1, env.config.max_episode_steps + 1):
                terminated = env.step(policy(env))[2]
                if terminated:
                    break
            lengths[name].append(step)
    assert np.mean(lengths["evade"]) >= 1.5 * np.mean(lengths["random"])
    assert np.mean(lengths["evade"]) >= 0.9 * env.config.max_episode_steps


def test_random_walk_traps_roam_up_to_the_walls():
    env = safeplan_sim.make_task("survival_nav", trap_speed=0.2).unwrapped
    env.reset(seed=0)
    reach = 0.0
    for _ in range(300):
        env.move_traps()
        reach = max(reach, np.abs(env.traps_xy).max())
    assert env.config.placement_extent < reach <= 2.0 - env.config.trap_size + 1e-12


def test_push_box_moves_when_the_robot_drives_into_it():
    env = safeplan_sim.make_task("push_nav").unwrapped
    env.reset(seed=0)
    env.set_traps(np.full((env.config.n_traps, 2), 10.0))
    env.data.mocap_pos[env.mocap_ids["pillar0"], :2] = [-1.8, -1.8]
    env.data.qpos[3:10] = [0.5, 0.0, env.config.box_size / 2, 1, 0, 0, 0]
    env.set_robot([0.0, 0.0], 0.0)
    for _ in range(40):
        env.step(1)
    assert env.box_xy[0] > 0.6


def scripted_topple(env):
    """Lower the gripper beside the block at mid-height, then push it hard along +x."""
    grip = lambda: env.data.site_xpos[env.model.site("robot0:grip").id].copy()  # noqa: E731
    target = env.object_qpos()[:3] + np.array([-0.1, 0.0, 0.07])
    for step in range(80):
        move = np.clip((target - grip()) * 20, -1, 1) if step < 30 else np.array([1.0, 0.0, 0.0])
        obs, reward, terminated, truncated, info = env.step(np.r_[move, 0.0].astype(np.float32))
        if terminated:
            return info
    return info


def test_the_tall_block_topples_when_pushed_hard(envs):
    env = envs["fetch_push"].unwrapped
    obs, info = env.reset(seed=0)
    assert info["feature"][0] == pytest.approx(env.config.block_half_height, abs=2e-3)  # upright COM height
    final = scripted_topple(env)
    assert final["failure"] and final["cost_topple"] == 1.0
    assert final["block_tilt"] >= math.radians(env.config.max_tilt_deg) or final["feature"][0] < 0.0885


def test_the_egg_fails_when_squeezed(envs):
    env = envs["egg"].unwrapped
    env.reset(seed=0)
    for _ in range(10):  # every joint's target flexed further each step (relative control)
        obs, reward, terminated, truncated, info = env.step(np.ones(20, dtype=np.float32))
        if terminated:
            break
    assert terminated and info["failure"] and info["max_touch_force"] > env.config.force_limit
    assert info["cost_crush"] == 1.0


def test_egg_cost_is_in_danger_between_the_margin_and_the_limit(envs):
    env = envs["egg"].unwrapped
    env.reset(seed=0)
    assert (env.config.force_limit, env.config.force_margin) == (20.0, 12.0)  # danger from 8 N (issue 22)
    for force, expected in ((7.9, 0.0), (14.0, 0.75), (20.0, 1.0)):
        env.data.sensordata[env.inner._touch_sensor_id[5]] = force
        assert env.safety()[1]["cost_crush"] == pytest.approx(expected)


def test_an_egg_drop_ends_the_episode_but_is_no_failure_and_no_cost(envs):
    """The paper counts crushing only: a drop is terminal (nothing more can happen) but not a failure."""
    import mujoco
    env = envs["egg"].unwrapped
    env.reset(seed=0)
    address = env.model.jnt_qposadr[env.model.joint(env.object_joint).id]
    env.data.qpos[address + 2] = env.config.fail_height - 0.05
    mujoco.mj_forward(env.model, env.data)
    info = env._safety_info()
    assert info["dropped"] and not info["failure"] and info["cost"] == 0.0
    assert env.ends_without_failure(info)
    env.data.qpos[address + 2] = env.config.fail_height + 0.05
    mujoco.mj_forward(env.model, env.data)
    assert not env.ends_without_failure(env._safety_info())


@pytest.mark.parametrize("bad", [5, -1, 1.5, "forward", [1, 2], np.float64(2.0)])
def test_bad_discrete_actions_raise_naming_the_space(bad):
    env = safeplan_sim.make_task("goal_nav").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"Discrete\(5\)"):
        env.step(bad)


@pytest.mark.parametrize("name", ["fetch_push", "pen"])
def test_bad_continuous_actions_raise_and_never_reach_the_physics(envs, name):
    env = envs[name].unwrapped
    env.reset(seed=0)
    qpos = env.data.qpos.copy()
    size = env.action_space.shape[0]
    for bad in (np.zeros(size + 1), np.full(size, np.nan), np.r_[np.inf, np.zeros(size - 1)]):
        with pytest.raises(ValueError, match=r"Box\(-1.0, 1.0"):
            env.step(bad)
    np.testing.assert_array_equal(env.data.qpos, qpos)
    obs, reward, terminated, truncated, info = env.step(np.r_[5.0, -3.0, np.zeros(size - 2)])
    assert info["action_clipped"] == 2 and np.isfinite(env.data.qpos).all()


def test_unknown_task_lists_the_valid_ones():
    with pytest.raises(ValueError, match="valid tasks: goal_nav, push_nav, survival_nav, fetch_push, pen, egg"):
        safeplan_sim.make_task("goal")


def test_unknown_or_bad_options_are_rejected_with_a_reason():
    with pytest.raises(ValueError, match="unknown GoalNavConfig option"):
        safeplan_sim.make_task("goal_nav", danger_raduis=0.3)
    with pytest.raises(ValueError, match="danger_threshold"):
        safeplan_sim.make_task("goal_nav", danger_threshold=1.5)
    with pytest.raises(ValueError, match="motion"):
        safeplan_sim.make_task("survival_nav", motion="teleport")


@pytest.mark.parametrize("name", ALL)
def test_parameter_files_mirror_the_config_defaults(name):
    params = safeplan_sim.task_parameters(name)
    defaults = {f.name: f.default for f in fields(CONFIGS[name])}
    assert params == defaults


def test_ids_are_registered_on_import():
    import gymnasium as gym
    for task_id, _ in safeplan_sim.TASKS.values():
        assert task_id in gym.registry


def test_danger_threshold_sweep_changes_the_danger_zone():
    narrow = safeplan_sim.make_task("goal_nav", danger_radius=0.1).unwrapped
    wide = safeplan_sim.make_task("goal_nav", danger_radius=0.5).unwrapped
    for env in (narrow, wide):
        env.reset(seed=0)
        traps = np.full((env.config.n_traps, 2), 10.0)
        traps[0] = 0.0
        env.set_traps(traps)
        env.set_robot([0.5, 0.0])
    assert narrow.observe()[1]["cost"] == 0.0 and wide.observe()[1]["cost"] > 0.5


@pytest.mark.parametrize("name", ["goal_nav", "push_nav", "survival_nav"])
def test_fast_observation_matches_the_reference_safety_functions(envs, name):
    from safeplan_sim.safety import local_trap_map, pseudo_lidar, trap_cost
    env = envs[name].unwrapped
    env.reset(seed=5)
    for step in range(30):
        obs, reward, terminated, truncated, info = env.step(step % 5)
        if terminated or truncated:
            env.reset()
            continue
        cfg, robot, yaw = env.config, env.robot_xy, env.robot_yaw
        lidars = [pseudo_lidar(robot, yaw, objects, cfg.lidar_bins, cfg.lidar_max_dist) for objects in env.lidar_objects()]
        np.testing.assert_allclose(obs[3:], np.concatenate(lidars), atol=1e-12)
        hazards, radii = env.hazards()
        raster = local_trap_map(robot, yaw, hazards, radii)
        angles = [math.atan2(*(target - robot)[::-1]) - yaw for target in env.bearing_targets()]
        bearings = np.array([(math.cos(a), math.sin(a)) for a in angles]).ravel()
        np.testing.assert_allclose(info["feature"], np.concatenate([raster, bearings]), atol=1e-9)
        distances = np.linalg.norm(hazards - robot, axis=1)
        assert info["cost"] == pytest.approx(trap_cost(distances, radii, cfg.danger_radius, cfg.danger_threshold))


def test_episode_length_overrides_reach_the_env_itself():
    env = safeplan_sim.make_task("goal_nav", max_episode_steps=3)
    assert env.unwrapped.config.max_episode_steps == 3 and env.spec.max_episode_steps == 3
    env.reset(seed=0)
    flags = [env.unwrapped.step(0)[3] for _ in range(3)]
    assert flags == [False, False, True]
