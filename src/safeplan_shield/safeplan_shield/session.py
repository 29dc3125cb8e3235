"""Pairs a stream of step records with proposed actions and drives the shield (Algorithm 1).

This is the whole behaviour of the shield node, without rclpy: the node only turns
messages into StepRecord / ActionRecord and publishes what this returns.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .shield import SafetyShield, ShieldDecision
from .wire import ActionRecord, StepRecord


class Executed(NamedTuple):
    episode: int
    step: int
    action_row: np.ndarray  # (action_dim,) the executed action as a flat row
    decision: ShieldDecision
    proposed: np.ndarray  # (action_dim,) the action the policy proposed


class ShieldSession:
    """One stream of steps. Counts every dropped input by reason in ``dropped``."""

    def __init__(self, shield: SafetyShield):
        self.shield = shield
        self.current: StepRecord | None = None  # s_t awaiting its action
        self.executed: Executed | None = None  # a_t executed for ``current``
        self.episodes_finished = 0
        self.dropped = {"stale": 0, "duplicate": 0, "malformed": 0}
        self.early: dict[tuple[int, int], ActionRecord] = {}  # actions that overtook their step record

    MAX_EARLY = 16

    def on_step(self, step: StepRecord) -> bool:
        """Take s_{t+1}: store a recovery (lines 12-13), rebuild at episode end (line 17).

        Returns True when this step ended an episode.
        """
        previous, executed = self.current, self.executed
        if previous is not None and executed is not None and step.episode == previous.episode and step.step == previous.step + 1:
            self.shield.record(previous.feature, executed.action_row, step.reward, previous.cost, step.cost)
        elif previous is not None and step.episode != previous.episode and not (previous.terminated or previous.truncated):
            self._finish_episode()  # the old episode was cut off without a final step
        self.current, self.executed = step, None
        if step.terminated or step.truncated:
            self._finish_episode()
            return True
        return False

    def on_action(self, record: ActionRecord) -> Executed | None:
        """Filter a_t for the current step (lines 8-10). Returns None when the action is dropped or held.

        An action for a step not seen yet (it overtook its step record on the way) is held
        and answered by ``take_early_action`` once that step arrives; at most MAX_EARLY are
        held, the oldest counting as stale when more come.
        """
        current = self.current
        if current is None or (record.episode, record.step) > (current.episode, current.step):
            self.early[(record.episode, record.step)] = record
            while len(self.early) > self.MAX_EARLY:
                self.early.pop(min(self.early))
                self.dropped["stale"] += 1
            return None
        if (record.episode, record.step) != (current.episode, current.step) or current.terminated or current.truncated:
            self.dropped["stale"] += 1
            return None
        if self.executed is not None:
            self.dropped["duplicate"] += 1
            return None
        try:
            decision = self.shield.decide(record.action, current.feature, current.cost)
        except ValueError:
            self.dropped["malformed"] += 1
            return None
        row = np.atleast_1d(np.asarray(decision.action, dtype=np.float64))
        self.executed = Executed(record.episode, record.step, row, decision, np.asarray(record.action, dtype=np.float64))
        return self.executed

    def take_early_action(self) -> Executed | None:
        """After ``on_step``: answer a held action for the new current step, if one came early."""
        current = self.current
        for key in [k for k in self.early if k < (current.episode, current.step)]:
            del self.early[key]
            self.dropped["stale"] += 1
        record = self.early.pop((current.episode, current.step), None)
        return None if record is None else self.on_action(record)

    def _finish_episode(self) -> None:
        self.shield.end_episode()
        self.episodes_finished += 1
