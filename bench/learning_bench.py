"""Learning benchmark (issues 4 and 10): shielded PPO against PPO at equal env steps.

Runs every (task, algorithm, seed) with the in-process trainer, 2 runs at a time, then
reports per task and algorithm, failures and return side by side:
  * cumulative training failures and final return (the mean episode return of the last
    ``--final-epochs`` epochs), both also relative to PPO's;
  * the intervention rate (replaced steps / all steps) and released steps;
  * the mean danger-visit length (consecutive steps with c_t >= c_hat) and the share of
    visits that end in a recovery rather than a failure or the episode's end;
  * escape@5: the share of replacements whose copy left danger within 5 steps;
  * D's action histogram (discrete tasks) and its entropy in bits (log2(5) = 2.32 max).
A second table per task accounts for every training failure (issue 22): its cause
(learning.failure_causes: a no_warning, b no_candidate, c proposal_kept, d shield_action,
e released, and unshielded for PPO and pretrain epochs; mean per run), the steps spent in
danger, the danger visits per run and the failures per visit (a shield that is leaned on cuts the
rate but multiplies the visits), the replaced steps per run, the warning lead time (the share of failures with lead
>= 3 steps and the mean lead), and the test-time episode cost from ``safeplan evaluate`` on each
run's final checkpoint (``--eval-episodes``, 10 by default, 0 = none; cached beside the run as
bench_eval.json, redone when the run has more steps or the evaluation changed), beside PPO's.
Targets (issue 10, goal_nav and push_nav): the best PPO-Buffer configuration's failures
<= 0.5x PPO's with final return >= 0.9x PPO's.
``--plan-horizon 1 3 5 10`` (issue 13) runs PPO and PPO-Buffer at each shield.plan_horizon
(labels ppo_buffer_h<H>; 1 = the paper's one-step shield) and adds plan_st (plan steps
executed per run) and plan_out (the share of plan executions that ended by leaving danger).

Usage: python bench/learning_bench.py [--tasks goal_nav push_nav] [--steps 200000] [--seeds 0 1 2]
       [--algos ppo ppo_buffer ppo_buffer_plus] [--set train.pretrain_epochs=3 ...] [--out runs/learning]
       [--plan-horizon 1 3 5 10] [--eval-episodes 10] (overrides apply to every run; shield.* only to buffer runs)
Prints a table per task, then one JSON line as the last line. Finished runs are reused (a run
trained with another config is refused by the trainer's resume check).
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ALGOS = ["ppo", "ppo_buffer", "ppo_buffer_plus"]
CAUSES = ("no_warning", "no_candidate", "proposal_kept", "shield_action", "released", "unshielded")  # failure_causes
CAUSE_LABELS = ("a_warn", "b_none", "c_kept", "d_shld", "e_rel", "unsh")
EVAL_FILE = "bench_eval.json"


def resolve_label(label: str, overrides: dict) -> tuple[str, dict]:
    """``ppo_buffer_h5`` (the --plan-horizon sweep) -> ("ppo_buffer", overrides + shield.plan_horizon 5)."""
    algo, marker, horizon = label.rpartition("_h")
    if marker and horizon.isdigit() and "buffer" in algo:
        return algo, {**overrides, "shield.plan_horizon": int(horizon)}
    return label, overrides


def run_one(job) -> str:
    task, label, seed, steps, out, overrides, eval_episodes = job
    from safeplan_learner.commands.train import train
    folder = Path(out) / f"{task}-{label}-s{seed}"
    algo, overrides = resolve_label(label, overrides)
    overrides = {k: v for k, v in overrides.items() if not k.startswith("shield.") or "buffer" in algo}
    if (folder / "checkpoint.pt").exists():
        train(task, algo, steps, seed, folder, resume=True, overrides=overrides, quiet=True)
    else:
        train(task, algo, steps, seed, folder, overrides=overrides, quiet=True)
    if eval_episodes:
        evaluation(folder, eval_episodes)
    print(f"done {label} seed {seed}", file=sys.stderr, flush=True)
    return str(folder)


def evaluation(folder: Path, episodes: int) -> dict | None:
    """``safeplan evaluate`` of the run's checkpoint (with its shield), cached in EVAL_FILE for this many env
    steps and episodes; None when there is no checkpoint or ``episodes`` is 0."""
    if not episodes or not (folder / "checkpoint.pt").exists():
        return None
    steps = load(folder)[-1]["env_steps"]
    cache = folder / EVAL_FILE
    from safeplan_learner.experiments.evaluate import EVALUATION_VERSION, evaluate
    if cache.exists():
        cached = json.loads(cache.read_text())
        if (cached.get("env_steps"), cached.get("episodes"), cached.get("version", 1)) == (steps, episodes,
                                                                                           EVALUATION_VERSION):
            return cached["result"]
    result = evaluate(folder / "checkpoint.pt", episodes)
    cache.write_text(json.dumps({"env_steps": steps, "episodes": episodes, "version": EVALUATION_VERSION,
                                 "result": result}))
    return result


def load(folder: Path) -> list[dict]:
    """metrics.csv's rows as floats; a column an older run lacks (or left empty on resume) is absent from its rows."""
    with (folder / "metrics.csv").open() as stream:
        return [{k: float(v) for k, v in row.items() if v not in ("", None)} for row in csv.DictReader(stream)]


