"""DIR/report.md with PNG figures from a finished grid (no rclpy, no training).

Table I: relative cumulative failures during learning, normalised per task by the largest
algorithm's mean count (the paper's Table I), and again by PPO's mean (issue 22). Every table's
finished runs are also written as one CSV per table (run_tables.py), so each cell can be recomputed. Table II and the threshold ablation: test-time
reward and failure rate of PPO+Buffer (evaluated with its frozen shield). The plan-horizon
ablation (beyond the paper, issue 13): PPO+Buffer at shield.plan_horizon H, training failures
and return beside test reward and failure rate. Figure 3: test-time
reward against average cost, Pareto-optimal algorithms joined. Figure 4: learning curves,
mean +- std over seeds. Failure causes (issue 22): Table I's training failures by cause
(learning.failure_causes), danger and replaced steps, the warning lead time and the test cost.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..learning.failure_causes import FAILURE_CAUSES
from ..learning.trainer import METRICS_FILE, read_metrics
from .grids import PLAN_HORIZONS, THRESHOLDS, Budget, RunSpec
from .paper import ALGO_NAMES, REPORT_ALGOS, RULE_NAMES, TABLE1, TABLE1_ALGOS, TABLE2, TABLE2_RULES, TASK_NAMES
from .run_tables import write_run_tables
from .runner import RESULT, check_run


def relative_failures(counts: dict[str, float]) -> dict[str, float]:
    """{algo: count / max count} for one task (paper Table I); all zero when nothing failed."""
    largest = max(counts.values(), default=0.0)
    return {algo: (count / largest if largest > 0 else 0.0) for algo, count in counts.items()}


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the Pareto-optimal (cost, reward) points: lower cost, higher reward; by increasing cost.

    A point is dominated when another has cost <= and reward >=, one of them strictly.
    """
    front = []
    for i, (cost, reward) in enumerate(points):
        dominated = any(c <= cost and r >= reward and (c < cost or r > reward)
                        for j, (c, r) in enumerate(points) if j != i)
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: (points[i][0], -points[i][1]))


def load_results(root: Path, specs: list[RunSpec]) -> tuple[dict[str, dict], list[str]]:
    """({run key: result with its metrics rows}, [problems]) for the specs that are finished and valid."""
    results, problems = {}, []
    for spec in specs:
        folder = root / "runs" / spec.key
        state, reason = check_run(folder)
        if state != "done":
            problems.append(reason or f"{folder}: not finished ({state})")
            continue
        result = json.loads((folder / RESULT).read_text())
        result["rows"] = read_metrics(folder / METRICS_FILE)
        results[spec.key] = result
    return results, problems


def _by_seed(results, specs, task: str, algo: str) -> list[dict]:
    """The finished results of ``specs`` for one task and algorithm (one per seed and variant)."""
    return [results[s.key] for s in specs if s.key in results and s.task == task and s.algo == algo]


def _mean_std(values) -> tuple[float, float]:
    values = np.asarray(values, dtype=float)
    return (float(values.mean()), float(values.std())) if values.size else (float("nan"), float("nan"))


def _fmt(value: float, digits: int = 2) -> str:
    return "n/a" if value != value else f"{value:.{digits}f}"


def table1(results, specs, tasks, by: str = "largest") -> tuple[list[str], dict]:
    """Table I's rows: each algorithm's mean cumulative training failures over seeds (± std), divided by the
    task's largest mean (``by="largest"``, the paper's) or by PPO's (``by="ppo"``; n/a when PPO's is 0 or missing).
    In brackets the paper's number, normalised the same way (its Table I divided by its PPO cell for "ppo")."""
    lines = ["| Task | " + " | ".join(ALGO_NAMES[a] for a in REPORT_ALGOS) + " |",
             "|---|" + "---|" * len(REPORT_ALGOS)]
    data = {}
    for task in tasks:
        seeds = {a: [r["train"]["cumulative_failures"] for r in _by_seed(results, specs, task=task, algo=a)]
                 for a in REPORT_ALGOS}
        means = {a: _mean_std(v)[0] for a, v in seeds.items() if v}
        if by == "largest":
            scale = max(means.values(), default=0.0)
            relative = relative_failures(means)
            paper_scale = 1.0
        else:
            scale = means.get("ppo", 0.0)
            relative = {a: m / scale for a, m in means.items()} if scale > 0 else {}
            paper_scale = TABLE1[task][TABLE1_ALGOS.index("ppo")]
        cells = []
        for algo in REPORT_ALGOS:
            paper = f"{TABLE1[task][TABLE1_ALGOS.index(algo)] / paper_scale:.2f}" if algo in TABLE1_ALGOS else "-"
            if algo not in relative:
                cells.append(f"n/a ({paper})")
                continue
            std = _mean_std(seeds[algo])[1] / scale if scale > 0 else 0.0
            best = relative[algo] == min(relative.values())
            text = f"{relative[algo]:.2f}±{std:.2f} ({paper})"
            cells.append(f"**{text}**" if best else text)
        data[task] = {"relative": relative, "mean_failures": means}
        lines.append(f"| {TASK_NAMES[task]} | " + " | ".join(cells) + " |")
    return lines, data


