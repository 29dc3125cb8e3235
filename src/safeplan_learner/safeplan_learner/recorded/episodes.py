"""Recorded episodes (one MCAP file each, written by the recorder) as training arrays (no rclpy).

A file holds one copy's typed safeplan_interfaces messages (safeplan_sim.mcap_io): its
Step records s_0..s_T (step t+1 carries r_t and c_{t+1}), the executed Actions
a_0..a_{T-1}, and, when recorded, the policy's proposed Actions, its Interventions and
PolicyInfo (log-prob, V, V_c, policy version). A step with no executed action got the sim's safe default, which is what
ran. Everything read is validated (mcap_io's decoders: finite, cost in [0, 1], known
reasons; here: one episode and copy per file, step indices increasing and contiguous,
the task's sizes, the run's episode scheme, actions inside the action space, magnitudes up
to MAX_MAGNITUDE) with a one-line ValueError naming the file; a file recorded in the old
Float64MultiArray layout raises OldLayoutError (a ValueError), so callers that skip bad
files skip it too. Every CRC of the file, its footer and its layout (schema texts, exactly the
episode topics) are checked first (mcap_io.read_file), so a damaged or foreign file is refused
whole, never read as different data or in part.

Incomplete recordings are never trained on: a file the recorder closed without its final
step (``episode_*.incomplete.mcap``, custom_data ``incomplete``: idle timeout) or a killed
recording (no MCAP end; ``.mcap.tmp`` while the recorder runs, renamed
``episode_*.incomplete.mcap`` at its next start) is skipped with a one-line warning naming
it; ``safeplan replay`` still reads what it holds. ``load_episodes`` never raises for a
file: whatever goes wrong with one (unreadable, corrupt, invalid) is one warning line.

Each episode is ingested once, by content, whatever its file name or folder: an episode's
key is the SHA-256 of its step records (every field, in step order: the trajectory, with the
sim's stamps; not their CDR bytes, whose padding rclpy leaves uninitialised), and ``load_episodes`` with an ``EpisodeIndex`` skips a file whose key was
read before (one warning naming both files, counted in ``duplicates``): a copy under another
name, in a second folder, or re-recorded from a replay.
"""
from __future__ import annotations

import hashlib
import struct
from pathlib import Path
from typing import NamedTuple

import numpy as np

from safeplan_sim.mcap_io import INCOMPLETE, REASON_NAMES, decode_message, read_file
from safeplan_sim.record_checks import MAX_MAGNITUDE  # the recorder refuses the same on arrival

REPLACED = REASON_NAMES.index("replaced")


class EpisodeRollout(NamedTuple):
    path: Path
    episode: int
    obs: np.ndarray  # (T, obs_dim) s_0 .. s_{T-1}
    actions: np.ndarray  # (T, action_dim) the executed a_t
    rewards: np.ndarray  # (T,) r_t
    costs: np.ndarray  # (T,) c_{t+1}, the cost of the state each action led to
    final_obs: np.ndarray  # (obs_dim,) s_T
    terminated: bool
    truncated: bool
    failure: bool  # terminated with cost 1 (docs/tasks.md)
    interventions: int  # shield replacements in this episode
    defaults: int  # steps that ran the sim's safe default (no executed action recorded)
    versions: np.ndarray  # (T,) policy version that proposed a_t, -1 when unknown
    proposed: np.ndarray  # (T, action_dim) the policy's a_t (proposed_action); the executed one where none was recorded
    replaced: np.ndarray  # (T,) bool: the shield replaced a_t (an Intervention with reason REPLACED)
    digest: str = ""  # SHA-256 (hex) of the step records in step order (content_digest): the episode's key

    @property
    def length(self) -> int:
        return int(self.rewards.shape[0])


