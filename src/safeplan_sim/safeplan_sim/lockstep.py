"""K copies of a task stepped in lockstep: one vectorised step per executed ActionBatch (no rclpy).

This is the whole behaviour of the sim node. Every published batch holds one step record
per copy, in copy order (``records[k].copy == k``), each naming its episode and step
index. An executed action batch is applied only when it is a complete, valid answer to the
current batch: K entries in copy order, entry k answering copy k's current (episode, step)
with an action the task accepts. Otherwise the whole batch is dropped and counted by cause
in ``dropped`` (nothing reaches the physics):

* ``malformed``: not K entries in copy order, or an entry's action is the wrong size,
  non-integer / outside the set (discrete) or non-finite;
* ``duplicate``: the batch answers the previous step batch again (it was applied already);
* ``stale``: any other mismatch of (episode, step) with the current batch.

When no valid batch arrives in time, the node calls ``apply_default``: the task's documented
safe default (``stop`` for navigation, the zero action for manipulation) is applied to
every copy and counted.

Episode ends: a copy whose record is final (terminated or truncated) takes no action; its
entry of the answer is required (so the batch is complete) but not applied, and that copy
resets inside the same vectorised step: its entry of the next batch is the new episode's
step 0, while the other copies take their step. So every final record is published (the
recorder and the learner need it) and each batch still holds exactly K entries.

Episode ids are unique across copies: copy k runs episodes k, k + K, k + 2K, ...

The copies that take an action are stepped together by vector.VectorTask (navigation: one
batched observation for all of them, as the in-process trainer steps its copies), so every
record equals that copy's own env.step result exactly.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from safeplan_shield.messaging.messages import ActionRecord, StepRecord

from .registry import make_task
from .vector import VectorTask

DROP_CAUSES = ("malformed", "stale", "duplicate")


def episode_reset_seed(seed: int, episode: int) -> int:
    """The reset seed of episode ``episode`` in a sim run with ``seed`` (replay --verify uses it)."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def safe_default_action(env):
    """Navigation: 0 (stop). Continuous tasks: the zero action."""
    if hasattr(env.action_space, "n"):
        return 0
    return np.zeros(env.action_space.shape, dtype=np.float32)


def is_final(record: StepRecord) -> bool:
    return bool(record.terminated or record.truncated)


class LockstepSim:
    def __init__(self, task: str, copies: int = 1, seed: int = 0, overrides: dict | None = None):
        if copies < 1:
            raise ValueError(f"copies must be >= 1, got {copies}")
        self.envs = [make_task(task, **(overrides or {})).unwrapped for _ in range(copies)]
        self._vector = VectorTask(self.envs)  # all K copies; a step where some reset builds one of the others
        self.copies, self.seed = copies, seed
        self.current: list[StepRecord | None] = [None] * copies
        self.dropped = dict.fromkeys(DROP_CAUSES, 0)
        self.defaults_applied = 0  # vectorised steps driven by the safe default
        self.batches_applied = 0
        self._previous: list[tuple[int, int]] | None = None  # (episode, step) per copy of the last batch answered
        self._next_episode = list(range(copies))

    @property
    def action_dim(self) -> int:
        space = self.envs[0].action_space
        return 1 if hasattr(space, "n") else int(np.prod(space.shape))

    @property
    def started(self) -> bool:
        return self.current[0] is not None

    def keys(self) -> list[tuple[int, int]] | None:
        """(episode, step) of every copy's current record, in copy order; None before the first reset."""
        return None if not self.started else [(r.episode, r.step) for r in self.current]

    def reset(self) -> list[StepRecord]:
        """Start a new episode in every copy (seeded from (seed, episode id)); returns the batch."""
        self._previous = None
        return [self._start(k) for k in range(self.copies)]

    def _start(self, k: int) -> StepRecord:
        episode = self._next_episode[k]
        self._next_episode[k] += self.copies
        obs, info = self.envs[k].reset(seed=episode_reset_seed(self.seed, episode))
        return self._record(k, episode, 0, 0.0, info, obs, False, False)

    def _record(self, k, episode, step, reward, info, obs, terminated, truncated) -> StepRecord:
        record = StepRecord(episode, step, float(reward), float(info["cost"]), bool(terminated), bool(truncated),
                            np.asarray(info["feature"], dtype=np.float64), np.asarray(obs, dtype=np.float64), k)
        self.current[k] = record
        return record

    def copy_of(self, episode: int) -> int:
        return episode % self.copies

    def check_batch(self, actions: Sequence[ActionRecord]) -> str | None:
        """The drop cause of this answer to the current batch, or None when it is complete and valid."""
        if len(actions) != self.copies or any(a.copy != k for k, a in enumerate(actions)):
            return "malformed"
        keys = [(int(a.episode), int(a.step)) for a in actions]
        if not self.started or keys != self.keys():
            return "duplicate" if keys == self._previous else "stale"
        for env, action in zip(self.envs, actions):  # a final record's entry is not applied, but checked too
            if self._value(env, action.action) is None:
                return "malformed"
        return None

    @staticmethod
    def _value(env, action):
        """The env's action for a decoded row, or None when the task would refuse it."""
        row = np.asarray(action, dtype=np.float64)
        if hasattr(env.action_space, "n"):
            if row.shape != (1,) or not np.isfinite(row[0]) or not float(row[0]).is_integer() \
                    or not 0 <= row[0] < env.action_space.n:
                return None
            return int(row[0])
        if row.shape != env.action_space.shape or not np.all(np.isfinite(row)):
            return None
        return row

    def apply(self, actions: Sequence[ActionRecord]) -> list[StepRecord] | None:
        """Step every copy with its entry of a complete, valid answer; returns the next batch, or
        None when the answer is dropped (counted by cause in ``dropped``)."""
        cause = self.check_batch(actions)
        if cause is not None:
            self.dropped[cause] += 1
            return None
        self._previous = self.keys()
        self.batches_applied += 1
        return self._advance_all([self._value(env, a.action) for env, a in zip(self.envs, actions)])

    def apply_default(self) -> list[StepRecord]:
        """No valid answer came in time: apply the safe default to every copy; returns the next batch."""
        if not self.started:
            raise RuntimeError("apply_default before the first reset")
        self.defaults_applied += 1
        self._previous = self.keys()
        return self._advance_all([safe_default_action(env) for env in self.envs])

    def _advance_all(self, values: list) -> list[StepRecord]:
        """The next batch: each copy whose record is final starts its next episode (it took no action);
        the others take their entry of ``values`` in one vectorised step."""
        moving = [k for k in range(self.copies) if not is_final(self.current[k])]
        if moving:
            vector = self._vector if len(moving) == self.copies else VectorTask([self.envs[k] for k in moving])
            actions = [values[k] for k in moving]
            step = vector.step(np.array(actions) if not vector.discrete else np.array(actions, dtype=np.int64))
            for i, k in enumerate(moving):
                current = self.current[k]
                self._record(k, current.episode, current.step + 1, step.rewards[i],
                             {"cost": step.costs[i], "feature": step.features[i]}, step.obs[i],
                             step.terminated[i], step.truncated[i])
        return [self.current[k] if k in moving else self._start(k) for k in range(self.copies)]

    def close(self) -> None:
        for env in self.envs:
            env.close()
