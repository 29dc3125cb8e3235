"""Run a grid of training runs in parallel, resumably (no rclpy).

A run's folder holds the trainer's files (checkpoint.pt, metrics.csv, ...) and, once it is
finished and evaluated, ``result.json`` (written atomically). A run with a valid
result.json is never retrained; one whose evaluation came from an older
``evaluate.EVALUATION_VERSION`` is evaluated again from its checkpoint (``reevaluate``), so one
report never mixes two evaluations; one with only a checkpoint resumes from it; a result.json or
metrics.csv that does not parse is reported by name and the run is redone from scratch.

Backends: a local process pool (default, one worker per core) or Ray (``--backend ray
--address ADDR``; ray is an optional extra, not in the default install).
"""
from __future__ import annotations

import csv
import json
import multiprocessing
import os
import shutil
import sys
import time
from pathlib import Path

from .grids import RunSpec

RESULT = "result.json"
BACKENDS = ("local", "ray")


def check_run(folder: Path) -> tuple[str, str | None]:
    """('done' | 'reevaluate' | 'resume' | 'new' | 'corrupt', reason) for one run folder."""
    from ..learning.trainer import CHECKPOINT, METRICS_FILE, read_metrics  # here: torch only loads in workers
    from .evaluate import EVALUATION_VERSION
    result, metrics = folder / RESULT, folder / METRICS_FILE
    if result.exists():
        try:
            data = json.loads(result.read_text())
            if not {"train", "eval", "spec"} <= set(data):
                raise ValueError("missing train/eval/spec")
            steps = int(data["train"]["env_steps"])
        except (ValueError, KeyError, TypeError, OSError) as error:
            return "corrupt", f"{result}: {error}".splitlines()[0]
        try:
            rows = read_metrics(metrics)
            last = int(rows[-1]["env_steps"]) if rows else None
        except (ValueError, KeyError, TypeError, OSError, csv.Error) as error:
            return "corrupt", f"{metrics}: unreadable ({type(error).__name__}: {error})".splitlines()[0]
        if last != steps:
            return "corrupt", f"{metrics}: partial (last row at {last} env steps, result.json says {steps})"
        version = data.get("eval_version", 1)
        if version != EVALUATION_VERSION and (folder / CHECKPOINT).exists():
            return "reevaluate", f"{result}: evaluated by evaluation version {version}, now {EVALUATION_VERSION}"
        return "done", None
    if (folder / CHECKPOINT).exists():
        return "resume", None
    return "new", None


def run_one(spec: RunSpec, folder: str) -> dict:
    """Train (resuming when a checkpoint exists), evaluate, write result.json; returns it."""
    import torch
    torch.set_num_threads(1)
    from ..learning.trainer import CHECKPOINT
    from ..commands.train import train
    from .evaluate import evaluate
    from .evaluate import EVALUATION_VERSION
    folder = Path(folder)
    state, _ = check_run(folder)
    if state == "done":
        return json.loads((folder / RESULT).read_text())
    started = time.perf_counter()
    if state == "reevaluate":  # trained already: only the evaluation is redone
        previous = json.loads((folder / RESULT).read_text())
        summary, seconds = previous["train"], previous.get("seconds", 0.0)
    else:
        summary, seconds = train(spec.task, spec.algo, spec.steps, spec.seed, folder, resume=state == "resume",
                                 overrides=dict(spec.overrides), quiet=True), 0.0
        if summary["interrupted"]:  # Ctrl-C reached the worker: keep the checkpoint, write no result
            raise KeyboardInterrupt
    evaluation = evaluate(folder / CHECKPOINT, spec.eval_episodes, shield=True, seed=spec.seed)
    result = {"spec": {"task": spec.task, "algo": spec.algo, "seed": spec.seed, "steps": spec.steps,
                       "eval_episodes": spec.eval_episodes, "overrides": spec.overrides},
              "train": summary, "eval": evaluation, "eval_version": EVALUATION_VERSION,
              "seconds": round(seconds + time.perf_counter() - started, 1)}
    temporary = folder / f".{RESULT}.tmp"
    temporary.write_text(json.dumps(result, indent=1))
    os.replace(temporary, folder / RESULT)
    return result


