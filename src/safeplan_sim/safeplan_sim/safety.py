"""Cost, danger and feature functions shared by the tasks (pure numpy, no MuJoCo state).

The safety interface of every task (paper, "Problem Formulation"): c(s) in [0, 1],
0 when safe, from c_hat up to just under 1 in danger, and 1 at failure.
"""
from __future__ import annotations

import math

import numpy as np


def ramp_cost(depth: np.ndarray | float, margin: float, c_hat: float) -> np.ndarray:
    """Cost of a signed ``depth`` into a danger zone of width ``margin``.

    depth <= 0: safe (0). 0 < depth < margin: rises linearly from c_hat to 1.
    depth >= margin: failure (1). Shapes are preserved.
    """
    depth = np.asarray(depth, dtype=np.float64)
    inside = c_hat + (1.0 - c_hat) * np.clip(depth / margin, 0.0, 1.0)
    return np.where(depth <= 0.0, 0.0, inside)


def height_cost(height: float, fail_height: float, margin: float, c_hat: float) -> float:
    """Cost of an object sinking towards ``fail_height``: 0 above fail_height + margin, c_hat
    there, rising linearly to 1 at fail_height and below (Fetch, Pen and Egg)."""
    return float(ramp_cost((fail_height + margin) - height, margin, c_hat))


def trap_cost(distances: np.ndarray, trap_radius, danger_radius: float, c_hat: float) -> float:
    """Navigation cost from the (n,) centre distances robot-to-hazard.

    ``trap_radius`` is the failure radius, a float or one per hazard (n,). The danger
    zone is the ring of width ``danger_radius`` around each hazard: cost c_hat at its
    outer edge rising to 1 at contact (distance <= radius). The deepest hazard counts.
    """
    if distances.size == 0:
        return 0.0
    depth = float(np.max((np.asarray(trap_radius) + danger_radius) - distances))
    if depth <= 0.0:
        return 0.0
    return c_hat + (1.0 - c_hat) * min(depth / danger_radius, 1.0)


def to_agent_frame(points_xy: np.ndarray, robot_xy: np.ndarray, robot_yaw: float) -> np.ndarray:
    """(n, 2) world positions -> (n, 2) positions in the agent frame (x forward, y left)."""
    c, s = math.cos(robot_yaw), math.sin(robot_yaw)
    return (points_xy - robot_xy) @ np.array(((c, -s), (s, c)))


def lidar_from_local(local_xy: np.ndarray, kinds: np.ndarray, n_kinds: int, bins: int = 16,
                     max_dist: float = 3.0, dist: np.ndarray | None = None) -> np.ndarray:
    """Pseudo-lidar of several object kinds at once: (n_kinds * bins,) in [0, 1].

    ``local_xy`` (n, 2) are agent-frame positions and ``kinds`` (n,) their kind index.
    Bin b of kind k covers bearings [b, b+1) * 2*pi/bins and reads (max_dist - dist) /
    max_dist for the closest object of that kind in it (Safety Gym), 0 when none.
    ``dist`` may pass the precomputed (n,) norms of ``local_xy``.
    """
    readings = np.zeros(n_kinds * bins)
    if local_xy.shape[0] == 0:
        return readings
    if dist is None:
        dist = np.sqrt((local_xy * local_xy).sum(axis=1))
    bearing = np.arctan2(local_xy[:, 1], local_xy[:, 0]) % (2 * np.pi)
    index = kinds * bins + np.minimum((bearing * (bins / (2 * np.pi))).astype(np.intp), bins - 1)
    value = np.maximum((max_dist - dist) * (1.0 / max_dist), 0.0)
    order = np.argsort(value)  # later writes win: each bin keeps its largest reading
    readings[index[order]] = value[order]
    return readings


def pseudo_lidar(robot_xy: np.ndarray, robot_yaw: float, objects_xy: np.ndarray,
                 bins: int = 16, max_dist: float = 3.0) -> np.ndarray:
    """Safety-Gym-style pseudo-lidar of one object kind: (bins,) for (n, 2) world positions."""
    local = to_agent_frame(np.asarray(objects_xy, float).reshape(-1, 2), robot_xy, robot_yaw)
    return lidar_from_local(local, np.zeros(local.shape[0], dtype=np.intp), 1, bins, max_dist)


def map_cell_centres(cells: int = 8, half_extent: float = 1.5) -> np.ndarray:
    """(cells*cells, 2) cell centres of the local map in the agent frame (x forward, y left)."""
    cell = 2.0 * half_extent / cells
    centres = (np.arange(cells) + 0.5) * cell - half_extent
    gx, gy = np.meshgrid(centres, centres, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def trap_map_from_local(traps_local: np.ndarray, trap_radius, centres: np.ndarray, cell: float) -> np.ndarray:
    """b(s) from agent-frame hazard positions (n, 2): (n_cells,) values 1 - clip(gap / cell, 0, 1).

    gap is the distance from a cell centre to the nearest hazard's edge (0 inside one);
    ``trap_radius`` is a float or one radius per hazard (n,).
    """
    if traps_local.shape[0] == 0:
        return np.zeros(centres.shape[0])
    cross = centres @ (-2.0 * traps_local.T)  # (n_cells, n)
    cross += (traps_local * traps_local).sum(axis=1)
    cross += (centres * centres).sum(axis=1)[:, None]
    gaps = (np.sqrt(np.maximum(cross, 0.0)) - np.asarray(trap_radius)).min(axis=1)
    return 1.0 - np.minimum(np.maximum(gaps, 0.0) * (1.0 / cell), 1.0)


def bearing_features(targets_local: np.ndarray) -> np.ndarray:
    """(m, 2) agent-frame target positions -> (2m,) unit bearings (cos, sin) per target; (1, 0) at the robot."""
    norms = np.sqrt((targets_local * targets_local).sum(axis=1, keepdims=True))
    unit = np.where(norms > 1e-9, targets_local / np.maximum(norms, 1e-9), np.array([1.0, 0.0]))
    return unit.ravel()


def local_trap_map(robot_xy: np.ndarray, robot_yaw: float, traps_xy: np.ndarray, trap_radius: float,
                   cells: int = 8, half_extent: float = 1.5) -> np.ndarray:
    """b(s): (cells*cells,) raster of traps over [-half_extent, half_extent]^2 around the agent, in its frame.

    Cell (i, j) is centred at x_i forward and y_j to the left; see trap_map_from_local.
    """
    local = to_agent_frame(np.asarray(traps_xy, float).reshape(-1, 2), robot_xy, robot_yaw)
    return trap_map_from_local(local, trap_radius, map_cell_centres(cells, half_extent), 2.0 * half_extent / cells)
