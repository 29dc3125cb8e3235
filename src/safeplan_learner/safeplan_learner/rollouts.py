"""Recorded episodes (one MCAP file each, written by the recorder) as training arrays (no rclpy).

A file holds the episode's step records s_0..s_T (safeplan_shield wire layout: step t+1
carries r_t and c_{t+1}), the executed actions a_0..a_{T-1}, and, when recorded, the
intervention records and policy_info ([episode, step, log-prob, V, V_c, version]).
A step with no executed action got the sim's safe default, which is what ran.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from safeplan_shield.wire import unpack_step
from safeplan_sim.mcap_io import read_episode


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


def load_episode(path, feature_dim: int, default_action: np.ndarray) -> EpisodeRollout:
    """Parse one finished episode file; ValueError naming the file when it is not one."""
    path = Path(path)
    _, messages = read_episode(path)
    steps, executed, versions, interventions = {}, {}, {}, 0
    for message in messages:
        topic = message.topic.rsplit("/", 1)[-1]
        if topic == "step":
            record = unpack_step(message.data.data, feature_dim)
            steps.setdefault(record.step, record)
        elif topic == "executed_action" and len(message.data.data) >= 2:
            executed.setdefault(int(message.data.data[1]), np.asarray(message.data.data[2:], dtype=np.float64))
        elif topic == "policy_info" and len(message.data.data) >= 6:
            versions.setdefault(int(message.data.data[1]), int(message.data.data[5]))
        elif topic == "intervention":
            interventions += json.loads(message.data.data).get("reason") == "replaced"
    if not steps:
        raise ValueError(f"{path}: no step records")
    final = max(steps)
    if sorted(steps) != list(range(final + 1)):
        raise ValueError(f"{path}: step records are not contiguous from 0 (missing {sorted(set(range(final + 1)) - set(steps))[:5]})")
    last = steps[final]
    if not (last.terminated or last.truncated):
        raise ValueError(f"{path}: the episode has no final step (recording stopped mid-episode)")
    records = [steps[t] for t in range(final + 1)]
    actions = np.array([executed.get(t, default_action) for t in range(final)], dtype=np.float64).reshape(final, -1)
    return EpisodeRollout(
        path, last.episode, np.array([r.obs for r in records[:-1]]).reshape(final, -1), actions,
        np.array([r.reward for r in records[1:]]), np.array([r.cost for r in records[1:]]), last.obs,
        last.terminated, last.truncated, bool(last.terminated and last.cost >= 1.0), int(interventions),
        sum(t not in executed for t in range(final)), np.array([versions.get(t, -1) for t in range(final)]))


def finished_episode_files(folders) -> list[Path]:
    """Every finished ``episode_*.mcap`` under the folders (the recorder renames on close)."""
    return sorted(p for folder in folders for p in Path(folder).glob("episode_*.mcap"))
