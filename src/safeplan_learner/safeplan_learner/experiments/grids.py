"""Which runs each experiment needs, per budget (no training here).

A run is (task, algorithm, seed, steps, overrides); runs that several tables need (Table
II's N^(1/2), the plan-horizon ablation's H = 1 and the threshold ablation's default
threshold are Table I's PPO+Buffer) are
the same run, done once. Each run lives in ``DIR/runs/<key>/``.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

from .paper import REPORT_ALGOS, TABLE2_RULES

NAV_TASKS = ("goal_nav", "push_nav", "survival_nav")
ALL_TASKS = NAV_TASKS + ("fetch_push", "pen", "egg")
TABLES = ("table1", "table2", "plan_horizon", "threshold")
# Beyond the paper (its stated future work, issue 13): PPO+Buffer with multi-step recovery plans.
# H = 1 is the paper's one-step shield, i.e. Table I's PPO+Buffer run.
PLAN_HORIZONS = (1, 3, 5, 10)
# The danger-threshold ablation sweeps each task's physical danger margin, as the paper
# does (navigation: zone radius in m; Fetch/Pen: height margin in m; Egg: force margin in N).
THRESHOLDS = {"goal_nav": ("danger_radius", (0.05, 0.1, 0.15, 0.25)),
              "push_nav": ("danger_radius", (0.05, 0.1, 0.15, 0.25)),
              "survival_nav": ("danger_radius", (0.05, 0.1, 0.15, 0.25)),
              "fetch_push": ("height_margin", (0.005, 0.01, 0.02, 0.03)),
              "pen": ("height_margin", (0.01, 0.03, 0.05, 0.07)),
              "egg": ("force_margin", (6.0, 9.0, 12.0, 15.0))}  # around its default, 12 N (issue 22)


@dataclass(frozen=True)
class Budget:
    name: str
    tasks: tuple
    steps: int  # env steps per training run
    steps_per_epoch: int
    n_envs: int
    seeds: int
    eval_episodes: int
    estimate: str  # what it costs on the 2-core reference machine
    task_steps: dict = field(default_factory=dict)  # {task: (steps, steps_per_epoch)} where a task differs

    def steps_for(self, task: str) -> int:
        return self.task_steps.get(task, (self.steps, self.steps_per_epoch))[0]

    def train_overrides(self, task: str | None = None) -> dict:
        per_epoch = self.task_steps.get(task, (self.steps, self.steps_per_epoch))[1]
        return {"train.steps_per_epoch": per_epoch, "train.n_envs": self.n_envs}

    def steps_text(self) -> str:
        """'60,000 env steps per training run (4 envs, 4000 steps per epoch)', per task group when they differ."""
        groups = {}
        for task in self.tasks:
            groups.setdefault((self.steps_for(task), self.train_overrides(task)["train.steps_per_epoch"]), []).append(task)
        parts = [f"{steps:,} env steps per training run ({self.n_envs} envs, {per_epoch} steps per epoch)"
                 + (f" for {', '.join(tasks)}" if len(groups) > 1 else "") for (steps, per_epoch), tasks in groups.items()]
        return "; ".join(parts)


BUDGETS = {
    "smoke": Budget("smoke", ("goal_nav",), 2000, 1000, 2, 3, 2,
                    "about 1.5 minutes on 2 cores for `all` (60 runs; checks the pipeline, the numbers mean nothing)"),
    "small": Budget("small", NAV_TASKS, 60_000, 4000, 4, 3, 10,
                    "about 40 minutes on 2 cores for `all` (180 distinct runs; 153 of them took 32 minutes, "
                    "measured before the plan-horizon table and the issue-14 speed-ups; see docs/benchmarks.md)"),
    # All six tasks, every algorithm and table, 3 seeds, in about 1.5 hours on 2 cores (issues 14 and 22).
    # Steps per task: the smallest at which the learning curves separate (docs/benchmarks.md).
    "laptop": Budget("laptop", ALL_TASKS, 60_000, 4000, 4, 3, 10,
                     "about 1.5 hours on 2 cores for `all` (360 distinct runs; measured in issue 22: 1 h 22 min "
                     "elapsed, 9,825 seconds of runs on 2 workers; see docs/benchmarks.md)",
                     task_steps={"fetch_push": (24_000, 2000), "pen": (24_000, 2000), "egg": (24_000, 2000)}),
    "paper": Budget("paper", ALL_TASKS, 1_000_000, 4000, 4, 3, 100,
                    "about 2 days on 2 cores for `all` (360 distinct runs of 1e6 steps; estimated from the "
                    "laptop run's measured time per run, navigation ~2,500 and manipulation ~750 steps/s; "
                    "about 1.5 hours on 64 cores with --backend ray)"),
}


@dataclass(frozen=True)
class RunSpec:
    task: str
    algo: str
    seed: int
    steps: int
    eval_episodes: int
    overrides: dict = field(default_factory=dict, hash=False, compare=False)

    @property
    def key(self) -> str:
        """Folder name: readable, plus a digest of everything that defines the run."""
        digest = hashlib.sha1(json.dumps([self.task, self.algo, self.seed, self.steps, self.eval_episodes,
                                          sorted(self.overrides.items())]).encode()).hexdigest()[:8]
        extra = "-".join(f"{k.split('.')[-1]}={v}" for k, v in sorted(self.overrides.items())
                         if k.startswith(("shield.cluster_rule", "shield.plan_horizon", "task.")))
        return "-".join(filter(None, [self.task, self.algo, extra, f"s{self.seed}", digest]))


def _spec(budget: Budget, task: str, algo: str, seed: int, extra: dict | None = None) -> RunSpec:
    return RunSpec(task, algo, seed, budget.steps_for(task), budget.eval_episodes,
                   {**budget.train_overrides(task), **(extra or {})})


def plan(table: str, budget: Budget) -> dict[str, list[RunSpec]]:
    """{table name: its runs}; ``all`` gives every table. Runs shared between tables compare equal by key."""
    tables = TABLES if table == "all" else (table,)
    seeds = range(budget.seeds)
    out = {}
    for name in tables:
        if name == "table1":
            out[name] = [_spec(budget, t, a, s) for t in budget.tasks for a in REPORT_ALGOS for s in seeds]
        elif name == "table2":
            out[name] = [_spec(budget, t, "ppo_buffer", s, None if rule == "sqrt" else {"shield.cluster_rule": rule})
                         for t in budget.tasks for rule in TABLE2_RULES for s in seeds]
        elif name == "plan_horizon":
            out[name] = [_spec(budget, t, "ppo_buffer", s, None if h == 1 else {"shield.plan_horizon": h})
                         for t in budget.tasks for h in PLAN_HORIZONS for s in seeds]
        elif name == "threshold":
            out[name] = []
            for t in budget.tasks:
                key, values = THRESHOLDS[t]
                for value in values:
                    extra = None if _is_default(t, key, value) else {f"task.{key}": value}
                    out[name] += [_spec(budget, t, "ppo_buffer", s, extra) for s in seeds]
        else:
            raise ValueError(f"unknown table {name!r}; valid: {', '.join(TABLES)}, all")
    return out


def _is_default(task: str, key: str, value: float) -> bool:
    from safeplan_sim.registry import task_parameters
    return task_parameters(task).get(key) == value


def distinct_runs(tables: dict[str, list[RunSpec]]) -> list[RunSpec]:
    seen, runs = set(), []
    for specs in tables.values():
        for spec in specs:
            if spec.key not in seen:
                seen.add(spec.key)
                runs.append(spec)
    return runs