def _check_action(path: Path, topic: str, step: int, action: np.ndarray, size: int, action_space) -> None:
    if action.size != size:
        raise ValueError(f"{path}: {topic} step {step}: {action.size} values, expected {size}")
    if action_space is None:
        return
    n = getattr(action_space, "n", None)
    if n is not None:
        if not (action.size == 1 and float(action[0]).is_integer() and 0 <= action[0] < int(n)):
            raise ValueError(f"{path}: {topic} step {step}: {action.tolist()} is not one of the {int(n)} "
                             "discrete actions")
    elif np.max(np.abs(action), initial=0.0) > MAX_MAGNITUDE:
        raise ValueError(f"{path}: {topic} step {step}: magnitude above {MAX_MAGNITUDE:g}")


def load_episode(path, feature_dim: int, default_action: np.ndarray, obs_dim: int | None = None,
                 action_space=None) -> EpisodeRollout:
    """Parse one complete episode file; ValueError (one line, naming the file) when it is not one.
    ``action_space`` (the task's): executed or proposed actions outside it are refused (discrete: an integer index)."""
    path = Path(path)
    default_action = np.atleast_1d(np.asarray(default_action, dtype=np.float64))
    file = read_file(path)  # every CRC, the footer and the layout checked; then every message decoded
    messages = [(decode_message(file.path, raw), raw.topic) for raw in file.messages]
    custom = file.metadata.get("custom_data") or {}
    if custom.get(INCOMPLETE):
        raise ValueError(f"{path}: incomplete recording ({custom[INCOMPLETE]}); not trained on")
    copies = int(custom["copies"]) if str(custom.get("copies", "")).isdigit() else 0
    steps, executed, proposed, versions, reasons, owner, last = {}, {}, {}, {}, {}, None, -1
    for value, message_topic in messages:
        if owner is None:
            owner = (value.episode, value.copy)
            for key in ("episode", "copy"):
                if str(custom.get(key, "")).isdigit() and int(custom[key]) != getattr(value, key):
                    raise ValueError(f"{path}: {message_topic} is for {key} {getattr(value, key)}, the file's "
                                     f"metadata says {custom[key]}")
            if copies and (value.copy >= copies or value.episode % copies != value.copy):
                raise ValueError(f"{path}: episode {value.episode} of copy {value.copy} does not fit the run's "
                                 f"{copies} copies (copy k runs episodes k, k+K, ...)")
        elif (value.episode, value.copy) != owner:
            raise ValueError(f"{path}: {message_topic} step {value.step} is for episode {value.episode} copy "
                             f"{value.copy}, the file's is episode {owner[0]} copy {owner[1]}")
        topic = message_topic.rsplit("/", 1)[-1]
        if topic == "step":
            if value.step <= last:
                raise ValueError(f"{path}: step records out of order (step {value.step} after {last})")
            if value.feature.size != feature_dim or (obs_dim is not None and value.obs.size != obs_dim):
                raise ValueError(f"{path}: step {value.step}: feature / observation have {value.feature.size} / "
                                 f"{value.obs.size} values, expected {feature_dim} / {obs_dim or 'any'}")
            if abs(value.reward) > MAX_MAGNITUDE or np.max(np.abs(value.obs), initial=0.0) > MAX_MAGNITUDE:
                raise ValueError(f"{path}: step {value.step}: reward or observation magnitude above {MAX_MAGNITUDE:g}")
            last = value.step
            steps[value.step] = value
        elif topic in ("executed_action", "proposed_action"):
            _check_action(path, topic, value.step, value.action, default_action.size, action_space)
            (executed if topic == "executed_action" else proposed).setdefault(value.step, value.action)
        elif topic == "policy_info":
            versions.setdefault(value.step, value.version)
        elif topic == "intervention":
            reasons.setdefault(value.step, value.reason)  # the first decision per step, as failure_accounting reads
    if not steps:
        raise ValueError(f"{path}: no step records")
    final = max(steps)
    if sorted(steps) != list(range(final + 1)):
        missing = sorted(set(range(final + 1)) - set(steps))
        raise ValueError(f"{path}: step records are not contiguous from 0 (missing {len(missing)}: "
                         f"{missing[:5]}{' ...' if len(missing) > 5 else ''})")
    last = steps[final]
    if not (last.terminated or last.truncated):
        raise ValueError(f"{path}: the episode has no final step (recording stopped mid-episode)")
    if any(steps[t].terminated or steps[t].truncated for t in range(final)):
        raise ValueError(f"{path}: a step before the last is marked final")
    records = [steps[t] for t in range(final + 1)]
    if len({r.obs.size for r in records}) != 1:
        raise ValueError(f"{path}: observations change size within the episode")
    actions = np.array([executed.get(t, default_action) for t in range(final)], dtype=np.float64).reshape(final, -1)
    proposals = np.array([proposed.get(t, actions[t]) for t in range(final)], dtype=np.float64).reshape(final, -1)
    replaced_steps = np.array([reasons.get(t) == REPLACED for t in range(final)], dtype=bool)
    return EpisodeRollout(
        path, last.episode, np.array([r.obs for r in records[:-1]]).reshape(final, -1), actions,
        np.array([r.reward for r in records[1:]]), np.array([r.cost for r in records[1:]]), last.obs,
        last.terminated, last.truncated, last.failed, int(replaced_steps.sum()),
        sum(t not in executed for t in range(final)), np.array([versions.get(t, -1) for t in range(final)]),
        proposals, replaced_steps, content_digest(records))


