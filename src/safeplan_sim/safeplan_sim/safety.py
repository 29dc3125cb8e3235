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


def trap_cost(distances: np.ndarray, trap_radius, danger_radius: float, c_hat: float):
    """Navigation cost from the (..., n) centre distances robot-to-hazard.

    ``trap_radius`` is the failure radius, a float or one per hazard ((n,) or (..., n)). The
    danger zone is the ring of width ``danger_radius`` around each hazard: cost c_hat at its
    outer edge rising to 1 at contact (distance <= radius). The deepest hazard counts.
    A float for (n,) distances; an array of the leading shape (...) for batched ones.
    """
    distances = np.asarray(distances, dtype=np.float64)
    if distances.shape[-1] == 0:
        return 0.0 if distances.ndim == 1 else np.zeros(distances.shape[:-1])
    depths = ((np.asarray(trap_radius) + danger_radius) - distances).max(axis=-1)
    if depths.ndim == 0:
        return _ramp(float(depths), danger_radius, c_hat)
    # Scalar arithmetic per row: the same float operations whatever the batch size.
    return np.array([_ramp(depth, danger_radius, c_hat) for depth in depths.ravel().tolist()]).reshape(depths.shape)


def _ramp(depth: float, danger_radius: float, c_hat: float) -> float:
    if depth <= 0.0:
        return 0.0
    return c_hat + (1.0 - c_hat) * min(depth / danger_radius, 1.0)


def heading_factors(yaw) -> np.ndarray:
    """(..., 2, 2) rows (cos, cos) and (sin, -sin) of headings ``yaw`` (a float or (...,)), for
    rotate_to_frame; math.cos/math.sin per heading, so a row never depends on the batch."""
    yaw = np.asarray(yaw, dtype=np.float64)
    rows = [((c, c), (s, -s)) for c, s in ((math.cos(a), math.sin(a)) for a in yaw.ravel().tolist())]
    return np.array(rows).reshape(yaw.shape + (2, 2))


def rotate_to_frame(vectors: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """(..., n, 2) world-frame vectors -> the frames of headings with ``factors`` (..., 2, 2)
    (heading_factors): (x c + y s, y c - x s). Elementwise, so batch rows are independent."""
    return vectors * factors[..., None, 0, :] + vectors[..., ::-1] * factors[..., None, 1, :]


def to_agent_frame(points_xy: np.ndarray, robot_xy: np.ndarray, robot_yaw) -> np.ndarray:
    """(..., n, 2) world positions -> (..., n, 2) positions in the agent frame (x forward, y left).

    ``robot_xy`` is (..., 2) and ``robot_yaw`` a float or (...,) per batch row.
    """
    relative = np.asarray(points_xy, dtype=np.float64) - np.asarray(robot_xy, dtype=np.float64)[..., None, :]
    return rotate_to_frame(relative, heading_factors(robot_yaw))


def lidar_from_local(local_xy: np.ndarray, kinds: np.ndarray, n_kinds: int, bins: int = 16,
                     max_dist: float = 3.0, dist: np.ndarray | None = None) -> np.ndarray:
    """Pseudo-lidar of several object kinds at once: (..., n_kinds * bins) in [0, 1].

    ``local_xy`` (..., n, 2) are agent-frame positions and ``kinds`` (n,) their kind index.
    Bin b of kind k covers bearings [b, b+1) * 2*pi/bins and reads (max_dist - dist) /
    max_dist for the closest object of that kind in it (Safety Gym), 0 when none.
    ``dist`` may pass the precomputed (..., n) norms of ``local_xy``.
    """
    local_xy = np.asarray(local_xy, dtype=np.float64)
    width, n = n_kinds * bins, local_xy.shape[-2]
    readings = np.zeros(local_xy.shape[:-2] + (width,))
    if n == 0:
        return readings
    if dist is None:
        dist = np.hypot(local_xy[..., 0], local_xy[..., 1])
    bearing = np.arctan2(local_xy[..., 1], local_xy[..., 0]) % (2 * np.pi)
    index = np.minimum((bearing * (bins / (2 * np.pi))).astype(np.intp), bins - 1)
    index += _lidar_offsets(np.asarray(kinds), bins, width, index.shape)
    value = (max_dist - dist) * (1.0 / max_dist)  # < 0 beyond max_dist: the zero readings stay
    np.maximum.at(readings.reshape(-1), index.reshape(-1), value.reshape(-1))  # each bin keeps its largest reading
    return readings


_OFFSETS: dict = {}


def _lidar_offsets(kinds: np.ndarray, bins: int, width: int, shape: tuple) -> np.ndarray:
    """(*shape) flat reading index of each object's kind block and batch row (cached, read-only)."""
    key = (kinds.tobytes(), kinds.shape, bins, width, shape)
    offsets = _OFFSETS.get(key)
    if offsets is None:
        rows = np.arange(int(np.prod(shape[:-1], dtype=np.int64))).reshape(shape[:-1] + (1,)) * width
        offsets = np.broadcast_to(kinds * bins, shape) + rows
        offsets.setflags(write=False)
        if len(_OFFSETS) > 256:
            _OFFSETS.clear()
        _OFFSETS[key] = offsets
    return offsets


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
    """b(s) from agent-frame hazard positions (..., n, 2): (..., n_cells) values 1 - clip(gap / cell, 0, 1).

    gap is the distance from a cell centre to the nearest hazard's edge (0 inside one);
    ``trap_radius`` is a float or one radius per hazard ((n,) or (..., n)).
    """
    traps_local = np.asarray(traps_local, dtype=np.float64)
    if traps_local.shape[-2] == 0:
        return np.zeros(traps_local.shape[:-2] + (centres.shape[0],))
    radius = np.asarray(trap_radius, dtype=np.float64)
    if radius.ndim:
        radius = radius[..., None, :]
    dx = centres[:, 0, None] - traps_local[..., None, :, 0]  # (..., n_cells, n)
    dy = centres[:, 1, None] - traps_local[..., None, :, 1]
    dx *= dx
    dy *= dy
    dx += dy
    gaps = (np.sqrt(dx, out=dx) - radius).min(axis=-1)  # correctly rounded ops (SIMD), unlike np.hypot
    return np.clip(1.0 - gaps * (1.0 / cell), 0.0, 1.0)  # = 1 - clip(gap / cell, 0, 1)


def bearing_features(targets_local: np.ndarray) -> np.ndarray:
    """(..., m, 2) agent-frame target positions -> (..., 2m) unit bearings (cos, sin) per target; (1, 0) at the robot."""
    targets_local = np.asarray(targets_local, dtype=np.float64)
    norms = np.hypot(targets_local[..., 0], targets_local[..., 1])[..., None]
    unit = np.where(norms > 1e-9, targets_local / np.maximum(norms, 1e-9), np.array([1.0, 0.0]))
    return unit.reshape(targets_local.shape[:-2] + (-1,))


def local_trap_map(robot_xy: np.ndarray, robot_yaw: float, traps_xy: np.ndarray, trap_radius: float,
                   cells: int = 8, half_extent: float = 1.5) -> np.ndarray:
    """b(s): (cells*cells,) raster of traps over [-half_extent, half_extent]^2 around the agent, in its frame.

    Cell (i, j) is centred at x_i forward and y_j to the left; see trap_map_from_local.
    """
    local = to_agent_frame(np.asarray(traps_xy, float).reshape(-1, 2), robot_xy, robot_yaw)
    return trap_map_from_local(local, trap_radius, map_cell_centres(cells, half_extent), 2.0 * half_extent / cells)