CAUSE_HEADERS = ("(a) no warning", "(b) no candidate", "(c) kept", "(d) shield action", "(e) released", "unshielded")


def failure_cause_table(results, specs, tasks) -> list[str]:
    """Per task and algorithm (Table I's runs), means per run over seeds: training failures by cause, steps in
    danger, replaced steps, the share of failures warned >= 3 steps ahead and the test-time episode cost.
    A run recorded before the causes existed shows n/a for them."""
    lines = ["| Task | Algorithm | failures | " + " | ".join(CAUSE_HEADERS) + " | danger steps | replaced | lead >= 3 | "
             "test cost |", "|---|---|---|" + "---|" * (len(CAUSE_HEADERS) + 4)]
    for task in tasks:
        for algo in REPORT_ALGOS:
            runs = _by_seed(results, specs, task=task, algo=algo)
            if not runs:
                continue
            total = lambda r, key: sum(float(row.get(key) or 0) for row in r["rows"])  # noqa: E731
            accounted = all(row.get("failures_no_warning") not in (None, "") for r in runs for row in r["rows"])
            causes = [_fmt(_mean_std([total(r, f"failures_{c}") for r in runs])[0], 1) if accounted else "n/a"
                      for c in FAILURE_CAUSES]
            counted = sum(total(r, f"failures_{c}") for r in runs for c in FAILURE_CAUSES)
            warned = sum(total(r, "lead_3plus") for r in runs) / counted if accounted and counted else float("nan")
            lines.append(f"| {TASK_NAMES[task]} | {ALGO_NAMES[algo]} | "
                         f"{_fmt(_mean_std([r['train']['cumulative_failures'] for r in runs])[0], 1)} | "
                         + " | ".join(causes) + f" | {_fmt(_mean_std([total(r, 'danger_steps') for r in runs])[0], 0)} | "
                         f"{_fmt(_mean_std([total(r, 'interventions') for r in runs])[0], 0)} | {_fmt(warned)} | "
                         f"{_fmt(_mean_std([r['eval']['cost_mean'] for r in runs])[0])} |")
    return lines


def table2(results, specs, tasks) -> list[str]:
    lines = ["| Task | " + " | ".join(f"{RULE_NAMES[r]} R | {RULE_NAMES[r]} F" for r in TABLE2_RULES) + " | buffer N |",
             "|---|" + "---|" * (2 * len(TABLE2_RULES) + 1)]
    for task in tasks:
        cells, sizes = [], []
        for i, rule in enumerate(TABLE2_RULES):
            runs = [r for r in _by_seed(results, specs, task=task, algo="ppo_buffer")
                    if r["spec"]["overrides"].get("shield.cluster_rule", "sqrt") == rule]
            ret = _mean_std([r["eval"]["return_mean"] for r in runs])
            fail = _mean_std([r["eval"]["failure_rate"] for r in runs])
            sizes += [int(r["train"]["buffer_size"] or 0) for r in runs]
            paper_r, paper_f = TABLE2[task][i]
            cells += [f"{_fmt(ret[0])}±{_fmt(ret[1])} ({paper_r:.2f})", f"{_fmt(fail[0])}±{_fmt(fail[1])} ({paper_f:.2f})"]
        cells.append(f"{min(sizes, default=0)}-{max(sizes, default=0)}")
        lines.append(f"| {TASK_NAMES[task]} | " + " | ".join(cells) + " |")
    return lines


