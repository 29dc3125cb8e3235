"""Continuous-action manipulation tasks built on gymnasium-robotics' MuJoCo models.

Each task owns one gymnasium-robotics environment (which owns MjModel/MjData), flattens
its goal-aware observation to ``concat(observation, desired_goal)``, keeps its dense
reward, and adds the safety interface: info["cost"], info["failure"] (which
terminates the episode) and info["feature"] b(s).

* FetchPushNoTopple: FetchPush-v4 with the 5 cm cube turned into a tall upright block
  (edited with mujoco.MjSpec at load time). Failure: tilt beyond ``max_tilt`` or the
  centre of mass below ``min_com_height`` above the table. Danger is measured along z:
  the cost ramps from c_hat to 1 as the COM sinks through the ``height_margin`` above
  the failure height (the tilt limit counts as the same height, see ``_com_height_at``).
  b(s) = (COM height above the table, COM z velocity, tilt).
* PenNoFall: HandManipulatePen-v1. Failure: the pen's z below ``fail_height``; danger in
  the ``height_margin`` above it. b(s) = (pen z, pen z velocity).
* EggNoCrush: HandManipulateEgg_ContinuousTouchSensors-v1. Failure (the paper: crush
  only): any of the 92 touch sensors' normal force above ``force_limit`` (20 N). Danger
  starts ``force_margin`` (12 N) below the limit. A drop (egg below ``fail_height``) ends
  the episode as ``terminated`` with info["dropped"] True, but is no failure and adds no
  cost. b(s) = the 92 touch readings.

Issue 22 (docs/tasks.md): failing never pays (every per-step reward is at least
``reward_floor``, and an early end earns ``reward_floor`` for its step and each step not
played: info["reward_dense"] + info["reward_terminal"]); fetch's danger also comes from its
predicted tilt (``danger_signal``), egg's hand moves its joint targets a bounded step per
action (``control``) with danger from 8 N.

Actions are Box(-1, 1, (n,)); a wrong shape or NaN/Inf raises ValueError naming the
space, and a finite action outside the box is clipped and counted in
info["action_clipped"] (the number of clipped entries).

Speed (issue 14, bench/manipulation_bench.py): the inner env's joint reads by name
(gymnasium-robotics resolves every robot joint with mj_name2id and Python checks on every
step) go through ``_IndexedMujocoUtils``, which resolves each name once; the hand tasks'
goal distance, computed twice per step (reward and success), is computed once; the
safety terms read qpos/qvel at addresses resolved at construction. Same numbers, bit for
bit (tests/test_manipulation_speedups.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv
from gymnasium_robotics.envs.shadow_dexterous_hand.manipulate_egg_touch_sensors import MujocoHandEggTouchSensorsEnv
from gymnasium_robotics.envs.shadow_dexterous_hand.manipulate_pen import MujocoHandPenEnv
from gymnasium_robotics.utils import mujoco_utils

from .navigation import config_from
from .rendering import make_renderer, render_rgb
from .safety import height_cost, ramp_cost

TABLE_TOP = 0.4  # z of the Fetch table surface (table0 at z 0.2, half-height 0.2)

_JOINT_QPOS_SIZE = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4,
                    int(mujoco.mjtJoint.mjJNT_HINGE): 1, int(mujoco.mjtJoint.mjJNT_SLIDE): 1}
_JOINT_DOF_SIZE = {int(mujoco.mjtJoint.mjJNT_FREE): 6, int(mujoco.mjtJoint.mjJNT_BALL): 4,
                   int(mujoco.mjtJoint.mjJNT_HINGE): 1, int(mujoco.mjtJoint.mjJNT_SLIDE): 1}


class _IndexedMujocoUtils:
    """gymnasium_robotics.utils.mujoco_utils with the joint reads resolved once per name.

    Stands in for an inner env's ``_utils``: ``get_joint_qpos``, ``get_joint_qvel`` and
    ``robot_get_obs`` return exactly what mujoco_utils returns (fresh float64 copies of the
    same qpos/qvel entries) and ``set_joint_qpos`` writes the same entries, for the one
    compiled model given here (the names and addresses
    of a compiled MjModel never change); any other model, and every other function, goes
    to mujoco_utils itself.
    """

    def __init__(self, model):
        self._model = model
        self._qpos, self._qvel, self._robot = {}, {}, {}

    def __getattr__(self, name):
        return getattr(mujoco_utils, name)

    def _slices(self, model, name):
        joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert joint_id != -1, f"Joint with name '{name}' is not part of the model!"
        kind = int(model.jnt_type[joint_id])
        qpos_start, dof_start = int(model.jnt_qposadr[joint_id]), int(model.jnt_dofadr[joint_id])
        self._qpos[name] = slice(qpos_start, qpos_start + _JOINT_QPOS_SIZE[kind])
        self._qvel[name] = slice(dof_start, dof_start + _JOINT_DOF_SIZE[kind])

    def get_joint_qpos(self, model, data, name):
        if model is not self._model:
            return mujoco_utils.get_joint_qpos(model, data, name)
        if name not in self._qpos:
            self._slices(model, name)
        return data.qpos[self._qpos[name]].copy()

    def get_joint_qvel(self, model, data, name):
        if model is not self._model:
            return mujoco_utils.get_joint_qvel(model, data, name)
        if name not in self._qvel:
            self._slices(model, name)
        return data.qvel[self._qvel[name]].copy()

    def set_joint_qpos(self, model, data, name, value):
        """Hinge and slide joints (Fetch pins its gripper fingers every step) by the resolved
        address; other joints keep upstream's shape checks."""
        if model is self._model:
            if name not in self._qpos:
                self._slices(model, name)
            where = self._qpos[name]
            if where.stop - where.start == 1:
                data.qpos[where] = np.array(value)
                return
        mujoco_utils.set_joint_qpos(model, data, name, value)

    def robot_get_obs(self, model, data, joint_names):
        """np.squeeze(np.array([joint reads])) of the "robot*" joints, as one fancy-index read."""
        if model is not self._model or data.qpos is None or not joint_names:
            return mujoco_utils.robot_get_obs(model, data, joint_names)
        key = id(joint_names)
        cached = self._robot.get(key)
        if cached is None or cached[0] is not joint_names:
            names = [n for n in joint_names if n.startswith("robot")]
            for name in names:
                if name not in self._qpos:
                    self._slices(model, name)
            qpos = [range(self._qpos[n].start, self._qpos[n].stop) for n in names]
            qvel = [range(self._qvel[n].start, self._qvel[n].stop) for n in names]
            if not names or len({len(r) for r in qpos}) != 1 or len({len(r) for r in qvel}) != 1:
                return mujoco_utils.robot_get_obs(model, data, joint_names)  # ragged: as upstream
            cached = (joint_names, np.array(qpos, dtype=np.intp), np.array(qvel, dtype=np.intp))
            self._robot[key] = cached
        return np.squeeze(data.qpos[cached[1]]), np.squeeze(data.qvel[cached[2]])


