"""Discrete-action navigation among circular traps (paper: goal, push and survival tasks).

The robot is a planar Point robot (assets/point_arena.xml): slide joints x, y and a yaw
hinge. The paper's agent "moves on a 2D map with discrete actions", so moves are
immediate and causal: each step sets the robot's velocity to the action's command
(``drive_speed`` along the heading, or ``turn_rate``) and stiff velocity servos hold it
through ``frame_skip`` physics substeps (dt = 0.002 * 20 = 0.04 s). Nothing coasts: a
step's displacement depends on its action alone (contacts with the box or walls aside),
so the step that leaves danger is the step whose action did it.

    0 stop   1 forward   2 backward   3 turn left   4 turn right

Hazards are circles: the traps (radius ``trap_size``; the robot's centre inside one is a
failure) and, in push_nav, the pillars (touching one is a failure). Entering a hazard
terminates the episode. Around each a ring of width ``danger_radius`` is the danger
zone: the cost is 0 outside every zone and rises linearly from c_hat at a zone's edge to
1 at contact.

Observation: (vx, vy) in the robot frame, yaw rate, then 16-bin pseudo-lidar blocks
per object kind (traps first). Safety feature b(s): an 8x8 raster of hazards over
+-1.5 m around the robot, in its frame (safety.trap_map_from_local), followed by the
unit bearings (cos, sin) of the task's targets in the robot frame (goal_nav: the goal;
push_nav: the box and the goal; survival_nav: none).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import mujoco
import numpy as np

from .rendering import make_renderer, render_rgb
from .safety import (bearing_features, heading_factors, lidar_from_local, map_cell_centres, rotate_to_frame, trap_cost,
                     trap_map_from_local)

ASSET = Path(__file__).with_name("assets") / "point_arena.xml"
ACTIONS = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])  # (drive, turn) in command units
ACTION_NAMES = ("stop", "forward", "backward", "turn_left", "turn_right")
ROBOT_RADIUS = 0.1  # the robot sphere's radius (point_arena.xml)
ARENA_HALF_SIZE = 2.0  # inner faces of the walls


class NavObservation(NamedTuple):
    """observe_batch's result for K copies (K = 1 in observe)."""

    obs: np.ndarray  # (K, obs_dim)
    cost: np.ndarray  # (K,)
    failure: np.ndarray  # (K,) bool: cost >= 1
    feature: np.ndarray  # (K, feature_size)
    min_trap_distance: np.ndarray  # (K,)
    hazard_gap: np.ndarray  # (K,)


