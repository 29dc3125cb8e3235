"""Compare finished learning-bench runs across ``--out`` folders (issue 22): one row per variant, relative to the first.

Each ``--variant LABEL=FOLDER:ALGO`` reads ``FOLDER/<task>-<ALGO>-s<seed>`` for every task and seed, as
bench/learning_bench.py wrote it; nothing is trained here. A variant that lacks a task's runs is left
out of that task; a run that is not finished (fewer than ``--steps`` env steps) is an error. The
test-time cost is learning_bench's cached evaluation (redone only when stale).

Per task, one row per variant: training failures and their ratio to the first variant's (the
baseline, PPO), final return and its ratio, the failure causes (a-e, unshielded), danger steps,
danger visits and failures per visit, test-time cost and its ratio, and the test failure rate.
The return ratio is "higher is better" on every task: r / r_base where the baseline's return is
positive, r_base / r where both are negative (the manipulation tasks' dense rewards), else none.
``--figure`` draws failures against return (both relative) per task, with the issue's target box
(<= 0.5x failures, >= 0.9x return). The last line printed is JSON.

Usage: python bench/compare_runs.py --tasks goal_nav push_nav --seeds 0 1 2 --steps 200000 \\
         --variant PPO=runs/issue22:ppo --variant faithful=runs/issue22:ppo_buffer \\
         --variant virtual-failure=runs/raf:ppo_buffer [--figure docs/figures/issue22_variants.png]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learning_bench import CAUSE_LABELS, CAUSES, fmt, load, summarise  # noqa: E402


def parse_variant(text: str) -> tuple[str, Path, str]:
    label, eq, rest = text.partition("=")
    folder, colon, algo = rest.rpartition(":")
    if not (eq and colon and label and folder and algo):
        raise ValueError(f"--variant must be LABEL=FOLDER:ALGO, got {text!r}")
    return label, Path(folder), algo


def return_ratio(value: float, base: float) -> float | None:
    """Higher is better: value / base for a positive base, base / value when both are negative."""
    if base > 0:
        return value / base
    if base < 0 and value < 0:
        return base / value
    return None


def compare(task: str, variants, seeds, steps: int, eval_episodes: int, final_epochs: int) -> dict:
    rows = {}
    for label, folder, algo in variants:
        runs = [folder / f"{task}-{algo}-s{seed}" for seed in seeds]
        if not all((run / "metrics.csv").exists() for run in runs):
            continue
        for run in runs:
            done = load(run)[-1]["env_steps"]
            if done < steps:
                raise ValueError(f"{run}: not finished ({done:.0f} of {steps} env steps)")
        rows[label] = summarise(task, algo, SimpleNamespace(out=str(folder), seeds=seeds, final_epochs=final_epochs,
                                                            eval_episodes=eval_episodes))
    if rows:
        base = next(iter(rows.values()))
        for r in rows.values():
            r["relative_failures"] = r["cumulative_failures_mean"] / max(base["cumulative_failures_mean"], 1e-9)
            r["relative_return"] = return_ratio(r["final_return_mean"], base["final_return_mean"])
            cost, base_cost = r["test_cost_mean"], base["test_cost_mean"]
            r["relative_test_cost"] = cost / base_cost if cost is not None and base_cost else None
    return rows


def print_table(task: str, rows: dict) -> None:
    print(f"\n{task}")
    print(f"{'variant':>22} {'failures':>15} {'rel_f':>5} {'final_return':>16} {'rel_r':>5} "
          + " ".join(f"{label:>6}" for label in CAUSE_LABELS)
          + f" {'danger_st':>9} {'visits':>6} {'F/visit':>7} {'test_cost':>9} {'rel_c':>5} {'test_F':>6}")
    for label, r in rows.items():
        causes = r["failure_causes"]
        print(f"{label:>22} {r['cumulative_failures_mean']:>7.1f} +- {r['cumulative_failures_std']:<5.1f}"
              f"{fmt(r['relative_failures'], '.2f'):>5} {r['final_return_mean']:>8.2f} +- {r['final_return_std']:<5.2f}"
              f"{fmt(r['relative_return'], '.2f'):>5} "
              + " ".join(f"{fmt(causes[c] if causes else None, '.1f'):>6}" for c in CAUSES)
              + f" {r['danger_steps']:>9.0f} {r['danger_visits']:>6.0f} {fmt(r['failures_per_visit'], '.3f'):>7}"
              f" {fmt(r['test_cost_mean'], '.2f'):>9} {fmt(r['relative_test_cost'], '.2f'):>5}"
              f" {fmt(r['test_failure_rate'], '.2f'):>6}")


def plot(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tasks = [task for task, rows in results.items() if rows]
    columns = min(3, len(tasks))
    rows = -(-len(tasks) // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(4.6 * columns, 4 * rows), squeeze=False)
    for axis in axes.flat[len(tasks):]:
        axis.set_visible(False)
    labels = list(dict.fromkeys(label for rows in results.values() for label in rows))
    colours = {label: f"C{i % 10}" for i, label in enumerate(labels)}  # one colour per variant in every panel
    for axis, task in zip(axes.flat, tasks):
        axis.add_patch(plt.Rectangle((0, 0.9), 0.5, 10, color="tab:green", alpha=0.12, label="target"))
        for label, r in results[task].items():
            if r["relative_return"] is not None:
                axis.scatter(r["relative_failures"], r["relative_return"], s=40, color=colours[label])
                axis.annotate(label, (r["relative_failures"], r["relative_return"]), fontsize=7,
                              xytext=(3, 3), textcoords="offset points")
        values = [r["relative_return"] for r in results[task].values() if r["relative_return"] is not None]
        axis.set(title=task, xlabel="training failures / PPO's", ylabel="final return vs PPO's (higher is better)",
                 xlim=(0, max(1.3, max(r["relative_failures"] for r in results[task].values()) + 0.1)),
                 ylim=(min([0.2] + values) - 0.05, max([1.3] + values) + 0.1))
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    print(f"figure: {path}", file=sys.stderr)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", "--task", nargs="+", required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--variant", action="append", required=True, metavar="LABEL=FOLDER:ALGO")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--final-epochs", type=int, default=5)
    parser.add_argument("--figure", default="")
    args = parser.parse_args(argv)
    try:
        variants = [parse_variant(text) for text in args.variant]
        results = {task: compare(task, variants, args.seeds, args.steps, args.eval_episodes, args.final_epochs)
                   for task in args.tasks}
    except ValueError as error:
        print(f"compare_runs: {error}", file=sys.stderr)
        return 2
    for task, rows in results.items():
        print_table(task, rows)
    if args.figure:
        plot(results, Path(args.figure))
    print(json.dumps({"seeds": args.seeds, "steps": args.steps, "variants": args.variant,
                      "results": {task: {label: {k: v for k, v in r.items()} for label, r in rows.items()}
                                  for task, rows in results.items()}}, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
