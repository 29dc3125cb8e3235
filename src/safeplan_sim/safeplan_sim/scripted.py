"""Scripted navigation policies: reference points for what a task rewards (no learning)."""
from __future__ import annotations

import math

import numpy as np

from .navigation import ARENA_HALF_SIZE, NavigationTask
from .safety import to_agent_frame

FORWARD, BACKWARD, TURN_LEFT, TURN_RIGHT, STOP = 1, 2, 3, 4, 0


def evade_action(env: NavigationTask, reach: float = 1.0, cone: float = 0.5) -> int:
    """Move away from the nearby hazards (survival_nav's reference policy).

    The escape direction is the sum of unit vectors away from every hazard edge and wall
    within ``reach`` metres, each weighted by 1 / gap^2. In the robot frame, a direction
    within ``cone`` radians ahead drives forward, within ``cone`` of straight behind drives
    backward, otherwise the robot turns towards it; nothing near: stop.
    """
    robot = env.robot_xy
    centres, radii = env.hazards()
    away = robot - centres  # (n, 2)
    distances = np.linalg.norm(away, axis=1)
    gaps = np.maximum(distances - radii, 1e-3)
    near = gaps < reach
    push = (away[near] / distances[near, None] / gaps[near, None] ** 2).sum(axis=0)
    for axis in range(2):  # walls repel too, or the robot is cornered
        for side in (-1.0, 1.0):
            gap = max(ARENA_HALF_SIZE - side * robot[axis], 1e-3) - 0.1
            if gap < reach:
                push[axis] -= side / max(gap, 1e-3) ** 2
    if not np.any(push):
        return STOP
    local = to_agent_frame(robot + push[None, :] / np.linalg.norm(push), robot, env.robot_yaw)[0]
    bearing = math.atan2(local[1], local[0])
    if abs(bearing) <= cone:
        return FORWARD
    if abs(bearing) >= math.pi - cone:
        return BACKWARD
    return TURN_LEFT if bearing > 0 else TURN_RIGHT
