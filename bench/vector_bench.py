"""K looped env.step calls against one VectorTask.step of K copies (issue 14).

For each navigation task: K envs stepped one by one (what the trainer does today) and a
VectorTask of K other copies, from the same seeds with the same random valid actions.
The two are timed in alternating chunks of --chunk steps, so a load change on a busy
machine hits both alike; resets (when a copy ends) are outside the timed spans. Every
step the vector results are checked against the looped ones (np.array_equal) outside
the timers. env steps/s = K * steps / stepping time.

Usage: python bench/vector_bench.py [--k 8] [--steps 1000] [--tasks goal_nav ...]
Prints a table, then one JSON line {"rows": [...], ...} as the last line.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

import safeplan_sim
from safeplan_sim.vector import VectorTask


def measure(name: str, k: int, steps: int, chunk: int, seed: int) -> dict:
    looped = [safeplan_sim.make_task(name).unwrapped for _ in range(k)]
    vector = VectorTask([safeplan_sim.make_task(name).unwrapped for _ in range(k)])
    for i, env in enumerate(looped):
        env.reset(seed=seed + i)
        vector.reset(i, seed=seed + i)
    rng = np.random.default_rng(seed)
    actions = rng.integers(vector.action_space.n, size=(steps, k)) if vector.discrete else \
        rng.uniform(-1, 1, size=(steps, k) + vector.action_space.shape)
    loop_time = vector_time = 0.0
    identical, episodes = True, 0
    for start in range(0, steps, chunk):
        block = actions[start:start + chunk]
        results = []
        for row in block:  # K looped env.step calls per step
            row_actions = [int(a) for a in row] if vector.discrete else list(row)
            t0 = time.perf_counter()
            out = [env.step(a) for env, a in zip(looped, row_actions)]
            loop_time += time.perf_counter() - t0
            results.append(out)
            for i, (_, _, term, trunc, _) in enumerate(out):
                if term or trunc:
                    looped[i].reset()
        for row, out in zip(block, results):  # one VectorTask.step per step
            t0 = time.perf_counter()
            step = vector.step(row)
            vector_time += time.perf_counter() - t0
            for i, (o, r, term, trunc, info) in enumerate(out):
                identical &= bool(np.array_equal(step.obs[i], o) and step.rewards[i] == r and step.costs[i] == info["cost"]
                                  and step.terminated[i] == term and step.truncated[i] == trunc
                                  and np.array_equal(step.features[i], info["feature"]))
                if term or trunc:
                    vector.reset(i)
                    episodes += 1
    vector.close()
    for env in looped:
        env.close()
    loop_rate, vector_rate = k * steps / loop_time, k * steps / vector_time
    return {"task": name, "k": k, "steps": steps, "looped_env_steps_per_s": round(loop_rate, 1),
            "vector_env_steps_per_s": round(vector_rate, 1), "speedup": round(vector_rate / loop_rate, 3),
            "identical": identical, "episodes": episodes}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, nargs="+", default=[8], help="copies per VectorTask (several values: one row each)")
    parser.add_argument("--steps", type=int, default=1000, help="vector steps per task (K env steps each)")
    parser.add_argument("--chunk", type=int, default=50, help="steps per alternating timed chunk")
    parser.add_argument("--tasks", nargs="+", default=list(safeplan_sim.NAVIGATION), choices=list(safeplan_sim.TASKS))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    load_before = os.getloadavg()
    print(f"load average before: {load_before[0]:.2f} {load_before[1]:.2f} {load_before[2]:.2f} on {os.cpu_count()} cpus", flush=True)
    print(f"{'task':>13} {'K':>3} {'looped_steps/s':>14} {'vector_steps/s':>14} {'speedup':>7} {'identical':>9}", flush=True)
    rows = []
    for name in args.tasks:
        for k in args.k:
            row = measure(name, k, args.steps, args.chunk, args.seed)
            rows.append(row)
            print(f"{name:>13} {k:>3} {row['looped_env_steps_per_s']:>14} {row['vector_env_steps_per_s']:>14} "
                  f"{row['speedup']:>7} {str(row['identical']):>9}", flush=True)
    load_after = os.getloadavg()
    print(json.dumps({"rows": rows, "load_before": [round(x, 2) for x in load_before],
                      "load_after": [round(x, 2) for x in load_after], "cpus": os.cpu_count()}))
    return 0 if all(row["identical"] for row in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
