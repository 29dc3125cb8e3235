"""Save and load a shield's safety buffer D (and its centres) in a versioned .npz file.

Writes are atomic: the data goes to a temporary file in the target folder, is
flushed to disk, and is renamed over the target, so a crash never leaves a
half-written buffer behind. A load validates everything before it touches the
shield, so a bad file leaves the in-memory buffer unchanged.

Version 2 adds the multi-step recovery plans (plan_horizon > 1, beyond the paper):
``plan_features`` (P, d) float32, ``plan_actions`` (P, H, action_dim) float64 (zero past
each plan's length), ``plan_lengths`` (P,) int64 in [1, H] and ``plan_returns`` (P,)
float64; meta ``plan_horizon`` is H. Plan clusters are not saved: they are refit on load.
Version 1 files (no plan arrays) are still read, as holding no plans.

Version 3 adds the failure memory F (failure_memory > 0, beyond the paper; failures.py):
``failure_features`` (F, d) float32 and ``failure_actions`` (F, action_dim) float64, oldest
first; meta ``failure_memory`` is the N the file was saved with (informative). Both arrays are
always written (empty when F is). They are validated as D's are: shapes, NaN/Inf, actions
inside the action space, and features outside the bounds dropped. Version 1 and 2 files are
read as holding no failures.
"""
from __future__ import annotations

import glob
import json
import os
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

from .actions import action_space_from_dict
from .buffer import features_in_bounds

FORMAT_NAME = "safeplan-safety-buffer"
FORMAT_VERSION = 3
READ_VERSIONS = (1, 2, 3)  # version 1: no plans; versions 1 and 2: no failure memory
PLAN_ARRAYS = ("plan_features", "plan_actions", "plan_lengths", "plan_returns")
FAILURE_ARRAYS = ("failure_features", "failure_actions")


class BufferFileError(ValueError):
    """A buffer file that cannot be used; the message is one line naming the file."""


STALE_TEMPORARY_S = 60.0  # a temporary this old belongs to a save that was killed, not one in flight


def remove_stale_temporaries(path, min_age_s: float = STALE_TEMPORARY_S) -> list[Path]:
    """Delete ``.<name>.*.tmp`` files beside ``path`` left by killed saves; returns what was removed."""
    path = Path(path)
    removed = []
    if not path.parent.is_dir():
        return removed
    now = time.time()
    for candidate in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        try:
            if now - candidate.stat().st_mtime >= min_age_s:
                candidate.unlink()
                removed.append(candidate)
        except FileNotFoundError:
            pass
    return removed


