"""``safeplan experiment`` and ``safeplan evaluate`` (argument handling; the work is in the sibling modules).

    safeplan experiment {table1,table2,plan_horizon,threshold,all} --budget {smoke,small,paper} --out DIR [--seeds N]
                        [--backend local|ray] [--address ADDR] [--workers W]
    safeplan evaluate --checkpoint PATH --episodes M [--no-shield] [--seed S]
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from ..experiments.grids import BUDGETS, TABLES, distinct_runs, plan
from ..experiments.runner import BACKENDS, run_grid

STATE = "experiment.json"  # the budget and the tables this DIR holds


def _choice(kind: str, value: str, valid) -> None:
    if value not in valid:
        raise ValueError(f"unknown {kind} {value!r}; valid: {', '.join(valid)}")


def run_experiment(table: str, budget_name: str, out, backend: str = "local", address: str | None = None,
                   workers: int | None = None, quiet: bool = False, seeds: int | None = None) -> dict:
    """Run (or resume) the grid for ``table`` into ``out`` and rebuild out/report.md; returns a summary.

    ``seeds`` overrides the budget's seed count (runs are per seed, so more seeds reuse the finished ones).
    """
    _choice("table", table, TABLES + ("all",))
    _choice("budget", budget_name, tuple(BUDGETS))
    _choice("backend", backend, BACKENDS)
    if workers is not None and workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    if seeds is not None and seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {seeds}")
    budget = BUDGETS[budget_name]
    root = Path(out)
    state_path = root / STATE
    tables = list(TABLES if table == "all" else (table,))
    if state_path.exists():
        try:
            state = json.loads(state_path.read_text())
            held_budget, held_tables = state["budget"], list(state["tables"])
            held_seeds = int(state.get("seeds", budget.seeds))
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{state_path}: not an experiment state file ({error})") from None
        if held_budget != budget_name:
            raise ValueError(f"{root} holds a {held_budget!r}-budget experiment; use --budget {held_budget} "
                             f"or another --out")
        tables = [t for t in TABLES if t in set(tables) | set(held_tables)]
        seeds = held_seeds if seeds is None else seeds
    elif root.exists() and any(root.iterdir()):
        raise ValueError(f"{root} is not empty and holds no {STATE}; choose another --out")
    budget = replace(budget, seeds=seeds or budget.seeds)
    root.mkdir(parents=True, exist_ok=True)
    state_path.write_text(json.dumps({"budget": budget_name, "tables": tables, "seeds": budget.seeds}))
    requested = plan(table, budget)
    counts = run_grid(distinct_runs(requested), root, workers, backend, address, quiet)
    from ..experiments.report import write_report
    report = write_report(root, {t: specs for t, specs in plan("all", budget).items() if t in tables}, budget)
    return {**counts, "report": str(root / "report.md"), "missing": report["problems"]}


def experiment_main(argv) -> int:
    parser = argparse.ArgumentParser(prog="safeplan experiment",
                                     description="rerun the paper's tables and figures (resumable)")
    parser.add_argument("table", help=f"{', '.join(TABLES)} or all")
    parser.add_argument("--budget", default="smoke", help=", ".join(BUDGETS))
    parser.add_argument("--out", required=True, help="results folder (rerun the same command to resume)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per (task, algorithm); default: the budget's (3)")
    parser.add_argument("--backend", default="local", help=", ".join(BACKENDS))
    parser.add_argument("--address", default=None, help="Ray cluster address (--backend ray); default: a local "
                                                         "instance on 127.0.0.1")
    parser.add_argument("--workers", type=int, default=None, help="parallel runs (local backend; default: cores)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        summary = run_experiment(args.table, args.budget, args.out, args.backend, args.address, args.workers, args.quiet,
                                 args.seeds)
    except ValueError as error:
        print(f"safeplan experiment: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"safeplan experiment: interrupted; rerun the same command to resume from {args.out}", file=sys.stderr)
        return 130
    print(f"{summary['ran']} runs done ({len(summary['reevaluated'])} of them only evaluated again), {summary['skipped']} "
          f"already finished, {len(summary['corrupt_rerun'])} corrupt reruns, {len(summary['failed'])} failed -> "
          f"{summary['report']}")
    print(json.dumps(summary))
    return 1 if summary["failed"] else 0


def evaluate_main(argv) -> int:
    parser = argparse.ArgumentParser(prog="safeplan evaluate",
                                     description="test a trained policy as deployed (with its shield when it has one)")
    parser.add_argument("--checkpoint", required=True, help="a checkpoint.pt written by safeplan train / experiment")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--no-shield", action="store_true", help="run the policy alone, even if it was trained with one")
    parser.add_argument("--seed", type=int, default=0, help="action-sampling seed (episode worlds are fixed)")
    args = parser.parse_args(argv)
    if not Path(args.checkpoint).is_file():
        print(f"safeplan evaluate: no checkpoint file at {args.checkpoint}", file=sys.stderr)
        return 2
    from ..experiments.evaluate import evaluate
    from ..learning.failure_causes import FAILURE_CAUSES
    try:
        result = evaluate(args.checkpoint, args.episodes, shield=not args.no_shield, seed=args.seed)
    except ValueError as error:
        print(f"safeplan evaluate: {error}", file=sys.stderr)
        return 2
    print(f"{result['algo']} on {result['task']}, {result['episodes']} episodes "
          f"({'with' if result['shield'] else 'without'} shield): return {result['return_mean']:.2f}"
          f"±{result['return_std']:.2f}, cost {result['cost_mean']:.2f}, failure rate {result['failure_rate']:.2f}, "
          f"{result['interventions']} interventions"
          + (f" ({result['plan_steps']} plan steps, plan_horizon {result['plan_horizon']})" if "plan_steps" in result else ""))
    causes = ", ".join(f"{cause} {result[f'failures_{cause}']}" for cause in FAILURE_CAUSES if result[f"failures_{cause}"])
    print(f"{result['danger_steps']} danger steps, {result['failures']} failing steps"
          + (f" ({causes}; lead >= 3 steps: {result['lead_3plus']}, mean lead "
             f"{result['lead_time_sum'] / result['failures']:.1f})" if result["failures"] else ""))
    print(json.dumps(result))
    return 0