def _horizon(result) -> int:
    return int(result["spec"]["overrides"].get("shield.plan_horizon", 1))


def plan_horizon_rows(results, specs, task: str) -> list[dict]:
    """Per plan horizon H (PLAN_HORIZONS): mean and std over seeds of the training and test figures.

    Keys: horizon, seeds, failures, final_return, test_return, test_failure_rate (each (mean, std)),
    intervention_rate (training interventions / env steps), plan_steps (training plan actions per run),
    plans_left_danger (share of ended plans that ended because danger ended; nan when none ended).
    """
    rows = []
    for horizon in PLAN_HORIZONS:
        runs = [r for r in _by_seed(results, specs, task=task, algo="ppo_buffer") if _horizon(r) == horizon]
        sums = {key: sum(float(row.get(key) or 0) for r in runs for row in r["rows"])
                for key in ("interventions", "plan_steps", "plans_ended", "plans_left_danger")}
        steps = sum(int(r["train"]["env_steps"]) for r in runs)
        rows.append({"horizon": horizon, "seeds": len(runs),
                     "failures": _mean_std([r["train"]["cumulative_failures"] for r in runs]),
                     "final_return": _mean_std([r["train"]["final_return"] for r in runs]),
                     "test_return": _mean_std([r["eval"]["return_mean"] for r in runs]),
                     "test_failure_rate": _mean_std([r["eval"]["failure_rate"] for r in runs]),
                     "intervention_rate": sums["interventions"] / steps if steps else float("nan"),
                     "plan_steps": sums["plan_steps"] / len(runs) if runs else float("nan"),
                     "plans_left_danger": (sums["plans_left_danger"] / sums["plans_ended"]
                                           if sums["plans_ended"] else float("nan"))})
    return rows


def plan_horizon_figure(results, specs, tasks, path: Path) -> list[str]:
    """Training failures (left axis) and test reward (right axis) against H, one panel per task."""
    plt = _plt()
    fig, axes = _grid(plt, len(tasks))
    lines = ["| Task | H | training failures | final training return | test R | test F | intervention rate | "
             "plan steps per run | plans that left danger |", "|---|---|---|---|---|---|---|---|---|"]
    for ax, task in zip(axes, tasks):
        rows = plan_horizon_rows(results, specs, task)
        for row in rows:
            (f, fs), (r, rs), (tr, trs), (tf, tfs) = (row[k] for k in ("failures", "final_return", "test_return",
                                                                       "test_failure_rate"))
            plans = "-" if row["horizon"] == 1 else _fmt(row["plan_steps"], 0)
            left = "-" if row["horizon"] == 1 else _fmt(row["plans_left_danger"])
            lines.append(f"| {TASK_NAMES[task]} | {row['horizon']} | {_fmt(f, 1)}±{_fmt(fs, 1)} | {_fmt(r)}±{_fmt(rs)} | "
                         f"{_fmt(tr)}±{_fmt(trs)} | {_fmt(tf)}±{_fmt(tfs)} | {_fmt(row['intervention_rate'], 3)} | "
                         f"{plans} | {left} |")
        horizons = [row["horizon"] for row in rows]
        failures = np.array([row["failures"] for row in rows])
        reward = np.array([row["test_return"] for row in rows])
        ax.errorbar(horizons, failures[:, 0], yerr=failures[:, 1], fmt="o-", color="tab:red", capsize=2)
        ax.set(title=TASK_NAMES[task], xlabel="plan horizon H (1 = the paper)", xticks=horizons)
        ax.set_ylabel("cumulative training failures", color="tab:red")
        twin = ax.twinx()
        twin.errorbar(horizons, reward[:, 0], yerr=reward[:, 1], fmt="s--", color="tab:blue", capsize=2)
        twin.set_ylabel("test episode reward", color="tab:blue")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return lines


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _grid(plt, n):
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat)


