"""K copies of a task stepped in lockstep: one physics step per executed action (no rclpy).

This is the whole behaviour of the sim node. Every published step record (safeplan_shield
wire layout) names its episode and step index; an executed action must answer the
latest record of its copy; the record then moves on, so a repeated answer is stale.
Stale and malformed actions are dropped and counted, so nothing invalid ever reaches the physics. When no valid action
arrives in time, the node calls ``apply_default``: the task's documented safe default
(``stop`` for navigation, the zero action for manipulation) is applied and counted.

Episode ids are unique across copies: copy k runs episodes k, k + K, k + 2K, ...
"""
from __future__ import annotations

import numpy as np

from safeplan_shield.wire import ActionRecord, StepRecord

from .registry import make_task


def episode_reset_seed(seed: int, episode: int) -> int:
    """The reset seed of episode ``episode`` in a sim run with ``seed`` (replay --verify uses it)."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def safe_default_action(env):
    """Navigation: 0 (stop). Continuous tasks: the zero action."""
    if hasattr(env.action_space, "n"):
        return 0
    return np.zeros(env.action_space.shape, dtype=np.float32)


class LockstepSim:
    def __init__(self, task: str, copies: int = 1, seed: int = 0, overrides: dict | None = None):
        if copies < 1:
            raise ValueError(f"copies must be >= 1, got {copies}")
        self.envs = [make_task(task, **(overrides or {})).unwrapped for _ in range(copies)]
        self.copies, self.seed = copies, seed
        self.current: list[StepRecord | None] = [None] * copies
        self.dropped = {"stale": 0, "malformed": 0}  # a repeated answer is stale: the record moved on
        self.defaults_applied = 0
        self._next_episode = list(range(copies))

    @property
    def action_dim(self) -> int:
        space = self.envs[0].action_space
        return 1 if hasattr(space, "n") else int(np.prod(space.shape))

    def reset(self) -> list[StepRecord]:
        """Start a new episode in every copy (seeded from (seed, episode id)); returns their first records."""
        return [self._start(k) for k in range(self.copies)]

    def _start(self, k: int) -> StepRecord:
        episode = self._next_episode[k]
        self._next_episode[k] += self.copies
        obs, info = self.envs[k].reset(seed=episode_reset_seed(self.seed, episode))
        return self._record(k, episode, 0, 0.0, info, obs, False, False)

    def _record(self, k, episode, step, reward, info, obs, terminated, truncated) -> StepRecord:
        record = StepRecord(episode, step, float(reward), float(info["cost"]), bool(terminated), bool(truncated),
                            np.asarray(info["feature"], dtype=np.float64), np.asarray(obs, dtype=np.float64))
        self.current[k] = record
        return record

    def copy_of(self, episode: int) -> int:
        return episode % self.copies

    def apply(self, action: ActionRecord) -> list[StepRecord] | None:
        """Step the copy this action answers; returns the new record(s), or None when dropped."""
        k = self.copy_of(action.episode)
        current = self.current[k]
        if current is None or (action.episode, action.step) != (current.episode, current.step) \
                or current.terminated or current.truncated:
            self.dropped["stale"] += 1
            return None
        env = self.envs[k]
        value = action.action
        if hasattr(env.action_space, "n"):
            if value.shape != (1,) or not float(value[0]).is_integer():
                self.dropped["malformed"] += 1
                return None
            value = int(value[0])
        try:
            return self._step(k, value)
        except ValueError:  # the task rejects it (out of the set, wrong shape, NaN/Inf) before any physics
            self.dropped["malformed"] += 1
            return None

    def apply_default(self, k: int) -> list[StepRecord]:
        """No valid action came in time: apply the safe default to copy k."""
        self.defaults_applied += 1
        return self._step(k, safe_default_action(self.envs[k]))

    def _step(self, k: int, value) -> list[StepRecord]:
        current = self.current[k]
        obs, reward, terminated, truncated, info = self.envs[k].step(value)
        records = [self._record(k, current.episode, current.step + 1, reward, info, obs, terminated, truncated)]
        if terminated or truncated:
            records.append(self._start(k))
        return records

    def close(self) -> None:
        for env in self.envs:
            env.close()