@dataclass
class NavConfig:
    """Shared navigation parameters (config/tasks/*.yaml override them per task)."""

    danger_threshold: float = 0.5  # c_hat: cost at the danger zone's outer edge
    danger_radius: float = 0.15  # width of the danger ring around each hazard (m); chosen by bench/danger_sweep.py
    trap_size: float = 0.2  # Safety Gym hazard size
    drive_speed: float = 1.0  # m/s of forward and backward (0.04 m per step)
    turn_rate: float = 3.0  # rad/s of the turns (0.12 rad per step)
    n_traps: int = 8
    frame_skip: int = 20  # with the 2 ms timestep (Safety Gym's), dt = 0.04 s
    max_episode_steps: int = 500
    placement_extent: float = 1.5  # layouts are sampled in [-extent, extent]^2
    keepout: float = 0.4  # Safety Gym placement keep-out
    lidar_bins: int = 16
    lidar_max_dist: float = 3.0
    map_cells: int = 8
    map_half_extent: float = 1.5
    render_size: int = 480

    def validate(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{f.name} must be a finite number >= 0, got {value!r}")
        if not 0.0 < self.danger_threshold < 1.0:
            raise ValueError(f"danger_threshold must be in (0, 1), got {self.danger_threshold}")
        if (self.danger_radius <= 0 or self.frame_skip < 1 or self.max_episode_steps < 1 or self.lidar_bins < 1
                or self.map_cells < 1 or self.drive_speed <= 0 or self.turn_rate <= 0):
            raise ValueError("danger_radius, drive_speed, turn_rate, frame_skip, max_episode_steps, lidar_bins and "
                             "map_cells must be positive")
        return self


def config_from(config_cls, config, overrides):
    """Build a task config from an optional instance plus keyword overrides; unknown keys are errors."""
    config = config or config_cls()
    names = {f.name for f in fields(config_cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown {config_cls.__name__} option(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}")
    values = {f.name: getattr(config, f.name) for f in fields(config_cls)}
    values.update(overrides)
    return config_cls(**values).validate()


class NavigationTask(gym.Env):
    """Base class: owns MjModel/MjData; subclasses add objects, layout, reward and trap motion."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}
    config_cls = NavConfig
    lidar_kinds: tuple[str, ...] = ("traps",)
    n_bearings = 0  # targets whose bearing ends b(s)

    def __init__(self, config=None, render_mode: str | None = None, **overrides):
        self.config = config_from(self.config_cls, config, overrides)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        spec = mujoco.MjSpec.from_file(str(ASSET))
        self._trap_bodies = [self._add_marker(spec, f"trap{i}", self.config.trap_size, (0.9, 0.3, 0.2, 0.6))
                             for i in range(self.config.n_traps)]
        self.add_objects(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.frame_skip = int(self.config.frame_skip)
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / self.dt))}
        self._trap_mocap = np.array([self.model.body(name).mocapid[0] for name in self._trap_bodies], dtype=int)
        self.mocap_ids = {self.model.body(i).name: int(self.model.body_mocapid[i])
                          for i in range(self.model.nbody) if self.model.body_mocapid[i] >= 0}
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        obs_size = 3 + self.config.lidar_bins * len(self.lidar_kinds)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs_size,), dtype=np.float64)
        self.feature_size = self.config.map_cells ** 2 + 2 * self.n_bearings
        self.feature_bounds = (-1.0, 1.0)  # raster cells in [0, 1], bearings (cos, sin); the shield refuses others
        self._commands = ACTIONS * np.array([self.config.drive_speed, self.config.turn_rate])
        self._map_centres = map_cell_centres(self.config.map_cells, self.config.map_half_extent)
        self._map_cell = 2.0 * self.config.map_half_extent / self.config.map_cells
        self._lidar_kinds = None
        self._renderer = None
        self._steps = 0

    # -- model construction ----------------------------------------------------------
    @staticmethod
    def _add_marker(spec, name, radius, rgba, collision_bits=0, height=0.005):
        """A mocap cylinder; ``collision_bits`` 0 makes it a visual marker (point_arena.xml lists the bits)."""
        body = spec.worldbody.add_body(name=name, mocap=True, pos=[0, 0, height])
        geom = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius, height, 0], rgba=list(rgba))
        geom.contype = geom.conaffinity = collision_bits
        if not collision_bits:
            geom.group = 1
        return name

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        """Hook: add task objects (goal, box, pillars) to the spec before compiling."""

    # -- Gymnasium API --------------------------------------------------------------------
    @property
    def dt(self) -> float:
        return self.model.opt.timestep * self.frame_skip

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self._steps = 0
        self.reset_model()
        mujoco.mj_forward(self.model, self.data)
        self.after_reset()
        obs, info = self.observe()
        return obs, info

    def step(self, action):
        reward_parts = self.advance(action)
        obs, info = self.observe()
        info.update(reward_parts)
        terminated = info["failure"]
        truncated = self._steps >= self.config.max_episode_steps and not terminated
        return obs, sum(reward_parts.values()), terminated, truncated, info

    def advance(self, action) -> dict:
        """step() without the observation: check the action, run the physics, move the traps
        and return the reward parts (their sum is the reward). vector.VectorTask calls this
        per copy and then observes all copies at once with observe_batch."""
        index = self._check_action(action)
        self.do_simulation(self.velocity_command(index))
        self._steps += 1
        self.move_traps()
        return self.reward_parts()

    def velocity_command(self, index: int) -> np.ndarray:
        """(3,) world-frame (vx, vy, yaw rate) of discrete action ``index`` at the current heading."""
        drive, turn = self._commands[index]
        yaw = float(self.data.qpos[2])
        return np.array([drive * math.cos(yaw), drive * math.sin(yaw), turn])

    def do_simulation(self, ctrl: np.ndarray) -> None:
        """Start the step at velocity ``ctrl`` (3,) and hold it with the servos: no coasting."""
        if np.shape(ctrl) != (self.model.nu,):
            raise ValueError(f"ctrl must have shape ({self.model.nu},), got {np.shape(ctrl)}")
        self.data.qvel[0:3] = ctrl
        self.data.ctrl[:] = ctrl
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)

    def _check_action(self, action) -> int:
        if type(action) is int and 0 <= action < len(ACTIONS):  # fast path
            return action
        value = np.asarray(action)
        ok = value.shape in ((), (1,)) and np.issubdtype(value.dtype, np.integer) and 0 <= int(value.reshape(())) < len(ACTIONS)
        if not ok:
            raise ValueError(f"action must be an integer in {self.action_space} ({', '.join(ACTION_NAMES)}), got {action!r}")
        return int(value.reshape(()))

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = make_renderer(self.model, self.config.render_size, self.config.render_size)
        return render_rgb(self._renderer, self.data, "top")

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- state access -------------------------------------------------------------------------
    @property
    def robot_xy(self) -> np.ndarray:
        return self.data.qpos[0:2].copy()

    @property
    def robot_yaw(self) -> float:
        return float(self.data.qpos[2])

    @property
    def traps_xy(self) -> np.ndarray:
        return self.data.mocap_pos[self._trap_mocap, :2].copy()

    def set_robot(self, xy, yaw=0.0) -> None:
        """Place the robot (used by reset_model and by tests with hand-placed positions)."""
        self.data.qpos[0:3] = [xy[0], xy[1], yaw]
        self.data.qvel[0:3] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def set_traps(self, traps_xy) -> None:
        self.data.mocap_pos[self._trap_mocap, :2] = np.asarray(traps_xy, dtype=np.float64)

    # -- layout -------------------------------------------------------------------------------
    def sample_positions(self, count: int, taken: list, keepout: float) -> list:
        """Rejection-sample ``count`` (2,) positions at least ``keepout`` from each other and from ``taken``."""
        extent, rng = self.config.placement_extent, self.np_random
        placed = []
        others = np.empty((len(taken) + count, 2))  # taken, then each placed one
        if taken:
            others[:len(taken)] = np.reshape(taken, (-1, 2))
        for index in range(len(taken), len(taken) + count):
            # Up to 1,000 draws, the last kept if none is clear. Drawn in blocks and tested at once, then
            # the generator is rewound and moved past exactly the draws one at a time would have made.
            attempts, block = 0, 8
            while True:
                state = rng.bit_generator.state
                candidates = rng.uniform(-extent, extent, size=(min(block, 1000 - attempts), 2))
                offsets = others[None, :index] - candidates[:, None]
                clear = (np.hypot(offsets[..., 0], offsets[..., 1]) >= keepout).all(axis=1)
                if clear.any() or attempts + len(candidates) == 1000:
                    used = int(clear.argmax()) + 1 if clear.any() else len(candidates)
                    rng.bit_generator.state = state
                    candidate = rng.uniform(-extent, extent, size=(used, 2))[-1]
                    break
                attempts, block = attempts + len(candidates), block * 4
            others[index] = candidate
            placed.append(candidate)
        return placed

    def reset_model(self) -> None:
        """Hook (Gymnasium MuJoCo style): sample the layout with self.np_random."""
        cfg = self.config
        robot = self.sample_positions(1, [], 0.0)[0]
        clearance = cfg.trap_size + cfg.danger_radius + 0.15
        traps = self.sample_positions(cfg.n_traps, [robot], max(cfg.keepout, clearance))
        self.set_traps(np.array(traps).reshape(-1, 2))
        self.set_robot(robot, self.np_random.uniform(-np.pi, np.pi))

    def after_reset(self) -> None:
        """Hook: remember distances for progress rewards."""

    def move_traps(self) -> None:
        """Hook: moving traps (survival)."""

    def reward_parts(self) -> dict:
        raise NotImplementedError

    def lidar_objects(self) -> list[np.ndarray]:
        """(n, 2) positions per lidar kind, in ``lidar_kinds`` order."""
        return [self.traps_xy]

    def hazards(self) -> tuple[np.ndarray, np.ndarray]:
        """Hook: (n, 2) world positions and (n,) failure radii of everything whose contact is a failure."""
        return self.traps_xy, np.full(self.config.n_traps, self.config.trap_size)

    def bearing_targets(self) -> np.ndarray:
        """Hook: (n_bearings, 2) world positions whose bearings end b(s)."""
        return np.zeros((0, 2))

    def danger_zones(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(centres (n, 2), failure radii (n,), danger width): for drawing the zones."""
        centres, radii = self.hazards()
        return centres, radii, float(self.config.danger_radius)

    # -- observation and safety ---------------------------------------------------------------
    def observation_inputs(self) -> tuple[np.ndarray, np.ndarray, tuple]:
        """This copy's part of observe_batch: (points (P, 2), radii (n_hazards,), layout).

        points are the world positions of the lidar objects (``lidar_objects`` order), then
        the hazards, then the bearing targets; layout = (objects per lidar kind, n_hazards,
        n_bearing_targets) says where each part lies.
        """
        objects = self.lidar_objects()
        hazards_xy, radii = self.hazards()
        targets = self.bearing_targets() if self.n_bearings else np.zeros((0, 2))
        layout = (tuple(len(o) for o in objects), len(hazards_xy), len(targets))
        return np.concatenate([*objects, hazards_xy, targets]), np.asarray(radii, dtype=np.float64), layout

    def observe(self):
        """(obs, info) of the current state without stepping (info: cost, failure, feature, ...)."""
        points, radii, layout = self.observation_inputs()
        out = self.observe_batch(self.data.qpos[None, 0:3], self.data.qvel[None, 0:3], points[None], radii[None], layout)
        cost = float(out.cost[0])
        info = {"cost": cost, "cost_traps": cost, "failure": cost >= 1.0, "feature": out.feature[0],
                "min_trap_distance": float(out.min_trap_distance[0]), "hazard_gap": float(out.hazard_gap[0])}
        return out.obs[0], info

    def observe_batch(self, qpos: np.ndarray, qvel: np.ndarray, points: np.ndarray, radii: np.ndarray,
                      layout: tuple) -> NavObservation:
        """Observation, cost, failure and feature of K copies of this task (same config) at once.

        qpos, qvel: (K, 3) robot (x, y, yaw) and its velocities; points (K, P, 2), radii
        (K, n_hazards) and layout: observation_inputs of each copy, stacked. observe() is
        this with K = 1; every operation is elementwise or a reduction within one row, so
        each row equals that copy's observe() exactly.
        """
        cfg = self.config
        counts, n_hazards, _n_targets = layout
        n_objects = sum(counts)
        if self._lidar_kinds is None or self._lidar_kinds.shape[0] != n_objects:
            self._lidar_kinds = np.repeat(np.arange(len(counts)), counts)
        k, n_points = points.shape[0], points.shape[1]
        relative = np.empty((k, 1 + n_points, 2))  # the velocity, then every point relative to the robot
        relative[:, 0] = qvel[:, 0:2]
        np.subtract(points, qpos[:, None, 0:2], out=relative[:, 1:])
        local = rotate_to_frame(relative, heading_factors(qpos[:, 2]))
        distances = np.hypot(local[..., 0], local[..., 1])
        obs = np.empty((k, 3 + len(counts) * cfg.lidar_bins))
        obs[:, 0:2] = local[:, 0]  # (vx, vy) in the robot frame
        obs[:, 2] = qvel[:, 2]
        local, distances = local[:, 1:], distances[:, 1:]
        obs[:, 3:] = lidar_from_local(local[:, :n_objects], self._lidar_kinds, len(counts), cfg.lidar_bins,
                                      cfg.lidar_max_dist, distances[:, :n_objects])
        hazards = slice(n_objects, n_objects + n_hazards)
        hazard_distances = distances[:, hazards]
        cost = trap_cost(hazard_distances, radii, cfg.danger_radius, cfg.danger_threshold)
        cells = self._map_centres.shape[0]
        feature = np.empty((k, self.feature_size))
        feature[:, :cells] = trap_map_from_local(local[:, hazards], radii, self._map_centres, self._map_cell)
        if self.n_bearings:
            feature[:, cells:] = bearing_features(local[:, n_objects + n_hazards:])
        n_traps = min(cfg.n_traps, n_hazards)
        min_trap = hazard_distances[:, :n_traps].min(axis=1) if n_traps else np.full(k, math.inf)
        gap = (hazard_distances - radii).min(axis=1) if n_hazards else np.full(k, math.inf)
        return NavObservation(obs, cost, cost >= 1.0, feature, min_trap, gap)