_STEP_FIELDS = struct.Struct("<IQIddBBqII")


def content_digest(steps) -> str:
    """SHA-256 (hex) of an episode's step records (mcap_io.StepRecord, in step order): every field, the
    arrays with their lengths."""
    digest = hashlib.sha256()
    for s in steps:
        digest.update(_STEP_FIELDS.pack(s.copy, s.episode, s.step, s.reward, s.cost, s.terminated, s.truncated,
                                        s.stamp_ns, s.feature.size, s.obs.size))
        digest.update(np.ascontiguousarray(s.feature, "<f8").tobytes())
        digest.update(np.ascontiguousarray(s.obs, "<f8").tobytes())
    return digest.hexdigest()


class EpisodeIndex:
    """The episodes ingested so far, by content: ``first[digest]`` is the file each was read from;
    ``duplicates`` counts the files skipped as the same episode again."""

    def __init__(self):
        self.first: dict[str, Path] = {}
        self.duplicates = 0


def finished_episode_files(folders) -> list[Path]:
    """Every finished ``episode_*.mcap`` under the folders (the recorder renames on close; the
    ``episode_*_incomplete.mcap`` ones are listed too, so each is skipped with its warning)."""
    return sorted(p for folder in folders for p in Path(folder).glob("episode_*.mcap"))


def load_episodes(paths, feature_dim: int, default_action: np.ndarray, obs_dim: int | None = None,
                  warn=None, action_space=None, index: EpisodeIndex | None = None) -> tuple[list[EpisodeRollout], list[Path]]:
    """(episodes, skipped files): a file that is not a valid complete episode (corrupt, truncated,
    incomplete, an old-layout recording, unreadable) is skipped with one ``warn(line)`` naming it,
    never an exception; so is one holding an episode already ingested (``index``, kept across calls by
    the caller; without one, duplicates within these paths)."""
    episodes, skipped = [], []
    index = index if index is not None else EpisodeIndex()
    for path in paths:
        try:
            episode = load_episode(path, feature_dim, default_action, obs_dim, action_space)
            first = index.first.get(episode.digest)
            if first is not None:
                index.duplicates += 1
                raise ValueError(f"{path}: the same episode as {first} (step records' SHA-256 {episode.digest[:16]}), "
                                 "already ingested")
            index.first[episode.digest] = episode.path
            episodes.append(episode)
        except Exception as error:  # noqa: BLE001 - no file may stop the learner
            skipped.append(Path(path))
            line = str(error).strip().splitlines()[0] if str(error).strip() else ""
            if not isinstance(error, ValueError):
                line = f"{type(error).__name__}: {line}" if line else type(error).__name__
            if not line.startswith(str(path)):
                line = f"{path}: {line}"
            if warn is not None:
                warn(f"skipped episode file: {line}")
    return episodes, skipped