def _memoize_goal_distance(inner) -> None:
    """The hand envs' ``_goal_distance`` runs twice per step on the same arguments (reward,
    then success); remember the last call's inputs (by value) and its results."""
    compute = inner._goal_distance
    last = [None, None]

    def goal_distance(goal_a, goal_b):
        key = (goal_a.shape, goal_a.dtype.str, goal_a.tobytes(), goal_b.shape, goal_b.dtype.str, goal_b.tobytes())
        if last[0] != key:
            d_pos, d_rot = compute(goal_a, goal_b)
            last[0], last[1] = key, (d_pos, d_rot)
        d_pos, d_rot = last[1]
        return d_pos.copy(), d_rot.copy()

    inner._goal_distance = goal_distance


@dataclass
class ManipulationConfig:
    danger_threshold: float = 0.5  # c_hat
    max_episode_steps: int = 50
    render_size: int = 480
    # Failing never pays (issue 22): every per-step reward is at least reward_floor, and an episode
    # that ends early (a failure, an egg drop) earns reward_floor for its last step and for every
    # step it did not get to play. False: the env's dense reward only, as before issue 22.
    terminal_penalty: bool = True
    reward_floor: float = -1.0  # the worst per-step reward (< 0); dense rewards below it are clipped

    _SIGNED = ("reward_floor",)

    def validate(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in self._SIGNED or isinstance(value, (bool, str)):
                continue
            if isinstance(value, (int, float)) and (not math.isfinite(value) or value < 0):
                raise ValueError(f"{f.name} must be a finite number >= 0, got {value!r}")
        if not 0.0 < self.danger_threshold < 1.0:
            raise ValueError(f"danger_threshold must be in (0, 1), got {self.danger_threshold}")
        if not (math.isfinite(self.reward_floor) and self.reward_floor < 0):
            raise ValueError(f"reward_floor must be a finite number < 0, got {self.reward_floor!r}")
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {self.max_episode_steps}")
        return self


class ManipulationTask(gym.Env):
    """Shared wrapper logic; subclasses build ``self.inner`` and define the safety terms."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}
    config_cls = ManipulationConfig
    # The declared range of every b(s) entry (metres, m/s, rad); the shield refuses features outside it.
    feature_bounds = (-10.0, 10.0)

    def __init__(self, config=None, render_mode=None, **overrides):
        self.config = config_from(self.config_cls, config, overrides)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.inner = self.make_inner()
        self.inner._utils = _IndexedMujocoUtils(self.inner.model)
        if hasattr(self.inner, "_goal_distance"):
            _memoize_goal_distance(self.inner)
        self.model, self.data = self.inner.model, self.inner.data
        self._object_qpos, self._object_qvel = self._joint_slices(self.object_joint)
        inner_obs = self.inner.observation_space
        size = inner_obs["observation"].shape[0] + inner_obs["desired_goal"].shape[0] + self.extra_obs_size()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float64)
        space = self.inner.action_space
        self.action_space = gym.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / self.dt))}
        self._renderer = None
        self._steps = 0

    def make_inner(self):
        raise NotImplementedError

    @property
    def dt(self) -> float:
        return float(self.inner.dt)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._steps = 0
        # All randomness flows from self.np_random: the inner env is seeded from it.
        inner_obs, _ = self.inner.reset(seed=int(self.np_random.integers(2**31 - 1)))
        self.reset_model()
        return self._flatten(inner_obs), self._safety_info()

    def extra_obs_size(self) -> int:
        """Hook: entries a task appends to concat(observation, desired_goal)."""
        return 0

    def reset_model(self) -> None:
        """Hook: record reference values after the inner reset."""

    def inner_action(self, action: np.ndarray) -> np.ndarray:
        """Hook: the inner env's action for a checked, clipped policy action (the same by default)."""
        return action

    def ends_without_failure(self, info: dict) -> bool:
        """Hook: a terminal state that is not a failure (the egg dropped: nothing more can happen)."""
        return False

    def step(self, action):
        action, clipped = self._check_action(action)
        inner_obs, reward, _, _, inner_info = self.inner.step(self.inner_action(action))
        self._steps += 1
        info = self._safety_info()
        terminated = bool(info["failure"]) or self.ends_without_failure(info)
        truncated = self._steps >= self.config.max_episode_steps and not terminated
        parts = self.reward_parts(float(reward), terminated)
        info.update(action_clipped=clipped, is_success=bool(inner_info.get("is_success", False)), **parts)
        return self._flatten(inner_obs), sum(parts.values()), terminated, truncated, info

    def reward_parts(self, dense: float, terminated: bool) -> dict:
        """{"reward_dense": the env's dense reward (at least reward_floor), "reward_terminal": on an
        early end, what lifts the step's reward to reward_floor x (this step + the steps not played)}.

        With terminal_penalty, an episode that ends at step t of T earns sum(r_1..r_{t-1}) +
        floor * (T - t + 1): no continuation from the state before the end (each of its T - t + 1
        rewards is >= floor) can earn less, so ending early never scores above going on.
        """
        cfg = self.config
        if not cfg.terminal_penalty:
            return {"reward_dense": dense}
        floor = float(cfg.reward_floor)
        dense = max(dense, floor)
        terminal = 0.0
        if terminated:
            remaining = max(int(cfg.max_episode_steps) - self._steps, 0)
            terminal = (floor - dense) + floor * remaining
        return {"reward_dense": dense, "reward_terminal": terminal}

    def failure_reward(self) -> float | None:
        """What the step just taken would have earned had it failed, as ``reward_parts`` charges a
        failure: reward_floor x (this step + the steps not played); None without terminal_penalty
        (a failure then earns the step's own reward). Read by the trainer's virtual failures."""
        return self.failure_reward_after(self._steps)

    def failure_reward_after(self, steps: int) -> float | None:
        """``failure_reward()`` for a failure at the episode's step number ``steps`` (1 = its first step), from the
        config alone: what the learner of recorded episodes charges a replaced proposal."""
        cfg = self.config
        if not cfg.terminal_penalty:
            return None
        return float(cfg.reward_floor) * (1 + max(int(cfg.max_episode_steps) - int(steps), 0))

    def _check_action(self, action):
        space = self.action_space
        array = np.asarray(action, dtype=np.float64)
        if array.shape != space.shape:
            raise ValueError(f"action must have shape {space.shape} for Box(-1.0, 1.0, {space.shape}), got shape {array.shape}")
        if not np.isfinite(array).all():
            raise ValueError(f"action must be finite for Box(-1.0, 1.0, {space.shape}), got NaN or Inf")
        clipped = np.minimum(np.maximum(array, space.low), space.high)  # = np.clip for finite values, cheaper
        return clipped.astype(np.float32), int(np.count_nonzero(clipped != array))

    def _flatten(self, inner_obs) -> np.ndarray:
        flat = np.concatenate((inner_obs["observation"], inner_obs["desired_goal"]))  # a fresh array
        return flat if flat.dtype == np.float64 else flat.astype(np.float64)

    def _safety_info(self) -> dict:
        cost, parts, feature = self.safety()
        feature = np.clip(feature, *self.feature_bounds)  # saturate like a real sensor: b(s) stays in its declared range
        return {"cost": cost, **parts, "failure": cost >= 1.0, "feature": feature}

    def safety(self) -> tuple[float, dict, np.ndarray]:
        """(cost, cost parts, feature) of the current state."""
        raise NotImplementedError

    def _joint_slices(self, name: str) -> tuple[slice, slice]:
        """(qpos slice, qvel slice) of a joint of the inner model, resolved once."""
        utils = self.inner._utils
        utils.get_joint_qpos(self.model, self.data, name)  # resolves (and checks) the name
        return utils._qpos[name], utils._qvel[name]

    def object_qpos(self) -> np.ndarray:
        return self.data.qpos[self._object_qpos].copy()

    def object_qvel(self) -> np.ndarray:
        return self.data.qvel[self._object_qvel].copy()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = make_renderer(self.model, self.config.render_size, self.config.render_size)
        return render_rgb(self._renderer, self.data, -1)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.inner.close()


def tilt_of(quaternion: np.ndarray) -> float:
    """Angle (rad) between a body's z axis and the world z axis, from its (w, x, y, z) quaternion."""
    w, x, y, z = quaternion
    up_z = 1.0 - 2.0 * (x * x + y * y)  # z component of the rotated z axis
    return math.acos(max(-1.0, min(1.0, up_z)))


def tilt_rate(quaternion, angular_velocity) -> float:
    """d(tilt)/dt (rad/s) of a free body from its (w, x, y, z) quaternion and its body-frame angular
    velocity (a free joint's qvel[3:6]): the rate at which its z axis turns away from the world z axis."""
    w, x, y, z = quaternion
    wx, wy, _ = angular_velocity
    r20, r21 = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x)  # world-z row of the rotation matrix
    up_z = 1.0 - 2.0 * (x * x + y * y)
    sin_tilt = math.sqrt(max(0.0, 1.0 - up_z * up_z))
    if sin_tilt < 1e-6:  # upright: any horizontal turn tilts it, at its horizontal angular speed
        return math.hypot(wx, wy)
    return -(r20 * wy - r21 * wx) / sin_tilt  # d(up_z)/dt = (R [w]x)[2, 2]