def save_shield(shield, path) -> Path:
    """Write ``shield``'s tuples (and centres, when clustered) to ``path`` atomically.
    Temporaries of earlier, killed saves are removed first."""
    path = Path(path)
    remove_stale_temporaries(path)
    stored = shield.buffer.view()
    clusters = shield._clusters
    centers = clusters.cluster_centers_ if clusters is not None and clusters.is_fitted else np.zeros((0, shield.feature_dim), np.float32)
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "feature_dim": shield.feature_dim,
            "action_space": shield.action_space.to_dict(), "cluster_rule": shield.config.cluster_rule,
            "rank_horizon": shield.config.rank_horizon,  # what the rewards field holds: H-step scores (informative)
            "plan_horizon": shield.plans.horizon, "failure_memory": shield.config.failure_memory,
            "clustered_rows": int(getattr(clusters, "n_seen_", 0)) if clusters is not None else shield._n_indexed}
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            np.savez(stream, meta=np.array(json.dumps(meta)), features=stored.features,
                     actions=stored.actions, rewards=stored.rewards, centers=centers,
                     **dict(zip(PLAN_ARRAYS, shield.plans.view())), **dict(zip(FAILURE_ARRAYS, shield.failures.view())))
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def read_buffer_file(path, feature_dim: int, action_space, feature_bounds: tuple[float, float] | None = None) -> dict:
    """Read and validate a buffer file; raise BufferFileError (one line, naming the file).

    With ``feature_bounds``, tuples whose features leave [low, high] (saved before the shield
    refused them, e.g. a poisoned fleet tuple) are dropped; ``dropped`` counts them and the
    saved centres are then not reused ("centers" comes back empty)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in ("meta", "features", "actions", "rewards", "centers")}
            plan_arrays = {name: data[name] for name in PLAN_ARRAYS if name in data.files}
            failure_arrays = {name: data[name] for name in FAILURE_ARRAYS if name in data.files}
        meta = json.loads(str(arrays["meta"]))
    except FileNotFoundError:
        raise BufferFileError(f"{path}: no such safety buffer file") from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as error:
        raise BufferFileError(f"{path}: not a readable safety buffer file ({type(error).__name__}: {error})".replace("\n", " ")) from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise BufferFileError(f"{path}: not a {FORMAT_NAME} file")
    if meta.get("version") not in READ_VERSIONS:
        raise BufferFileError(f"{path}: safety buffer format version {meta.get('version')!r}, this safeplan reads versions "
                              f"{', '.join(map(str, READ_VERSIONS))}")
    if meta.get("feature_dim") != feature_dim:
        raise BufferFileError(f"{path}: stores features of size {meta.get('feature_dim')}, the shield expects {feature_dim}")
    try:
        stored_space = action_space_from_dict(meta.get("action_space", {}))
    except (ValueError, KeyError, TypeError) as error:
        raise BufferFileError(f"{path}: bad action space ({error})") from None
    if stored_space != action_space:
        raise BufferFileError(f"{path}: stores actions of {stored_space.describe()}, the shield uses {action_space.describe()}")
    features, actions, rewards, centers = (arrays[k] for k in ("features", "actions", "rewards", "centers"))
    n = rewards.shape[0] if rewards.ndim == 1 else -1
    if (n < 0 or features.shape != (n, feature_dim) or actions.shape != (n, action_space.dim)
            or centers.ndim != 2 or centers.shape[1] != feature_dim):
        raise BufferFileError(f"{path}: inconsistent array shapes features {features.shape}, actions {actions.shape}, rewards {rewards.shape}, centers {centers.shape}")
    if not (np.all(np.isfinite(features)) and np.all(np.isfinite(actions)) and np.all(np.isfinite(rewards)) and np.all(np.isfinite(centers))):
        raise BufferFileError(f"{path}: contains NaN or Inf values")
    if n and isinstance(stored_space, type(action_space)) and hasattr(action_space, "n"):
        if not (np.all(actions == np.round(actions)) and actions.min() >= 0 and actions.max() < action_space.n):
            raise BufferFileError(f"{path}: stores actions outside {action_space.describe()}")
    if n and not all(map(action_space.contains, actions)):
        raise BufferFileError(f"{path}: stores actions outside {action_space.describe()}")
    dropped = 0
    if feature_bounds is not None and n:
        keep = features_in_bounds(features.astype(np.float32), feature_bounds)
        dropped = int(n - keep.sum())
        if dropped:
            features, actions, rewards = features[keep], actions[keep], rewards[keep]
            centers = np.zeros((0, feature_dim), np.float32)  # fitted with the dropped tuples: refit
    plans = _read_plans(path, meta, plan_arrays, feature_dim, action_space, feature_bounds)
    failures = _read_failures(path, meta, failure_arrays, feature_dim, action_space, feature_bounds)
    return {"meta": meta, "features": features, "actions": actions, "rewards": rewards, "centers": centers,
            "dropped": dropped, "plans": plans, "failures": failures}


def _read_failures(path: Path, meta: dict, arrays: dict, feature_dim: int, action_space, feature_bounds) -> dict:
    """The validated failure memory: features (F, d) float32, actions (F, action_dim) float64, and how
    many rows were dropped for features outside ``feature_bounds``. Versions 1 and 2 have none."""
    empty = {"features": np.zeros((0, feature_dim), np.float32), "actions": np.zeros((0, action_space.dim)), "dropped": 0}
    if meta.get("version") in (1, 2):
        return empty
    missing = [name for name in FAILURE_ARRAYS if name not in arrays]
    if missing:
        raise BufferFileError(f"{path}: bad failure section (missing {', '.join(missing)})")
    features, actions = (arrays[name] for name in FAILURE_ARRAYS)
    count = features.shape[0] if features.ndim == 2 else -1
    if count < 0 or features.shape != (count, feature_dim) or actions.shape != (count, action_space.dim):
        raise BufferFileError(f"{path}: inconsistent failure array shapes failure_features {features.shape}, "
                              f"failure_actions {actions.shape}")
    if not all(a.dtype.kind in "iuf" for a in (features, actions)):
        raise BufferFileError(f"{path}: failure arrays must hold real numbers, got {features.dtype} and {actions.dtype}")
    if not (np.all(np.isfinite(features)) and np.all(np.isfinite(actions))):
        raise BufferFileError(f"{path}: failure arrays contain NaN or Inf values")
    if count and hasattr(action_space, "n"):
        if not (np.all(actions == np.round(actions)) and actions.min() >= 0 and actions.max() < action_space.n):
            raise BufferFileError(f"{path}: stores failure actions outside {action_space.describe()}")
    if count and not all(map(action_space.contains, actions)):
        raise BufferFileError(f"{path}: stores failure actions outside {action_space.describe()}")
    features, actions, dropped = features.astype(np.float32), actions.astype(np.float64), 0
    if feature_bounds is not None and count:
        keep = features_in_bounds(features, feature_bounds)
        dropped = int(count - keep.sum())
        features, actions = features[keep], actions[keep]
    return {"features": features, "actions": actions, "dropped": dropped}


def _read_plans(path: Path, meta: dict, arrays: dict, feature_dim: int, action_space, feature_bounds) -> dict:
    """The validated plan section: features, actions (P, H, action_dim), lengths, returns, horizon H.

    Version 1 files have none (P = 0, H = 1). Plans whose start feature leaves ``feature_bounds``
    are dropped (``dropped`` counts them). A bad section raises BufferFileError (one line)."""
    if meta.get("version") == 1:
        return {"features": np.zeros((0, feature_dim), np.float32), "actions": np.zeros((0, 1, action_space.dim)),
                "lengths": np.zeros(0, np.int64), "returns": np.zeros(0), "horizon": 1, "dropped": 0}
    missing = [name for name in PLAN_ARRAYS if name not in arrays]
    horizon = meta.get("plan_horizon")
    if missing or not isinstance(horizon, int) or isinstance(horizon, bool) or horizon < 1:
        raise BufferFileError(f"{path}: bad plan section (missing {', '.join(missing) or 'nothing'}, plan_horizon {horizon!r})")
    features, actions, lengths, returns = (arrays[name] for name in PLAN_ARRAYS)
    p = returns.shape[0] if returns.ndim == 1 else -1
    if (p < 0 or features.shape != (p, feature_dim) or actions.shape != (p, horizon, action_space.dim)
            or lengths.shape != (p,)):
        raise BufferFileError(f"{path}: inconsistent plan array shapes plan_features {features.shape}, plan_actions "
                              f"{actions.shape}, plan_lengths {lengths.shape}, plan_returns {returns.shape} (plan_horizon {horizon})")
    if not all(np.issubdtype(a.dtype, np.number) for a in (features, actions, lengths, returns)):
        raise BufferFileError(f"{path}: plan arrays must be numeric")
    if not (np.all(np.isfinite(features)) and np.all(np.isfinite(actions)) and np.all(np.isfinite(returns))):
        raise BufferFileError(f"{path}: plan arrays contain NaN or Inf values")
    if p and not (np.all(lengths == np.round(lengths)) and lengths.min() >= 1 and lengths.max() <= horizon):
        raise BufferFileError(f"{path}: plan lengths outside [1, {horizon}]")
    lengths = lengths.astype(np.int64)
    used = np.arange(horizon)[None, :] < lengths[:, None]  # (P, H): the steps each plan has
    if p and hasattr(action_space, "n"):
        steps = actions[used]
        if not (np.all(steps == np.round(steps)) and steps.min() >= 0 and steps.max() < action_space.n):
            raise BufferFileError(f"{path}: stores plan actions outside {action_space.describe()}")
    if p and not all(map(action_space.contains, actions[used])):
        raise BufferFileError(f"{path}: stores plan actions outside {action_space.describe()}")
    actions = np.where(used[:, :, None], actions, 0.0).astype(np.float64)
    dropped = 0
    if feature_bounds is not None and p:
        keep = features_in_bounds(features.astype(np.float32), feature_bounds)
        dropped = int(p - keep.sum())
        features, actions, lengths, returns = features[keep], actions[keep], lengths[keep], returns[keep]
    return {"features": features.astype(np.float32), "actions": actions, "lengths": lengths,
            "returns": returns.astype(np.float64), "horizon": horizon, "dropped": dropped}
