"""Usage: python bench/issue10_variants.py [RUNS]  (RUNS: the folder holding the learning_bench --out folders).

Failures vs return of every shield variant measured for issue 10 (3 seeds, 200k steps), relative to PPO."""
import csv, json, sys
from pathlib import Path
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

RUNS = Path(sys.argv[1] if len(sys.argv) > 1 else "runs")
VARIANTS = {  # label: (folder, algo)
    "PPO": ("learning10", "ppo"),
    "PPO-Buffer (faithful)": ("learning10", "ppo_buffer"),
    "PPO-Buffer+ (release 0.2, interv. penalty 0.1)": ("learning10", "ppo_buffer_plus"),
    "PPO-Buffer+, learn proposed": ("learning10_proposed", "ppo_buffer_plus"),
    "PPO-Buffer, learn proposed, interv. penalty 0.1": ("learning10_proposed_norelease", "ppo_buffer"),
    "PPO-Buffer, learn proposed, interv. + danger penalty 0.1": ("learning10_buffer_danger", "ppo_buffer"),
    "PPO, danger penalty 0.1 (no shield)": ("learning10_ppo_danger", "ppo"),
}

def stats(folder, task, algo):
    fails, rets = [], []
    for seed in (0, 1, 2):
        path = RUNS / folder / f"{task}-{algo}-s{seed}" / "metrics.csv"
        if not path.exists():
            return None
        rows = list(csv.DictReader(path.open()))
        fails.append(float(rows[-1]["cumulative_failures"]))
        rets.append(np.mean([float(r["return_mean"]) for r in rows[-5:]]))
    return np.mean(fails), np.std(fails), np.mean(rets), np.std(rets)

out = {}
fig, axes = plt.subplots(1, 2, figsize=(12, 6))
for ax, task in zip(axes, ("goal_nav", "push_nav")):
    base = stats("learning10", task, "ppo")
    ax.add_patch(plt.Rectangle((0, 0.9), 0.5, 0.3, color="tab:green", alpha=0.12, label="target (<= 0.5x failures, >= 0.9x return)"))
    out[task] = {}
    for i, (label, (folder, algo)) in enumerate(VARIANTS.items()):
        s = stats(folder, task, algo)
        if s is None:
            continue
        rf, rr = s[0] / base[0], s[2] / base[2]
        out[task][label] = {"failures": round(s[0], 1), "failures_std": round(s[1], 1), "return": round(s[2], 2),
                            "return_std": round(s[3], 2), "rel_failures": round(rf, 2), "rel_return": round(rr, 2)}
        ax.errorbar(rf, rr, xerr=s[1] / base[0], yerr=s[3] / base[2], fmt="o", color=f"C{i}", capsize=3, label=label)
    ax.set_title(f"{task}: 3 seeds x 200k steps")
    ax.set_xlabel("cumulative training failures / PPO's")
    ax.set_ylabel("final return / PPO's")
    ax.set_xlim(0, 1.25); ax.set_ylim(0, 1.2); ax.grid(alpha=0.3)
handles, labels = axes[0].get_legend_handles_labels()
fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8)
fig.tight_layout(rect=(0, 0.14, 1, 1))
fig.savefig("docs/figures/issue10_variants.png", dpi=110)
print(json.dumps(out, indent=1))
