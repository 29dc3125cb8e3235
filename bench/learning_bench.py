"""Learning benchmark (issue 4): PPO-Buffer against PPO at equal env steps, plus PPO-Lag and PPO-Lag-Buffer.

Runs every (algorithm, seed) on one task with the in-process trainer, 2 runs at a time,
then compares cumulative training failures and final return (the mean episode return
of the last ``--final-epochs`` epochs). Relative failures are normalised by PPO's.
Targets (goal_nav): PPO-Buffer failures <= 0.5x PPO's, final return >= 0.9x PPO's.

Usage: python bench/learning_bench.py [--task goal_nav] [--steps 200000] [--seeds 0 1 2] [--out runs/learning]
       [--algos ...] [--set train.pretrain_epochs=3 ...]  (overrides apply to every run; shield.* only to buffer runs)
Prints a table, then one JSON line as the last line. Finished runs are reused.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ALGOS = ["ppo", "ppo_buffer", "ppo_lag", "ppo_lag_buffer"]


def run_one(job) -> str:
    task, algo, seed, steps, out, overrides = job
    from safeplan_learner.training import train
    folder = Path(out) / f"{task}-{algo}-s{seed}"
    overrides = {k: v for k, v in overrides.items() if not k.startswith("shield.") or "buffer" in algo}
    if (folder / "checkpoint.pt").exists():
        train(task, algo, steps, seed, folder, resume=True, overrides=overrides, quiet=True)
    else:
        train(task, algo, steps, seed, folder, overrides=overrides, quiet=True)
    print(f"done {algo} seed {seed}", file=sys.stderr, flush=True)
    return str(folder)


def load(folder: Path) -> list[dict]:
    with (folder / "metrics.csv").open() as stream:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(stream)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="goal_nav")
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--algos", nargs="+", default=ALGOS)
    parser.add_argument("--final-epochs", type=int, default=5)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="config override for every run")
    parser.add_argument("--out", default="runs/learning")
    parser.add_argument("--figure", default="docs/figures/learning_{task}.png", help="learning-curve PNG ('' = none)")
    args = parser.parse_args(argv)
    import yaml
    overrides = {item.partition("=")[0]: yaml.safe_load(item.partition("=")[2]) for item in args.set}
    jobs = [(args.task, algo, seed, args.steps, args.out, overrides) for algo in args.algos for seed in args.seeds]
    with ProcessPoolExecutor(args.workers) as pool:
        list(pool.map(run_one, jobs))
    results = {}
    for algo in args.algos:
        runs = [load(Path(args.out) / f"{args.task}-{algo}-s{seed}") for seed in args.seeds]
        failures = np.array([run[-1]["cumulative_failures"] for run in runs])
        finals = np.array([np.nanmean([r["return_mean"] for r in run[-args.final_epochs:]]) for run in runs])
        results[algo] = {"cumulative_failures_mean": float(failures.mean()), "cumulative_failures_std": float(failures.std()),
                         "final_return_mean": float(finals.mean()), "final_return_std": float(finals.std()),
                         "interventions": float(np.mean([sum(r["interventions"] for r in run) for run in runs])),
                         "buffer_size": float(np.mean([run[-1]["buffer_size"] for run in runs]))}
    base = results.get("ppo")
    print(f"{'algo':>15} {'failures':>16} {'rel_fail':>8} {'final_return':>16} {'rel_ret':>7} {'interv':>8} {'buffer':>7}")
    for algo, r in results.items():
        if base:
            r["relative_failures"] = r["cumulative_failures_mean"] / max(base["cumulative_failures_mean"], 1e-9)
            r["relative_return"] = r["final_return_mean"] / base["final_return_mean"] if base["final_return_mean"] else None
        rel_ret = "-" if r.get("relative_return") is None else f"{r['relative_return']:.2f}"
        print(f"{algo:>15} {r['cumulative_failures_mean']:>8.1f} +- {r['cumulative_failures_std']:<5.1f} "
              f"{r.get('relative_failures', float('nan')):>8.2f} {r['final_return_mean']:>8.2f} +- {r['final_return_std']:<5.2f} "
              f"{rel_ret:>7} {r['interventions']:>8.0f} {r['buffer_size']:>7.0f}")
    if args.figure:
        plot(args, Path(args.figure.format(task=args.task)))
    print(json.dumps({"task": args.task, "steps": args.steps, "seeds": args.seeds, "results": results}))
    return 0


def plot(args, path: Path) -> None:
    """Return and cumulative failures against env steps: mean over seeds with a +-1 std band."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for algo in args.algos:
        runs = [load(Path(args.out) / f"{args.task}-{algo}-s{seed}") for seed in args.seeds]
        length = min(len(run) for run in runs)
        steps = np.array([r["env_steps"] for r in runs[0][:length]])
        for axis, key in ((left, "return_mean"), (right, "cumulative_failures")):
            values = np.array([[r[key] for r in run[:length]] for run in runs])
            mean, std = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
            axis.plot(steps, mean, label=algo)
            axis.fill_between(steps, mean - std, mean + std, alpha=0.2)
    left.set(title=f"{args.task}: episode return", xlabel="env steps", ylabel="mean return per epoch")
    right.set(title=f"{args.task}: cumulative training failures", xlabel="env steps", ylabel="failures")
    left.legend()
    figure.suptitle(f"mean +- std over seeds {args.seeds}")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    print(f"figure: {path}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