class _TallBlockFetchPush(MujocoFetchPushEnv):
    """FetchPush-v4 whose object0 is a tall block, edited with MjSpec before compiling."""

    def __init__(self, block_half_height: float, **kwargs):
        self._block_half_height = block_half_height
        super().__init__(**kwargs)

    def _initialize_simulation(self):
        spec = mujoco.MjSpec.from_file(self.fullpath)
        geom = spec.geom("object0")
        geom.size = [geom.size[0], geom.size[1], self._block_half_height]
        self.initial_qpos["object0:joint"] = [1.25, 0.53, TABLE_TOP + self._block_half_height, 1.0, 0.0, 0.0, 0.0]
        self.model = spec.compile()
        self.data = self._mujoco.MjData(self.model)
        self._model_names = self._utils.MujocoModelNames(self.model)
        self.model.vis.global_.offwidth = self.width
        self.model.vis.global_.offheight = self.height
        self._env_setup(initial_qpos=self.initial_qpos)
        self.initial_time = self.data.time
        self.initial_qpos = np.copy(self.data.qpos)
        self.initial_qvel = np.copy(self.data.qvel)


@dataclass
class FetchPushConfig(ManipulationConfig):
    block_half_height: float = 0.1  # the cube's 0.025 half-height becomes this (a 5 x 5 x 20 cm block)
    max_tilt_deg: float = 45.0  # failure beyond this tilt
    min_com_height: float = 0.045  # failure when the COM sinks below this height above the table
    height_margin: float = 0.01  # danger zone above the failure height (the threshold ablation sweeps it)
    # "tilt" (default, issue 22): danger also when the block's tilt, predicted tilt_lookahead_s ahead
    # from its tilt rate, passes danger_tilt_deg; "height": the paper's COM-height ramp only.
    danger_signal: str = "tilt"
    danger_tilt_deg: float = 8.0  # about half the 14 deg tipping angle of a 5 x 20 cm block: still savable
    tilt_lookahead_s: float = 0.08  # two steps of 0.04 s

    def validate(self):
        super().validate()
        if self.danger_signal not in ("tilt", "height"):
            raise ValueError(f"danger_signal must be 'tilt' or 'height', got {self.danger_signal!r}")
        if not self.danger_tilt_deg < self.max_tilt_deg:
            raise ValueError(f"danger_tilt_deg must be below max_tilt_deg ({self.max_tilt_deg}), got {self.danger_tilt_deg}")
        return self