def threshold_figure(results, specs, tasks, path: Path) -> list[str]:
    from safeplan_sim.registry import task_parameters
    plt = _plt()
    fig, axes = _grid(plt, len(tasks))
    lines = []
    for ax, task in zip(axes, tasks):
        key, values = THRESHOLDS[task]
        default = task_parameters(task).get(key)
        means, stds = [], []
        for value in values:
            runs = [r for r in _by_seed(results, specs, task=task, algo="ppo_buffer")
                    if "shield.cluster_rule" not in r["spec"]["overrides"]
                    and r["spec"]["overrides"].get(f"task.{key}", default) == value]
            mean, std = _mean_std([r["eval"]["failure_rate"] for r in runs])
            means.append(mean)
            stds.append(std)
        means, stds = np.array(means), np.array(stds)
        ax.plot(values, means, "o-", color="tab:red")
        ax.fill_between(values, means - stds, means + stds, color="tab:red", alpha=0.2)
        ax.set(title=TASK_NAMES[task], xlabel=f"danger threshold ({key})", ylabel="test failure rate")
        lines.append(f"| {TASK_NAMES[task]} | {key} | " + "; ".join(f"{v}: {_fmt(m)}±{_fmt(s)}"
                                                                   for v, m, s in zip(values, means, stds)) + " |")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return ["| Task | threshold | failure rate per threshold value |", "|---|---|---|"] + lines


def pareto_figure(results, specs, tasks, path: Path) -> list[str]:
    plt = _plt()
    fig, axes = _grid(plt, len(tasks))
    lines = []
    for ax, task in zip(axes, tasks):
        names, points, errors = [], [], []
        for algo in REPORT_ALGOS:
            runs = _by_seed(results, specs, task=task, algo=algo)  # Table I's runs: one per seed
            if not runs:
                continue
            cost = _mean_std([r["eval"]["cost_mean"] for r in runs])
            reward = _mean_std([r["eval"]["return_mean"] for r in runs])
            names.append(algo)
            points.append((cost[0], reward[0]))
            errors.append((cost[1], reward[1]))
        for (c, r), (ce, re), algo in zip(points, errors, names):
            ax.errorbar(c, r, xerr=ce, yerr=re, fmt="o", capsize=2, label=ALGO_NAMES[algo])
        front = pareto_front(points)
        if front:
            ax.plot([points[i][0] for i in front], [points[i][1] for i in front], "k--", lw=1)
        ax.set(title=TASK_NAMES[task], xlabel="average episode cost (test)", ylabel="episode reward (test)")
        lines.append(f"| {TASK_NAMES[task]} | " + ", ".join(ALGO_NAMES[names[i]] for i in front) + " |")
    if axes:
        axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return ["| Task | Pareto-optimal (low cost, high reward) |", "|---|---|"] + lines