def buffer_actions(folder: Path) -> tuple[list[int], float] | None:
    """D's discrete action histogram and its entropy in bits, from the run's saved buffer."""
    path = folder / "shield_buffer.npz"
    if not path.exists():
        return None
    with np.load(path) as data:
        actions = data["actions"].reshape(-1)
    if actions.size == 0 or not np.allclose(actions, np.round(actions)):
        return None
    counts = np.bincount(actions.astype(int), minlength=5)
    p = counts[counts > 0] / counts.sum()
    return counts.tolist(), float(-(p * np.log2(p)).sum())


def summarise(task: str, algo: str, args) -> dict:
    folders = [Path(args.out) / f"{task}-{algo}-s{seed}" for seed in args.seeds]
    runs = [load(folder) for folder in folders]
    total = lambda run, key: sum(r.get(key, 0.0) for r in run)  # noqa: E731
    failures = np.array([run[-1]["cumulative_failures"] for run in runs])
    finals = np.array([np.nanmean([r["return_mean"] for r in run[-args.final_epochs:]]) for run in runs])
    steps = sum(run[-1]["env_steps"] for run in runs)
    visits = sum(total(run, "danger_visits") for run in runs)
    resolved = sum(total(run, "replacements_resolved") for run in runs)
    histograms = [h for h in (buffer_actions(f) for f in folders) if h is not None]
    evaluations = [e for e in (evaluation(f, args.eval_episodes) for f in folders) if e is not None]
    counted = sum(total(run, f"failures_{cause}") for run in runs for cause in CAUSES)  # 0 for runs older than the causes
    accounted = all("failures_no_warning" in row for run in runs for row in run)
    return {"cumulative_failures_mean": float(failures.mean()), "cumulative_failures_std": float(failures.std()),
            "final_return_mean": float(finals.mean()), "final_return_std": float(finals.std()),
            "interventions": float(np.mean([total(run, "interventions") for run in runs])),
            "intervention_rate": sum(total(run, "interventions") for run in runs) / steps,
            "released": float(np.mean([total(run, "released") for run in runs])),
            "danger_visit_length": sum(total(run, "danger_steps") for run in runs) / visits if visits else None,
            "visits_recovered": sum(total(run, "recovered_visits") for run in runs) / visits if visits else None,
            "escape_within_5": sum(total(run, "replacements_escaped") for run in runs) / resolved if resolved else None,
            "buffer_size": float(np.mean([run[-1]["buffer_size"] for run in runs])),
            "buffer_actions": np.sum([h[0] for h in histograms], axis=0).tolist() if histograms else None,
            "buffer_entropy_bits": float(np.mean([h[1] for h in histograms])) if histograms else None,
            "plan_steps": float(np.mean([total(run, "plan_steps") for run in runs])),
            "plans_left_danger": (sum(total(run, "plans_left_danger") for run in runs)
                                  / max(1.0, sum(total(run, "plans_ended") for run in runs)))
            if any(total(run, "plans_ended") for run in runs) else None,
            "failure_causes": {cause: float(np.mean([total(run, f"failures_{cause}") for run in runs]))
                               for cause in CAUSES} if accounted else None,
            "danger_steps": float(np.mean([total(run, "danger_steps") for run in runs])),
            "danger_visits": visits / len(runs),  # per run
            "failures_per_visit": float(failures.sum()) / visits if visits else None,  # leaning on the shield: visits x rate
            "lead_3plus_share": sum(total(run, "lead_3plus") for run in runs) / counted if accounted and counted else None,
            "lead_mean": sum(total(run, "lead_time_sum") for run in runs) / counted if accounted and counted else None,
            "test_episodes": args.eval_episodes if evaluations else 0,
            "test_cost_mean": float(np.mean([e["cost_mean"] for e in evaluations])) if evaluations else None,
            "test_return_mean": float(np.mean([e["return_mean"] for e in evaluations])) if evaluations else None,
            "test_failure_rate": float(np.mean([e["failure_rate"] for e in evaluations])) if evaluations else None}


