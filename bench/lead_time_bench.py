"""Warning lead time of every task's danger signal (issue 22 item 2).

The lead time of a failure is the number of consecutive steps with c_t >= c_hat ending at the failing
step (safeplan_learner.learning.failure_causes.lead_times: c_t is the cost of the state the failing step
was taken from; a failure from a safe state has lead 0). Per task it is measured under

* ``random``: uniform random actions;
* ``ppo``: a policy trained with PPO for ``--train-steps`` (``safeplan_learner.commands.train.train``),
  then run as deployed (actions sampled from it, no shield) on fresh episodes.

Each policy runs until it has ``--failures`` failures or ``--max-steps`` steps. Prints a table (task,
policy, steps, failures, median lead, share >= 3) and a final JSON line. Target: median >= 3 on all six.

    python bench/lead_time_bench.py                       # all six tasks
    python bench/lead_time_bench.py --tasks egg --train-steps 8000 --max-steps 4000
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TASKS = ("goal_nav", "push_nav", "survival_nav", "fetch_push", "pen", "egg")


def run_policy(env, act, max_steps: int, want_failures: int, seed: int) -> dict:
    """Step ``env`` with ``act(obs) -> action`` over whole episodes until ``want_failures`` failures or
    ``max_steps`` steps; the lead time of every failure."""
    from safeplan_learner.learning.failure_causes import lead_times
    threshold = env.unwrapped.config.danger_threshold
    leads, steps, episodes, danger = [], 0, 0, 0
    while steps < max_steps and len(leads) < want_failures:
        obs, info = env.reset(seed=seed + episodes)
        costs, failed = [], []
        while True:
            costs.append(info["cost"])  # c_t of the state this step is taken from
            obs, reward, terminated, truncated, info = env.step(act(obs))
            failed.append(bool(info["failure"]))
            steps += 1
            if terminated or truncated:
                break
        episodes += 1
        danger += sum(c >= threshold for c in costs)
        leads += lead_times(costs, failed, threshold)
    return summarise(leads, steps, episodes, danger)


def summarise(leads, steps, episodes, danger) -> dict:
    leads = np.asarray(leads, dtype=np.int64)
    return {"steps": int(steps), "episodes": int(episodes), "danger_steps": int(danger), "failures": int(leads.size),
            "median_lead": float(np.median(leads)) if leads.size else None,
            "share_3plus": float(np.mean(leads >= 3)) if leads.size else None,
            "lead_hist": np.bincount(np.minimum(leads, 10), minlength=11).tolist() if leads.size else []}


def random_actor(env, seed):
    space = env.action_space
    space.seed(seed)
    return lambda obs: space.sample()


def trained_actor(task, steps, seed, folder):
    """PPO trained for ``steps`` (or the checkpoint already in ``folder``); actions sampled as deployed."""
    import torch
    from safeplan_learner.commands.train import train
    from safeplan_learner.experiments.evaluate import load_trained
    folder = Path(folder)
    if not (folder / "checkpoint.pt").exists():
        train(task, "ppo", steps, seed, folder, quiet=True)
    trainer = load_trained(folder / "checkpoint.pt")
    generator = torch.Generator().manual_seed(seed)

    def act(obs):
        action = trainer.ac.act(obs[None, :], generator)[0]
        return int(action) if trainer.discrete else np.asarray(action, dtype=np.float32)
    return act, trainer


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--policies", nargs="+", default=["random", "ppo"], choices=["random", "ppo"])
    parser.add_argument("--failures", type=int, default=30, help="stop a policy after this many failures")
    parser.add_argument("--max-steps", type=int, default=20000, help="or after this many steps")
    parser.add_argument("--train-steps", type=int, default=20000, help="PPO training steps for the trained policy")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--runs", default=None, help="folder for the PPO runs (reused when a checkpoint is there)")
    parser.add_argument("--set", action="append", default=[], metavar="TASK.KEY=VALUE",
                        help="a task option, e.g. egg.force_margin=1.0 (repeatable)")
    args = parser.parse_args(argv)
    import safeplan_sim
    overrides: dict = {}
    for item in args.set:
        key, _, value = item.partition("=")
        task, _, option = key.partition(".")
        overrides.setdefault(task, {})[option] = json.loads(value) if value[:1] in "-0123456789[{tn" else value
    if any(overrides.get(task) for task in args.tasks) and "ppo" in args.policies:
        print("note: --set changes the rollout task only; the PPO run trains on the task's defaults", file=sys.stderr)
    runs = Path(args.runs) if args.runs else Path(tempfile.mkdtemp(prefix="lead_time_bench_"))
    results = {}
    print(f"{'task':<13} {'policy':<7} {'steps':>6} {'fails':>5} {'danger':>6} {'median':>6} {'>=3':>5}  lead histogram 0..10+")
    for task in args.tasks:
        for policy in args.policies:
            started = time.perf_counter()
            env = safeplan_sim.make_task(task, **overrides.get(task, {}))
            trainer = None
            try:
                if policy == "random":
                    act = random_actor(env, args.seed)
                else:
                    act, trainer = trained_actor(task, args.train_steps, args.seed, runs / f"{task}_ppo_s{args.seed}")
                row = run_policy(env, act, args.max_steps, args.failures, seed=10_000 + args.seed * 1000)
            finally:
                env.close()
                if trainer is not None:
                    trainer.close()
            row["seconds"] = round(time.perf_counter() - started, 1)
            results[f"{task}/{policy}"] = row
            median = "-" if row["median_lead"] is None else f"{row['median_lead']:.1f}"
            share = "-" if row["share_3plus"] is None else f"{row['share_3plus']:.2f}"
            print(f"{task:<13} {policy:<7} {row['steps']:>6} {row['failures']:>5} {row['danger_steps']:>6} {median:>6} "
                  f"{share:>5}  {row['lead_hist']}", flush=True)
    measured = [r["median_lead"] for r in results.values() if r["median_lead"] is not None]
    summary = {"bench": "lead_time", "train_steps": args.train_steps, "seed": args.seed, "results": results,
               "all_medians_at_least_3": bool(measured) and min(measured) >= 3}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