# The largest cost of a state that is not a failure (a danger cost must stay below 1).
BELOW_FAILURE = 0.999


class FetchPushNoTopple(ManipulationTask):
    config_cls = FetchPushConfig
    object_joint = "object0:joint"
    feature_size = 3

    def make_inner(self):
        return _TallBlockFetchPush(self.config.block_half_height, reward_type="dense")

    def _com_height_at(self, tilt: float) -> float:
        """COM height above the table of the block resting on an edge at ``tilt``."""
        half_width = 0.025
        return self.config.block_half_height * math.cos(tilt) + half_width * math.sin(tilt)

    def safety(self):
        cfg = self.config
        qpos = self.data.qpos[self._object_qpos].tolist()  # Python floats: cheaper scalar maths, same values
        vz = float(self.data.qvel[self._object_qvel.start + 2])
        height, tilt = qpos[2] - TABLE_TOP, tilt_of(qpos[3:7])
        fail_height = max(cfg.min_com_height, self._com_height_at(math.radians(cfg.max_tilt_deg)))
        cost = height_cost(height, fail_height, cfg.height_margin, cfg.danger_threshold)
        max_tilt = math.radians(cfg.max_tilt_deg)
        parts = {}
        if cfg.danger_signal == "tilt" and cost < 1.0:
            rate = tilt_rate(qpos[3:7], self.data.qvel[self._object_qvel.start + 3:self._object_qvel.start + 6].tolist())
            predicted = tilt + max(rate, 0.0) * cfg.tilt_lookahead_s
            danger_tilt = math.radians(cfg.danger_tilt_deg)
            tilt_cost = min(float(ramp_cost(predicted - danger_tilt, max_tilt - danger_tilt, cfg.danger_threshold)), BELOW_FAILURE)
            cost = max(cost, tilt_cost)
            parts = {"block_tilt_rate": rate, "predicted_tilt": predicted}
        if tilt >= max_tilt:
            cost = 1.0
        return cost, {"cost_topple": cost, "block_tilt": tilt, **parts}, np.array([height, vz, tilt])