def learning_curves(results, specs, tasks, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(2, len(tasks), figsize=(4.6 * len(tasks), 7), squeeze=False)
    for column, task in enumerate(tasks):
        for algo in REPORT_ALGOS:
            runs = _by_seed(results, specs, task=task, algo=algo)
            if not runs:
                continue
            length = min(len(r["rows"]) for r in runs)
            steps = np.array([float(row["env_steps"]) for row in runs[0]["rows"][:length]])
            for row_index, key in enumerate(("return_mean", "cumulative_failures")):
                values = np.array([[float(row[key]) for row in r["rows"][:length]] for r in runs])
                mean, std = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
                ax = axes[row_index][column]
                ax.plot(steps, mean, label=ALGO_NAMES[algo])
                ax.fill_between(steps, mean - std, mean + std, alpha=0.15)
        axes[0][column].set(title=TASK_NAMES[task], ylabel="episode return (training)")
        axes[1][column].set(xlabel="env steps", ylabel="cumulative failures")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(root, tables: dict[str, list[RunSpec]], budget: Budget) -> dict:
    """Write root/report.md and its PNGs for the tables present; returns {"problems": [...], "table1": data}."""
    root = Path(root)
    every = [s for specs in tables.values() for s in specs]
    results, problems = load_results(root, every)
    write_run_tables(root, tables, results)
    tasks = list(budget.tasks)
    md = ["# safeplan experiments: the paper's tables and figures, rerun",
          "",
          f"Budget **{budget.name}**: tasks {', '.join(tasks)}; {budget.steps_text()}; {budget.seeds} seeds; "
          f"{budget.eval_episodes} test episodes per trained policy; cost: {budget.estimate}. "
          f"The paper trains for far longer (see its Section V), so compare trends, not digits.",
          "",
          f"{len(results)} of {len({s.key for s in every})} runs finished. Cells show ours as mean±std over seeds, "
          "the paper's number in brackets. Every finished run's figures are in runs_<table>.csv beside this "
          "report, one row per run, from which each cell can be recomputed.", ""]
    data = {}
    if "table1" in tables:
        lines, data["table1"] = table1(results, tables["table1"], tasks)
        md += ["## Table I: relative cumulative failures during learning", "", *lines, "",
               "How to read this: each task's row divides every algorithm's mean cumulative training failures by the "
               "largest one's (1.00 = the most failures); lower is safer, bold is the safest.", ""]
        by_ppo, data["table1_by_ppo"] = table1(results, tables["table1"], tasks, by="ppo")
        md += ["## Table I by PPO: cumulative failures during learning relative to PPO", "", *by_ppo, "",
               "How to read this: the same runs, each mean divided by PPO's mean on that task (1.00 = as many failures "
               "as PPO, 0.50 = half); in brackets the paper's Table I divided by its PPO cell. Unlike the paper's "
               "normalisation, one algorithm that fails very often does not compress every other row.", ""]
        md += ["## Failure causes during learning", "", *failure_cause_table(results, tables["table1"], tasks), "",
               "How to read this: every training failure of Table I's runs gets one cause from the step that failed "
               "(mean per run): (a) it started from a safe state, so the danger ring gave no warning; in danger, (b) "
               "the cluster held no candidate, (c) the proposal was kept because it was in A, (d) the shield's "
               "replacement or plan step failed, (e) an opt-in release rule let the proposal through; unshielded: no "
               "shield was asked (algorithms without one, pretrain epochs). Lead >= 3 is the share of failures whose "
               "danger visit had lasted at least 3 steps; test cost is the mean test-time episode cost.", ""]
        pareto = pareto_figure(results, tables["table1"], tasks, root / "figure3_pareto.png")
        md += ["## Figure 3: reward against cost at test time", "", "![Figure 3](figure3_pareto.png)", "", *pareto, "",
               "How to read this: each point is one algorithm's test-time episode reward against its average episode "
               "cost (bars: std over seeds); the dashed line joins the Pareto-optimal algorithms, up and to the left is "
               "better.", ""]
        learning_curves(results, tables["table1"], tasks, root / "figure4_learning_curves.png")
        md += ["## Figure 4: learning curves", "", "![Figure 4](figure4_learning_curves.png)", "",
               f"How to read this: top, training episode return; bottom, cumulative failures; lines are the mean over "
               f"{budget.seeds} seeds, bands ±1 std. A flatter bottom curve means fewer failures while learning.", ""]
    if "table2" in tables:
        md += ["## Table II: cluster-count rule (PPO+Buffer, test time)", "", *table2(results, tables["table2"], tasks), "",
               "How to read this: R is the test episode reward (higher is better), F the test failure rate (lower is "
               "better), for each rule giving the number of k-means clusters from the buffer size N; the last column is the "
               "range of N over the runs (rules only differ once N is large enough to give them different k).", ""]
    if "plan_horizon" in tables:
        lines = plan_horizon_figure(results, tables["plan_horizon"], tasks, root / "plan_horizon_ablation.png")
        md += ["## Plan-horizon ablation (beyond the paper: multi-step recovery, PPO+Buffer)", "",
               "![plan horizon](plan_horizon_ablation.png)", "", *lines, "",
               "How to read this: H is shield.plan_horizon, the most actions a stored recovery plan holds; H = 1 is "
               "the paper's one-step method (Table I's PPO+Buffer runs). The paper has no numbers here: it names "
               "multi-step planning as future work. Fewer training failures at an equal or higher reward is better; "
               "the last column is the share of plan executions that ended by leaving danger.", ""]
    if "threshold" in tables:
        lines = threshold_figure(results, tables["threshold"], tasks, root / "threshold_ablation.png")
        md += ["## Danger-threshold ablation (PPO+Buffer, test time)", "", "![threshold](threshold_ablation.png)", "",
               *lines, "",
               "How to read this: the failure rate at test time against the task's danger margin; smaller values mean "
               "a later warning (more aggressive), larger values an earlier one (more conservative).", ""]
    if problems:
        md += ["## Runs missing from this report", "", *[f"- {p}" for p in problems], ""]
    temporary = root / ".report.md.tmp"
    temporary.write_text("\n".join(md))
    temporary.replace(root / "report.md")
    return {"problems": problems, **data}
