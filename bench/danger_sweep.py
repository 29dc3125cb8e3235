"""Danger-ring sweep (issue 10): how much of the floor each ring width puts in danger.

For each ``danger_radius`` w, over ``--layouts`` goal_nav (or push_nav) layouts sampled by
the task's own reset:
  * floor_in_danger: the fraction of the reachable floor (robot centre within the walls)
    inside a danger ring, i.e. 0 < gap to the nearest hazard's edge <= w;
  * paths_crossing: the fraction of straight start-to-goal segments that cross a ring;
  * steps_deep: w / the drive step (drive_speed * dt): how many forward steps a ring is
    deep. Below 1, one step can jump from safe to failure and the shield never sees it.

Usage: python bench/danger_sweep.py [--task goal_nav] [--widths 0.05 0.1 0.15 0.2 0.25] [--layouts 400]
Prints a table, then one JSON line as the last line.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

import safeplan_sim
from safeplan_sim.navigation import ARENA_HALF_SIZE, ROBOT_RADIUS


def sweep_width(task: str, width: float, layouts: int, grid: int = 80) -> dict:
    env = safeplan_sim.make_task(task, danger_radius=width).unwrapped
    limit = ARENA_HALF_SIZE - ROBOT_RADIUS
    axis = np.linspace(-limit, limit, grid)
    floor = np.stack(np.meshgrid(axis, axis), axis=-1).reshape(-1, 2)  # (grid^2, 2)
    in_danger, crossing = [], []
    for seed in range(layouts):
        env.reset(seed=seed)
        centres, radii = env.hazards()
        gaps = (np.linalg.norm(floor[:, None, :] - centres[None], axis=2) - radii).min(axis=1)
        reachable = gaps > 0.0
        in_danger.append(np.mean(gaps[reachable] <= width))
        target = env.bearing_targets()[0] if env.n_bearings else np.zeros(2)
        line = env.robot_xy + np.linspace(0.0, 1.0, 200)[:, None] * (target - env.robot_xy)
        line_gaps = (np.linalg.norm(line[:, None, :] - centres[None], axis=2) - radii).min(axis=1)
        crossing.append(bool((line_gaps <= width).any()))
    step = env.config.drive_speed * env.dt
    return {"width": width, "floor_in_danger": float(np.mean(in_danger)), "paths_crossing": float(np.mean(crossing)),
            "steps_deep": width / step}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="goal_nav", choices=["goal_nav", "push_nav", "survival_nav"])
    parser.add_argument("--widths", type=float, nargs="+", default=[0.05, 0.1, 0.15, 0.2, 0.25])
    parser.add_argument("--layouts", type=int, default=400)
    args = parser.parse_args(argv)
    rows = []
    print(f"{'width':>6} {'floor_in_danger':>15} {'paths_crossing':>14} {'steps_deep':>10}")
    for width in args.widths:
        row = sweep_width(args.task, width, args.layouts)
        rows.append(row)
        print(f"{width:>6.2f} {row['floor_in_danger']:>15.3f} {row['paths_crossing']:>14.3f} {row['steps_deep']:>10.2f}", flush=True)
    print(json.dumps({"task": args.task, "layouts": args.layouts, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
