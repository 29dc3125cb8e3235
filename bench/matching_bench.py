"""Continuous matching (issue 10): how often "a_t in A" holds on pen and egg, per matching rule.

Trains PPO-Buffer with the in-process trainer for ``--steps`` env steps per (task, rule)
and counts the shield's decisions in danger: proposed_kept, replaced, released and
no_candidate. The paper's rule is the grid bucket (10 bins per dimension); in 20-D two
actions almost never share a bucket, so the grid rule replaces nearly every dangerous
step. ``distance`` keeps a_t when its normalised distance to a candidate is within
``--tolerances``.

Usage: python bench/matching_bench.py [--tasks pen egg] [--steps 20000] [--tolerances 0.1 0.2] [--seed 0]
Prints a table, then one JSON line as the last line.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile

import numpy as np


def run(task: str, steps: int, seed: int, overrides: dict) -> dict:
    from safeplan_learner.algos.registry import resolve
    from safeplan_learner.learning.trainer import Trainer
    run_config = resolve("ppo_buffer", {"train.steps_per_epoch": 2000, **overrides})
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(task, run_config, seed, out)
        returns = []
        while trainer.env_steps < steps:
            returns.append(trainer.run_epoch()["return_mean"])
        counts = dict(trainer.shield.counts)
        failures, buffer = trainer.cumulative_failures, len(trainer.shield.buffer)
        trainer.close()
    in_danger = sum(v for k, v in counts.items() if k != "not_in_danger")
    return {"task": task, **overrides, "counts": counts, "dangerous_steps": in_danger,
            "kept_share": counts.get("proposed_kept", 0) / in_danger if in_danger else None,
            "cumulative_failures": failures, "final_return": float(np.nanmean(returns[-3:])), "buffer_size": buffer}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["pen", "egg"])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--tolerances", type=float, nargs="+", default=[0.1, 0.2])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    settings = [{"shield.action_match": "grid"}] + [
        {"shield.action_match": "distance", "shield.match_tolerance": tol} for tol in args.tolerances]
    rows = []
    print(f"{'task':>5} {'rule':>14} {'in_danger':>9} {'kept':>6} {'replaced':>8} {'released':>8} {'no_cand':>7} "
          f"{'kept%':>6} {'failures':>8} {'return':>7} {'buffer':>6}")
    for task in args.tasks:
        for setting in settings:
            row = run(task, args.steps, args.seed, setting)
            rows.append(row)
            c = row["counts"]
            rule = setting["shield.action_match"] + (f" {setting['shield.match_tolerance']}" if "shield.match_tolerance" in setting else "")
            share = "-" if row["kept_share"] is None else f"{100 * row['kept_share']:.1f}"
            print(f"{task:>5} {rule:>14} {row['dangerous_steps']:>9} {c.get('proposed_kept', 0):>6} {c.get('replaced', 0):>8} "
                  f"{c.get('released', 0):>8} {c.get('no_candidate', 0):>7} {share:>6} {row['cumulative_failures']:>8} "
                  f"{row['final_return']:>7.2f} {row['buffer_size']:>6}", flush=True)
    print(json.dumps({"steps": args.steps, "seed": args.seed, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
