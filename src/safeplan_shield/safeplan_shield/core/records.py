"""The step and action records every path shares (no rclpy, no message types): the live topics
(messaging/messages.py, messaging/cdr.py), the shield session, the sim, and the episode files
(safeplan_sim.mcap_io)."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


FAILURE_COST = 1.0  # c_t at or above it on a terminated step: the episode failed (docs/tasks.md)


class StepRecord(NamedTuple):
    """One copy's s_t (Algorithm 1): what the sim publishes and what an episode file stores."""

    episode: int
    step: int
    reward: float  # r_{t-1}
    cost: float  # c_t
    terminated: bool
    truncated: bool
    feature: np.ndarray  # (feature_dim,) b_t
    obs: np.ndarray  # (obs_dim,)
    copy: int = 0
    stamp_ns: int = 0  # when the sim produced s_t (the Step header's stamp; 0 when unknown)

    @property
    def failed(self) -> bool:
        """The episode ended in a failure here: terminated with c_t >= FAILURE_COST."""
        return bool(self.terminated and self.cost >= FAILURE_COST)


class ActionRecord(NamedTuple):
    """One copy's answer to its s_t: a proposed or executed a_t (an ActionBatch entry)."""

    episode: int
    step: int
    action: np.ndarray  # (action_dim,)
    copy: int = 0
