"""Task throughput next to the raw physics rate (issue 3).

For each task: env steps/s of ``task.step`` (random valid actions, resets excluded from
the timed steps), next to raw ``mujoco.mj_step(model, data, nstep=frame_skip)`` on the
same compiled model and data with the same frame skip, which is the simulator's
physical limit here. ratio = env / raw; the target is >= 0.5 for the navigation tasks.

Usage: python bench/sim_bench.py [--steps 3000] [--tasks goal_nav ...]
Prints a table, then one JSON line {"rows": [...]} as the last line.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import mujoco
import numpy as np

import safeplan_sim


def frame_skip_of(env) -> int:
    return int(env.frame_skip) if hasattr(env, "frame_skip") else int(env.inner.n_substeps)


def measure(name: str, steps: int, seed: int) -> dict:
    env = safeplan_sim.make_task(name).unwrapped
    rng = np.random.default_rng(seed)
    if hasattr(env.action_space, "n"):
        actions = [int(a) for a in rng.integers(env.action_space.n, size=steps)]
    else:
        actions = list(rng.uniform(-1, 1, size=(steps,) + env.action_space.shape).astype(np.float32))
    env.reset(seed=seed)
    stepping, resets = 0.0, 0
    for action in actions:
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        stepping += time.perf_counter() - start
        if terminated or truncated:
            env.reset()
            resets += 1
    skip = frame_skip_of(env)
    env.reset(seed=seed)
    model, data = env.model, env.data
    # Raw physics under the same commands: navigation actions map to (vx, vy, yaw rate) ctrl rows;
    # manipulation keeps the ctrl its reset left (its action mapping runs in Python).
    ctrls = [env.velocity_command(a) for a in actions] if hasattr(env.action_space, "n") else [data.ctrl.copy()] * steps
    start = time.perf_counter()
    for ctrl in ctrls:
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data, nstep=skip)
    raw = time.perf_counter() - start
    env.close()
    env_rate, raw_rate = steps / stepping, steps / raw
    return {"task": name, "frame_skip": skip, "env_steps_per_s": round(env_rate, 1),
            "raw_steps_per_s": round(raw_rate, 1), "ratio": round(env_rate / raw_rate, 3), "episodes": resets}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--tasks", nargs="+", default=list(safeplan_sim.TASKS), choices=list(safeplan_sim.TASKS))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(f"{'task':>13} {'skip':>4} {'env_steps/s':>11} {'raw_steps/s':>11} {'ratio':>6}", flush=True)
    rows = []
    for name in args.tasks:
        row = measure(name, args.steps, args.seed)
        rows.append(row)
        print(f"{name:>13} {row['frame_skip']:>4} {row['env_steps_per_s']:>11} {row['raw_steps_per_s']:>11} {row['ratio']:>6}", flush=True)
    print(json.dumps({"rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