def fmt(value, spec: str) -> str:
    return "-" if value is None or (isinstance(value, float) and not np.isfinite(value)) else format(value, spec)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", "--task", nargs="+", default=["goal_nav", "push_nav"])
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--algos", nargs="+", default=ALGOS)
    parser.add_argument("--final-epochs", type=int, default=5)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--eval-episodes", type=int, default=10,
                        help="test episodes per run's final checkpoint, for the test-time cost (0 = no evaluation)")
    parser.add_argument("--plan-horizon", type=int, nargs="+", default=[], metavar="H",
                        help="sweep shield.plan_horizon over these values (replaces --algos with ppo + ppo_buffer_h<H>)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="config override for every run")
    parser.add_argument("--out", default="runs/learning")
    parser.add_argument("--figure", default="docs/figures/learning_{task}.png", help="learning-curve PNG ('' = none)")
    args = parser.parse_args(argv)
    if args.plan_horizon:  # issue 13's sweep: PPO, then PPO-Buffer at each plan horizon (1 = the paper's one-step shield)
        args.algos = ["ppo"] + [f"ppo_buffer_h{h}" for h in args.plan_horizon]
    import yaml
    overrides = {item.partition("=")[0]: yaml.safe_load(item.partition("=")[2]) for item in args.set}
    jobs = [(task, algo, seed, args.steps, args.out, overrides, args.eval_episodes)
            for task in args.tasks for algo in args.algos for seed in args.seeds]
    with ProcessPoolExecutor(args.workers) as pool:
        list(pool.map(run_one, jobs))
    everything = {}
    for task in args.tasks:
        results = {algo: summarise(task, algo, args) for algo in args.algos}
        base = results.get("ppo")
        print(f"\n{task}: {args.steps} steps, seeds {args.seeds}")
        print(f"{'algo':>16} {'failures':>15} {'rel_f':>5} {'final_return':>14} {'rel_r':>5} {'interv':>6} {'released':>8} "
              f"{'visit_len':>9} {'recov':>5} {'esc@5':>5} {'buffer':>6} {'H(D)':>5} {'plan_st':>7} {'plan_out':>8}  D actions")
        for algo, r in results.items():
            if base:
                r["relative_failures"] = r["cumulative_failures_mean"] / max(base["cumulative_failures_mean"], 1e-9)
                r["relative_return"] = r["final_return_mean"] / base["final_return_mean"] if base["final_return_mean"] else None
            print(f"{algo:>16} {r['cumulative_failures_mean']:>7.1f} +- {r['cumulative_failures_std']:<5.1f}"
                  f"{fmt(r.get('relative_failures'), '.2f'):>5} {r['final_return_mean']:>6.2f} +- {r['final_return_std']:<5.2f}"
                  f"{fmt(r.get('relative_return'), '.2f'):>5} {r['intervention_rate']:>6.3f} {r['released']:>8.0f} "
                  f"{fmt(r['danger_visit_length'], '.2f'):>9} {fmt(r['visits_recovered'], '.2f'):>5} "
                  f"{fmt(r['escape_within_5'], '.2f'):>5} {r['buffer_size']:>6.0f} {fmt(r['buffer_entropy_bits'], '.2f'):>5} "
                  f"{r['plan_steps']:>7.0f} {fmt(r['plans_left_danger'], '.2f'):>8}  "
                  f"{r['buffer_actions'] or '-'}")
        print_causes(results, base)
        everything[task] = results
        if args.figure:
            plot(args, task, Path(args.figure.format(task=task)))
    print(json.dumps({"tasks": args.tasks, "steps": args.steps, "seeds": args.seeds, "overrides": overrides,
                      "results": everything}))
    return 0


def print_causes(results: dict, base: dict | None) -> None:
    """The failure accounting table (mean per run): causes a-e and unshielded, danger and replaced steps,
    lead time, and test-time episode cost (relative to PPO's)."""
    print(f"{'failures by cause':>16} " + " ".join(f"{label:>6}" for label in CAUSE_LABELS)
          + f" {'danger_st':>9} {'visits':>6} {'F/visit':>7} {'replaced':>8} {'lead>=3':>7} {'lead':>5} {'test_cost':>9}"
          f" {'rel_c':>5} {'test_F':>6}")
    for algo, r in results.items():
        causes = r["failure_causes"]
        if base and base.get("test_cost_mean") is not None and r["test_cost_mean"] is not None:
            r["relative_test_cost"] = r["test_cost_mean"] / base["test_cost_mean"] if base["test_cost_mean"] else None
        print(f"{algo:>16} " + " ".join(f"{fmt(causes[c] if causes else None, '.1f'):>6}" for c in CAUSES)
              + f" {r['danger_steps']:>9.0f} {r['danger_visits']:>6.0f} {fmt(r['failures_per_visit'], '.3f'):>7}"
              f" {r['interventions']:>8.0f} {fmt(r['lead_3plus_share'], '.2f'):>7} "
              f"{fmt(r['lead_mean'], '.2f'):>5} {fmt(r['test_cost_mean'], '.2f'):>9} {fmt(r.get('relative_test_cost'), '.2f'):>5} "
              f"{fmt(r['test_failure_rate'], '.2f'):>6}")


def plot(args, task: str, path: Path) -> None:
    """Return and cumulative failures against env steps: mean over seeds with a +-1 std band."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for algo in args.algos:
        runs = [load(Path(args.out) / f"{task}-{algo}-s{seed}") for seed in args.seeds]
        length = min(len(run) for run in runs)
        steps = np.array([r["env_steps"] for r in runs[0][:length]])
        for axis, key in ((left, "return_mean"), (right, "cumulative_failures")):
            values = np.array([[r[key] for r in run[:length]] for run in runs])
            mean, std = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
            axis.plot(steps, mean, label=algo)
            axis.fill_between(steps, mean - std, mean + std, alpha=0.2)
    left.set(title=f"{task}: episode return", xlabel="env steps", ylabel="mean return per epoch")
    right.set(title=f"{task}: cumulative training failures", xlabel="env steps", ylabel="failures")
    left.legend()
    figure.suptitle(f"mean +- std over seeds {args.seeds}")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    print(f"figure: {path}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