def _run_job(job):
    spec, folder = job
    try:
        return spec.key, run_one(spec, folder), None
    except Exception as error:  # one failed run must not take the grid down; it is reported
        return spec.key, None, f"{type(error).__name__}: {error}".splitlines()[0]


def run_grid(runs: list[RunSpec], root, workers: int | None = None, backend: str = "local", address: str | None = None,
             quiet: bool = False) -> dict:
    """Run every spec not yet done under ``root/runs``; one progress bar (runs, with ETA). Returns counts."""
    from tqdm import tqdm
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    root = Path(root)
    todo, skipped, corrupt, reevaluated = [], 0, [], []
    for spec in runs:
        folder = root / "runs" / spec.key
        state, reason = check_run(folder)
        if state == "done":
            skipped += 1
            continue
        if state == "corrupt":
            corrupt.append(reason)
            print(f"safeplan experiment: {reason}; rerunning it", file=sys.stderr)
            shutil.rmtree(folder)
        if state == "reevaluate":
            reevaluated.append(spec.key)
        todo.append((spec, str(folder)))
    if reevaluated:
        print(f"safeplan experiment: {len(reevaluated)} finished runs were evaluated by an older evaluation; "
              "evaluating them again (not retraining)", file=sys.stderr)
    total_steps = sum(spec.steps for spec, _ in todo)
    bar = tqdm(total=total_steps, unit="step", unit_scale=True, disable=quiet, dynamic_ncols=True,
               desc=f"{len(todo)} runs ({skipped} already done)")
    failed = []

    def finished(key, result, error):
        spec = next(s for s, _ in todo if s.key == key)
        bar.update(spec.steps)
        if error:
            failed.append(f"{key}: {error}")
            print(f"safeplan experiment: run {key} failed: {error}", file=sys.stderr)

    try:
        if backend == "ray":
            _run_ray(todo, address, finished)
        elif todo and min(workers or os.cpu_count() or 1, len(todo)) == 1:
            _run_here(todo, finished)
        elif todo:
            workers = workers or os.cpu_count() or 1
            pool = multiprocessing.get_context("spawn").Pool(min(workers, len(todo)))
            try:
                for key, result, error in pool.imap_unordered(_run_job, todo):
                    finished(key, result, error)
                pool.close()  # let workers exit on their own, so their semaphores are released
            except BaseException:
                pool.terminate()
                raise
            finally:
                pool.join()
    finally:
        bar.close()
    return {"ran": len(todo) - len(failed), "skipped": skipped, "corrupt_rerun": corrupt, "reevaluated": reevaluated,
            "failed": failed}


def _run_here(todo, finished) -> None:
    """One worker: the runs in this process, one after another (a spawned worker would import torch
    and the tasks again first, ~4 s); torch's thread count is restored afterwards."""
    import torch
    threads = torch.get_num_threads()
    try:
        for job in todo:
            finished(*_run_job(job))
    finally:
        torch.set_num_threads(threads)


LOOPBACK = ("127.", "localhost", "[::1]", "::1")


def _run_ray(todo, address, finished) -> None:
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"  # before ray is imported: it never phones home
    if not address or address.startswith(LOOPBACK):
        # Ray rewrites 127.0.0.1 to this host's outward IP, found by a socket towards a public DNS
        # server; with "clusters" off it keeps loopback. Only an explicit remote --address leaves it on.
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray needs ray, an optional extra: pip install -r requirements-ray.txt") from None
    if address:
        try:
            ray.init(address=address, log_to_driver=False)
        except Exception as error:  # ConnectionError, ValueError, ... from ray: one line, no traceback
            raise ValueError(f"--address {address}: cannot join that Ray cluster ({type(error).__name__}: {error})"
                             .splitlines()[0]) from None
    else:  # a local instance that listens on loopback only
        ray.init(address="local", include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    try:
        remote = ray.remote(num_cpus=1)(_run_job)
        pending = [remote.remote(job) for job in todo]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            finished(*ray.get(done[0]))
    finally:
        ray.shutdown()
