"""Step order per copy, and a per-source token bucket: the stateful trust checks (no rclpy).

``StepOrder`` tracks, per copy, the (episode, step) of the last accepted step record and
refuses a record that does not follow it:

* ``replayed_step``: the same (copy, episode, step) again (a re-sent record or batch);
* ``out_of_order_step``: an older step or episode, a step that skips ahead within an
  episode (step != previous + 1), a step after the episode's final record, a new episode
  whose step is not 0, or (with ``episode_stride`` K, the sim's scheme: copy k runs
  episodes k, k + K, k + 2K, ...) a new episode id that is not the copy's next one.

The first record a copy sends is taken as its position (a node may join a run late), so it
is only checked against the stride scheme (episode % K == copy).

Resynchronisation: a restarted sim starts again from episode k, step 0, which the order
above refuses. Refused records that follow each other form a candidate position; after
``RESYNC_AFTER`` consecutive ones, the copy adopts it (counted in ``resyncs``). One hostile
record can neither move a copy's position nor lock the copy out for good.

``TokenBucket``: ``rate`` tokens per second up to ``burst``; times are passed in (seconds).
"""
from __future__ import annotations

from typing import Sequence

ORDER_CAUSES = ("replayed_step", "out_of_order_step")


RESYNC_AFTER = 3  # consecutive refused records that follow each other before a copy adopts them


class StepOrder:
    def __init__(self, episode_stride: int | None = None):
        self.stride = None if episode_stride is None else int(episode_stride)
        self.last: dict[int, tuple[int, int, bool]] = {}  # copy -> (episode, step, final)
        self._candidate: dict[int, tuple[tuple[int, int, bool], int]] = {}  # copy -> (position, run length)
        self.resyncs = 0

    def _follows(self, copy: int, episode: int, step: int, last) -> str | None:
        if last is None:
            if self.stride is not None and episode % self.stride != copy % self.stride:
                return "out_of_order_step"
            return None
        previous_episode, previous_step, final = last
        if (episode, step) == (previous_episode, previous_step):
            return "replayed_step"
        if episode == previous_episode:
            return None if step == previous_step + 1 and not final else "out_of_order_step"
        if episode < previous_episode or step != 0:
            return "out_of_order_step"
        if self.stride is not None and episode != previous_episode + self.stride:
            return "out_of_order_step"
        return None

    def cause(self, record) -> str | None:
        """The refusal cause of one record (a StepRecord), or None when it follows its copy's last
        one (or completes a resynchronisation run)."""
        copy, episode, step = int(record.copy), int(record.episode), int(record.step)
        cause = self._follows(copy, episode, step, self.last.get(copy))
        if cause != "out_of_order_step":
            return cause
        position = (episode, step, bool(record.terminated or record.truncated))
        candidate = self._candidate.get(copy)
        run = candidate[1] + 1 if candidate is not None and self._follows(copy, episode, step, candidate[0]) is None else 1
        self._candidate[copy] = (position, run)
        return None if run >= RESYNC_AFTER else cause

    def check(self, records: Sequence) -> str | None:
        """The cause of the first record of a batch that does not follow its copy, or None.
        Every record is looked at, so each copy's resynchronisation run advances."""
        causes = [self.cause(record) for record in records]
        return next((c for c in causes if c is not None), None)

    def accept(self, records: Sequence) -> None:
        for record in records:
            candidate = self._candidate.pop(int(record.copy), None)
            self.resyncs += candidate is not None and candidate[1] >= RESYNC_AFTER
            self.last[int(record.copy)] = (int(record.episode), int(record.step),
                                           bool(record.terminated or record.truncated))


class TokenBucket:
    """``rate`` tokens/s, at most ``burst``; ``take(now)`` spends one, False when there is none."""

    __slots__ = ("rate", "burst", "tokens", "at")

    def __init__(self, rate: float, burst: float, now: float):
        self.rate, self.burst, self.tokens, self.at = float(rate), float(burst), float(burst), float(now)

    def take(self, now: float) -> bool:
        elapsed = max(0.0, float(now) - self.at)  # a clock that goes back refills nothing
        self.tokens = min(self.burst, self.tokens + elapsed * self.rate)
        self.at = max(self.at, float(now))
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True
