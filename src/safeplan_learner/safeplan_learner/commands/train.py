"""``safeplan train``: validate everything, then run epochs with progress, metrics, TensorBoard and checkpoints."""
from __future__ import annotations

import math
import sys
from pathlib import Path

from tqdm import tqdm

from ..algos.registry import resolve
from ..learning.trainer import CHECKPOINT, METRICS, METRICS_FILE, Trainer, read_metrics, write_metrics


def train(task: str, algo: str, steps: int, seed: int, out, resume: bool = False, overrides: dict | None = None,
          quiet: bool = False) -> dict:
    """Train ``algo`` on ``task`` for ``steps`` env steps, rounded up to whole epochs (one line on stderr says
    so when it rounds); returns a summary. Raises ValueError on bad input."""
    import safeplan_sim
    task = safeplan_sim.short_name(task)
    run = resolve(algo, overrides, task=task)
    if steps < 1:
        raise ValueError(f"--steps must be >= 1, got {steps}")
    out = Path(out)
    checkpoint = out / CHECKPOINT
    if resume and not checkpoint.exists():
        raise ValueError(f"--resume: no checkpoint at {checkpoint}")
    if not resume and checkpoint.exists():
        raise ValueError(f"{out} already holds a run ({CHECKPOINT}); pass --resume to continue it or choose another --out")
    trainer = Trainer(task, run, seed, out)
    rows = []
    if resume:
        trainer.load()
        rows = read_metrics(out / METRICS_FILE)[:trainer.epoch]  # drop rows written after the checkpoint
    epoch_steps = trainer.steps_per_env * run.train.n_envs
    epochs, planned = plan_epochs(steps, epoch_steps)
    if planned != steps:
        print(rounding_note(steps, epoch_steps), file=sys.stderr)
    writer = _tensorboard(out)
    interrupted = False
    bar = tqdm(total=planned, initial=trainer.env_steps, unit="step",
               disable=quiet, dynamic_ncols=True, desc=f"{algo} on {task}")
    try:
        while trainer.epoch < epochs:
            row = trainer.run_epoch(bar)
            rows.append(row)
            write_metrics(out / METRICS_FILE, rows)
            trainer.save()
            if writer is not None:
                for key in METRICS[1:]:
                    writer.add_scalar(key, row[key], row["env_steps"])
                writer.flush()
            bar.set_postfix(sps=f"{row['steps_per_s']:.0f}", ret=f"{row['return_mean']:.2f}",
                            fails=row["cumulative_failures"], shield=row["interventions"])
    except KeyboardInterrupt:
        interrupted = True  # the partial epoch is discarded: the last checkpoint is the final one
        if not (out / CHECKPOINT).exists():
            trainer.save()
    finally:
        bar.close()
        if writer is not None:
            writer.close()
        trainer.close()
    last = rows[-1] if rows else {}
    return {"task": task, "algo": algo, "seed": seed, "requested_steps": steps, "planned_steps": planned,
            "epochs": trainer.epoch, "env_steps": trainer.env_steps,
            "cumulative_failures": trainer.cumulative_failures, "final_return": last.get("return_mean"),
            "interventions": sum(int(float(r["interventions"])) for r in rows), "buffer_size": last.get("buffer_size", 0),
            "out": str(out), "interrupted": interrupted}


def plan_epochs(steps: int, epoch_steps: int) -> tuple[int, int]:
    """Training runs whole epochs: (epochs covering ``steps`` env steps, the env steps they take)."""
    epochs = math.ceil(steps / epoch_steps)
    return epochs, epochs * epoch_steps


def rounding_note(steps: int, epoch_steps: int) -> str:
    """The one line ``safeplan train`` prints when --steps is not a whole number of epochs."""
    epochs, planned = plan_epochs(steps, epoch_steps)
    return (f"safeplan train: --steps {steps} rounds up to whole epochs of {epoch_steps} env steps: "
            f"{epochs} epoch{'s' if epochs != 1 else ''}, {planned} env steps")


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional at run time; metrics.csv always exists
        print("safeplan: tensorboard is not installed; writing metrics.csv only", file=sys.stderr)
        return None
    return SummaryWriter(str(out / "tensorboard"))
