"""Recorded episodes (one MCAP file each, written by the recorder) as training arrays (no rclpy).

A file holds one copy's typed safeplan_interfaces messages (safeplan_sim.mcap_io): its
Step records s_0..s_T (step t+1 carries r_t and c_{t+1}), the executed Actions
a_0..a_{T-1}, and, when recorded, its Interventions and PolicyInfo (log-prob, V, V_c,
policy version). A step with no executed action got the sim's safe default, which is what
ran. Everything read is validated (mcap_io's decoders: finite, cost in [0, 1], known
reasons; here: one episode and copy per file, step indices increasing and contiguous,
the task's sizes) with a one-line ValueError naming the file; a file recorded in the old
Float64MultiArray layout raises OldLayoutError (a ValueError), so callers that skip bad
files skip it too.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from safeplan_sim.mcap_io import REASON_NAMES, read_episode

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

    @property
    def length(self) -> int:
        return int(self.rewards.shape[0])


def load_episode(path, feature_dim: int, default_action: np.ndarray, obs_dim: int | None = None) -> EpisodeRollout:
    """Parse one finished episode file; ValueError (one line, naming the file) when it is not one."""
    path = Path(path)
    default_action = np.atleast_1d(np.asarray(default_action, dtype=np.float64))
    _, messages = read_episode(path)
    steps, executed, versions, interventions, owner, last = {}, {}, {}, 0, None, -1
    for message in messages:
        value = message.data
        if owner is None:
            owner = (value.episode, value.copy)
        elif (value.episode, value.copy) != owner:
            raise ValueError(f"{path}: {message.topic} step {value.step} is for episode {value.episode} copy "
                             f"{value.copy}, the file's is episode {owner[0]} copy {owner[1]}")
        topic = message.topic.rsplit("/", 1)[-1]
        if topic == "step":
            if value.step <= last:
                raise ValueError(f"{path}: step records out of order (step {value.step} after {last})")
            if value.feature.size != feature_dim or (obs_dim is not None and value.obs.size != obs_dim):
                raise ValueError(f"{path}: step {value.step}: feature / observation have {value.feature.size} / "
                                 f"{value.obs.size} values, expected {feature_dim} / {obs_dim or 'any'}")
            last = value.step
            steps[value.step] = value
        elif topic == "executed_action":
            if value.action.size != default_action.size:
                raise ValueError(f"{path}: executed_action step {value.step}: {value.action.size} values, "
                                 f"expected {default_action.size}")
            executed.setdefault(value.step, value.action)
        elif topic == "policy_info":
            versions.setdefault(value.step, value.version)
        elif topic == "intervention":
            interventions += value.reason == REPLACED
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
    return EpisodeRollout(
        path, last.episode, np.array([r.obs for r in records[:-1]]).reshape(final, -1), actions,
        np.array([r.reward for r in records[1:]]), np.array([r.cost for r in records[1:]]), last.obs,
        last.terminated, last.truncated, bool(last.terminated and last.cost >= 1.0), int(interventions),
        sum(t not in executed for t in range(final)), np.array([versions.get(t, -1) for t in range(final)]))


def finished_episode_files(folders) -> list[Path]:
    """Every finished ``episode_*.mcap`` under the folders (the recorder renames on close)."""
    return sorted(p for folder in folders for p in Path(folder).glob("episode_*.mcap"))


def load_episodes(paths, feature_dim: int, default_action: np.ndarray, obs_dim: int | None = None,
                  warn=None) -> tuple[list[EpisodeRollout], list[Path]]:
    """(episodes, skipped files): a file that is not a valid episode (an old-layout recording included)
    is skipped with one ``warn(line)`` naming it, never an exception."""
    episodes, skipped = [], []
    for path in paths:
        try:
            episodes.append(load_episode(path, feature_dim, default_action, obs_dim))
        except ValueError as error:
            skipped.append(Path(path))
            if warn is not None:
                warn(f"skipped episode file: {str(error).splitlines()[0]}")
    return episodes, skipped
