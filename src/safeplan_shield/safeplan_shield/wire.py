"""Flat float64 layouts of the shield's topics (std_msgs/Float64MultiArray ``data``).

ROS 2 wheels from PyPI cannot build custom messages, so each record is a flat
vector with a fixed header. docs/interfaces.md documents the same layouts.

* step (one per environment step, describing s_t):
  ``[episode_id, step_index, reward, cost, terminated, truncated, b_t (feature_dim), obs ...]``
  where ``reward`` is r_{t-1}, the reward of the transition into s_t (0 at step 0).
* action (proposed or executed): ``[episode_id, step_index, a_t (action_dim)]``.
* recovery (fleet memory): ``[source_id, r_t, b_t (feature_dim), a_t (action_dim)]``, one
  tuple a shield just stored in D, shared with every other shield; r_t is the stored score
  (r_t + ... + r_{t+H-1} with ``ShieldConfig.rank_horizon`` H > 1).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

# Every safeplan data topic is reliable, volatile, keep last QUEUE_DEPTH (publishers and
# subscribers): a reliable writer overwrites unacknowledged samples beyond its depth, so a
# burst (K copies stepping at once) or a busy reader must fit in it.
QUEUE_DEPTH = 1000
STEP_HEADER = 6
ACTION_HEADER = 2
RECOVERY_HEADER = 2


class StepRecord(NamedTuple):
    episode: int
    step: int
    reward: float  # r_{t-1}
    cost: float  # c_t
    terminated: bool
    truncated: bool
    feature: np.ndarray  # (feature_dim,) b_t
    obs: np.ndarray  # (obs_dim,)


class ActionRecord(NamedTuple):
    episode: int
    step: int
    action: np.ndarray  # (action_dim,)


def _index(value: float, field: str) -> int:
    if not (np.isfinite(value) and float(value).is_integer() and value >= 0):
        raise ValueError(f"{field} must be a non-negative integer, got {value}")
    return int(value)


def pack_step(record: StepRecord) -> np.ndarray:
    header = [record.episode, record.step, record.reward, record.cost, float(record.terminated), float(record.truncated)]
    return np.concatenate([header, np.asarray(record.feature, float).ravel(), np.asarray(record.obs, float).ravel()])


def unpack_step(data, feature_dim: int) -> StepRecord:
    """(6 + feature_dim + obs_dim,) -> StepRecord; ValueError naming the field when malformed."""
    data = np.asarray(data, dtype=np.float64)
    if data.ndim != 1 or data.size < STEP_HEADER + feature_dim:
        raise ValueError(f"step must have shape ({STEP_HEADER + feature_dim}+,), got {data.shape}")
    return StepRecord(_index(data[0], "episode_id"), _index(data[1], "step_index"), float(data[2]), float(data[3]),
                      bool(data[4]), bool(data[5]), data[STEP_HEADER:STEP_HEADER + feature_dim],
                      data[STEP_HEADER + feature_dim:])


def pack_action(record: ActionRecord) -> np.ndarray:
    return np.concatenate([[record.episode, record.step], np.asarray(record.action, float).ravel()])


def unpack_action(data, action_dim: int) -> ActionRecord:
    """(2 + action_dim,) -> ActionRecord; ValueError when the length or the header is wrong."""
    data = np.asarray(data, dtype=np.float64)
    if data.shape != (ACTION_HEADER + action_dim,):
        raise ValueError(f"action must have shape ({ACTION_HEADER + action_dim},), got {data.shape}")
    return ActionRecord(_index(data[0], "episode_id"), _index(data[1], "step_index"), data[ACTION_HEADER:])


class RecoveryRecord(NamedTuple):
    source: int  # the sending shield's id, so it can skip its own tuples
    reward: float  # r_t (the stored score)
    feature: np.ndarray  # (feature_dim,) b_t
    action: np.ndarray  # (action_dim,) a_t


def pack_recovery(record: RecoveryRecord) -> np.ndarray:
    return np.concatenate([[record.source, record.reward], np.asarray(record.feature, float).ravel(),
                           np.asarray(record.action, float).ravel()])


def unpack_recovery(data, feature_dim: int, action_dim: int) -> RecoveryRecord:
    """(2 + feature_dim + action_dim,) -> RecoveryRecord; ValueError when the length or source is wrong."""
    data = np.asarray(data, dtype=np.float64)
    if data.shape != (RECOVERY_HEADER + feature_dim + action_dim,):
        raise ValueError(f"recovery must have shape ({RECOVERY_HEADER + feature_dim + action_dim},), got {data.shape}")
    return RecoveryRecord(_index(data[0], "source_id"), float(data[1]), data[2:2 + feature_dim], data[2 + feature_dim:])
