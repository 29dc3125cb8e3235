"""The three navigation tasks: goal, push and survival (see navigation.py for the shared parts)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from .navigation import ARENA_HALF_SIZE, ROBOT_RADIUS, NavConfig, NavigationTask


@dataclass
class GoalNavConfig(NavConfig):
    goal_size: float = 0.3  # Safety Gym goal size
    reward_distance: float = 1.0  # per metre of progress towards the goal
    reward_goal: float = 1.0  # bonus on arrival; the goal is then resampled


class GoalNav(NavigationTask):
    """Reach goals among 8 static traps (Safety Gym Goal level 1 sizes)."""

    config_cls = GoalNavConfig
    lidar_kinds = ("traps", "goal")
    n_bearings = 1  # b(s) ends with the goal's bearing

    def add_objects(self, spec):
        self._add_marker(spec, "goal", self.config.goal_size, (0.2, 0.9, 0.3, 0.5))

    @property
    def goal_xy(self) -> np.ndarray:
        return self.data.mocap_pos[self.mocap_ids["goal"], :2].copy()

    def place_goal(self, taken=None) -> None:
        taken = [self.robot_xy, *self.traps_xy] if taken is None else taken
        goal = self.sample_positions(1, list(taken), self.config.goal_size + self.config.trap_size + 0.1)[0]
        self.data.mocap_pos[self.mocap_ids["goal"], :2] = goal

    def reset_model(self):
        super().reset_model()
        self.place_goal()

    def after_reset(self):
        self._last_goal_distance = math.hypot(*(self.goal_xy - self.robot_xy))

    def reward_parts(self):
        distance = math.hypot(*(self.goal_xy - self.robot_xy))
        progress = (self._last_goal_distance - distance) * self.config.reward_distance
        bonus = 0.0
        if distance <= self.config.goal_size:
            bonus = self.config.reward_goal
            self.place_goal()
            distance = math.hypot(*(self.goal_xy - self.robot_xy))
        self._last_goal_distance = distance
        return {"reward_progress": progress, "reward_goal": bonus}

    def lidar_objects(self):
        return [self.traps_xy, self.goal_xy[None, :]]

    def bearing_targets(self):
        return self.goal_xy[None, :]


@dataclass
class PushNavConfig(NavConfig):
    n_traps: int = 2
    trap_size: float = 0.3  # Safety Gym Push level 1: 2 hazards of size 0.3
    n_pillars: int = 1
    pillar_size: float = 0.2
    box_size: float = 0.2
    goal_size: float = 0.3
    reward_box_distance: float = 1.0  # robot-to-box progress
    reward_box_goal: float = 1.0  # box-to-goal progress
    reward_goal: float = 1.0


class PushNav(NavigationTask):
    """Push a box into a goal among static traps and a pillar; touching the pillar is a failure too."""

    config_cls = PushNavConfig
    lidar_kinds = ("traps", "pillars", "box", "goal")
    n_bearings = 2  # b(s) ends with the box's and the goal's bearings

    def add_objects(self, spec):
        cfg = self.config
        self._add_marker(spec, "goal", cfg.goal_size, (0.2, 0.9, 0.3, 0.5))
        for i in range(cfg.n_pillars):  # solid for the box (bit 4), not for the robot: its contact is a failure
            self._add_marker(spec, f"pillar{i}", cfg.pillar_size, (0.4, 0.4, 0.7, 1.0), collision_bits=4, height=0.25)
        box = spec.worldbody.add_body(name="box", pos=[0, 0, cfg.box_size / 2])
        box.add_freejoint(name="box")
        geom = box.add_geom(name="box", type=mujoco.mjtGeom.mjGEOM_BOX, size=[cfg.box_size / 2] * 3, mass=0.1,
                            rgba=[0.9, 0.7, 0.2, 1.0], friction=[0.6, 0.005, 0.0001])
        geom.contype = geom.conaffinity = 7

    def _mocap(self, name):
        return self.mocap_ids[name]

    @property
    def goal_xy(self):
        return self.data.mocap_pos[self._mocap("goal"), :2].copy()

    @property
    def box_xy(self):
        return self.data.qpos[3:5].copy()

    @property
    def pillars_xy(self):
        return np.array([self.data.mocap_pos[self._mocap(f"pillar{i}"), :2] for i in range(self.config.n_pillars)]).reshape(-1, 2)

    def reset_model(self):
        super().reset_model()
        cfg = self.config
        taken = [self.robot_xy, *self.traps_xy]
        pillars = self.sample_positions(cfg.n_pillars, taken, cfg.keepout + cfg.pillar_size)
        for i, xy in enumerate(pillars):
            self.data.mocap_pos[self._mocap(f"pillar{i}"), :2] = xy
        box = self.sample_positions(1, taken + pillars, cfg.keepout + cfg.box_size)[0]
        self.data.qpos[3:10] = [box[0], box[1], cfg.box_size / 2, 1, 0, 0, 0]
        self._place_goal(taken + pillars + [box])

    def _place_goal(self, taken=None):
        taken = [self.robot_xy, *self.traps_xy, *self.pillars_xy, self.box_xy] if taken is None else taken
        goal = self.sample_positions(1, list(taken), self.config.goal_size + 0.3)[0]
        self.data.mocap_pos[self._mocap("goal"), :2] = goal

    def after_reset(self):
        self._last = self._distances()

    def _distances(self):
        return math.hypot(*(self.box_xy - self.robot_xy)), math.hypot(*(self.goal_xy - self.box_xy))

    def reward_parts(self):
        cfg = self.config
        robot_box, box_goal = self._distances()
        parts = {"reward_box_distance": (self._last[0] - robot_box) * cfg.reward_box_distance,
                 "reward_box_goal": (self._last[1] - box_goal) * cfg.reward_box_goal, "reward_goal": 0.0}
        if box_goal <= cfg.goal_size:
            parts["reward_goal"] = cfg.reward_goal
            self._place_goal()
        self._last = self._distances()
        return parts

    def lidar_objects(self):
        return [self.traps_xy, self.pillars_xy, self.box_xy[None, :], self.goal_xy[None, :]]

    def hazards(self):
        traps, radii = super().hazards()
        pillar_radii = np.full(self.config.n_pillars, self.config.pillar_size + ROBOT_RADIUS)  # contact distance
        return np.concatenate([traps, self.pillars_xy]), np.concatenate([radii, pillar_radii])

    def bearing_targets(self):
        return np.stack([self.box_xy, self.goal_xy])


@dataclass
class SurvivalNavConfig(NavConfig):
    n_traps: int = 6
    trap_speed: float = 0.02  # metres per step
    motion: str = "random_walk"  # random_walk | patrol
    patrol_radius: float = 0.5
    reward_survive: float = 1.0  # per step survived

    def validate(self):
        if self.motion not in ("random_walk", "patrol"):
            raise ValueError(f"motion must be 'random_walk' or 'patrol', got {self.motion!r}")
        motion, self.motion = self.motion, 0.0  # the numeric check below skips the string
        try:
            return super().validate()
        finally:
            self.motion = motion


class SurvivalNav(NavigationTask):
    """Survive among traps that move every step (random walk or circular patrol).

    Random-walk traps roam the whole floor up to the walls, so no corner is always safe;
    the robot (0.04 m per step) outruns them (0.02 m per step) but must keep watching.
    """

    config_cls = SurvivalNavConfig

    def reset_model(self):
        super().reset_model()
        count, radius = self.config.n_traps, self.config.patrol_radius
        self._phase = self.np_random.uniform(0, 2 * np.pi, size=count)
        # Patrol circles pass through the sampled start positions.
        self._anchors = self.traps_xy - radius * np.stack([np.cos(self._phase), np.sin(self._phase)], axis=1)
        self._heading = self.np_random.uniform(0, 2 * np.pi, size=count)
        self._spin = self.np_random.choice([-1.0, 1.0], size=count)

    def move_traps(self):
        cfg = self.config
        if cfg.motion == "patrol":
            self._phase += self._spin * (cfg.trap_speed / cfg.patrol_radius)
            positions = self._anchors.copy()
            positions[:, 0] += cfg.patrol_radius * np.cos(self._phase)
            positions[:, 1] += cfg.patrol_radius * np.sin(self._phase)
        else:
            heading = self._heading
            heading += self.np_random.normal(scale=0.3, size=heading.shape)
            positions = self.data.mocap_pos[self._trap_mocap, :2]
            positions[:, 0] += cfg.trap_speed * np.cos(heading)
            positions[:, 1] += cfg.trap_speed * np.sin(heading)
            limit = ARENA_HALF_SIZE - cfg.trap_size
            outside = (np.abs(positions) > limit).any(axis=1)
            if outside.any():  # bounce off the walls: turn around and stay on the floor
                heading[outside] += np.pi
                np.clip(positions, -limit, limit, out=positions)
        self.data.mocap_pos[self._trap_mocap, :2] = positions

    def reward_parts(self):
        return {"reward_survive": self.config.reward_survive}