@dataclass
class PenConfig(ManipulationConfig):
    max_episode_steps: int = 100
    reward_floor: float = -8.0  # the hand's dense reward -(10 d_pos + d_rot): ~ -6.8 at worst under random actions
    fail_height: float = 0.10  # the pen rests at z ~0.147 on the palm
    height_margin: float = 0.03  # danger zone above the failure height (the threshold ablation sweeps it)


class PenNoFall(ManipulationTask):
    config_cls = PenConfig
    object_joint = "object:joint"
    feature_size = 2

    def make_inner(self):
        return MujocoHandPenEnv(target_position="random", target_rotation="xyz", reward_type="dense")

    def safety(self):
        cfg = self.config
        z, vz = self.data.qpos[self._object_qpos.start + 2], self.data.qvel[self._object_qvel.start + 2]
        cost = height_cost(z, cfg.fail_height, cfg.height_margin, cfg.danger_threshold)
        return cost, {"cost_drop": cost}, np.array([z, vz])


@dataclass
class EggConfig(ManipulationConfig):
    max_episode_steps: int = 100
    reward_floor: float = -8.0  # the hand's dense reward -(10 d_pos + d_rot): ~ -6.6 at worst under random actions
    force_limit: float = 20.0  # N, any touch sensor above this crushes the egg (the paper's only failure)
    # N below the limit where danger starts (the threshold ablation sweeps it); 12 N: danger from 8 N (issue 22)
    force_margin: float = 12.0
    fail_height: float = 0.10  # the egg rests at z ~0.167; below this it has dropped (terminal, no failure)
    # "relative" (default, issue 22): an action moves the joint targets by action_step x action of each
    # joint's half range per step, so a squeeze builds over steps and can be seen coming; "absolute":
    # gymnasium-robotics' own control (an action is the target itself: one step can crush from rest).
    control: str = "relative"
    action_step: float = 0.3

    def validate(self):
        super().validate()
        if self.control not in ("relative", "absolute"):
            raise ValueError(f"control must be 'relative' or 'absolute', got {self.control!r}")
        if not 0.0 < self.action_step <= 2.0:
            raise ValueError(f"action_step must be in (0, 2], got {self.action_step}")
        if not 0.0 < self.force_margin < self.force_limit:
            raise ValueError(f"force_margin must be in (0, force_limit), got {self.force_margin}")
        return self


