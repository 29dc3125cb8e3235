"""Parallel runs finish quietly: no "resource_tracker: ... leaked semaphore objects" at exit.

A quiet ``train`` still builds a (disabled) tqdm bar, and tqdm's write lock is a
multiprocessing RLock: a named POSIX semaphore, registered with the resource tracker of
the process tree. A worker that exits on its own unlinks it; one killed by
``Pool.terminate()`` (what ``with Pool(...)`` does on exit) leaves it to the tracker, which
warns when the parent exits.
"""
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_throughput_bench_exits_without_leaked_semaphores():
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONWARNINGS="default")
    result = subprocess.run([sys.executable, str(REPO / "bench" / "throughput_bench.py"), "--epochs", "1",
                             "--n-envs", "1", "--steps-per-env", "250"],
                            capture_output=True, text=True, timeout=240, env=env, cwd=REPO)
    assert result.returncode == 0, result.stderr[-2000:]
    assert '"shield_overhead"' in result.stdout.splitlines()[-1]
    assert "leaked" not in result.stderr, result.stderr[-2000:]