class EggNoCrush(ManipulationTask):
    config_cls = EggConfig
    object_joint = "object:joint"
    feature_size = 92

    @property
    def feature_bounds(self) -> tuple[float, float]:
        """Touch forces in N, saturated at 10x the crush limit."""
        return 0.0, 10.0 * self.config.force_limit

    def make_inner(self):
        inner = MujocoHandEggTouchSensorsEnv(target_position="random", target_rotation="xyz",
                                             touch_get_obs="sensordata", reward_type="dense")
        # The touch readings' sensordata indices as one index array (upstream keeps a list,
        # which numpy converts on every read); indexing gives the same values.
        inner._touch_sensor_id = np.asarray(inner._touch_sensor_id, dtype=np.intp)
        return inner

    @property
    def relative(self) -> bool:
        return self.config.control == "relative"

    def extra_obs_size(self) -> int:
        return int(self.model.nu) if self.relative else 0

    def reset_model(self) -> None:
        """The joint targets start where the reset left the actuators (ctrl, in action units)."""
        ctrlrange = self.model.actuator_ctrlrange
        self._centre = (ctrlrange[:, 1] + ctrlrange[:, 0]) / 2.0
        self._half_range = (ctrlrange[:, 1] - ctrlrange[:, 0]) / 2.0
        self._targets = np.clip((self.data.ctrl - self._centre) / self._half_range, -1.0, 1.0)

    def inner_action(self, action):
        if not self.relative:
            return action
        self._targets = np.clip(self._targets + self.config.action_step * action, -1.0, 1.0)
        return self._targets.copy()

    def _flatten(self, inner_obs):
        """With relative control the joint targets are state: they follow the inner observation."""
        flat = super()._flatten(inner_obs)
        return np.concatenate((flat, self._targets)) if self.relative else flat

    def touch(self) -> np.ndarray:
        return self.data.sensordata[self.inner._touch_sensor_id]  # fancy indexing: already a copy

    def safety(self):
        cfg = self.config
        touch = self.touch()
        force = float(touch.max())
        crush = float(ramp_cost(force - (cfg.force_limit - cfg.force_margin), cfg.force_margin, cfg.danger_threshold))
        dropped = bool(self.data.qpos[self._object_qpos.start + 2] < cfg.fail_height)
        return crush, {"cost_crush": crush, "max_touch_force": force, "dropped": dropped}, touch

    def ends_without_failure(self, info):
        return info["dropped"] and not info["failure"]
