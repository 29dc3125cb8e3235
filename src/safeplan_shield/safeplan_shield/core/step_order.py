"""Step order per copy, and a per-source token bucket: the stateful trust checks (no rclpy).

``StepOrder`` tracks, per copy, the (episode, step) of the last accepted step record and
refuses a record that does not follow it:

* ``replayed_step``: the same (copy, episode, step) again (a re-sent record or batch);
* ``out_of_order_step``: an older step or episode, a step that skips ahead within an
  episode (step != previous + 1), a step after the episode's final record, a new episode
  whose step is not 0, or (with ``episode_stride`` K, the sim's scheme: copy k runs
  episodes k, k + K, k + 2K, ...) a new episode id that is not the copy's next one.

With ``skip_ahead`` (a live state source that may drop states, as cmd_vel_shield's), a step
further ahead in the same episode also follows; only an older, re-sent or post-final step,
or a new episode not at step 0, is refused.

The first record a copy sends is taken as its position (a node may join a run late), so it
is only checked against the stride scheme (episode % K == copy). Without a stride, a new
episode id may move forward by at most ``max_episode_advance`` (one forged id such as 2^64-1
cannot push a copy's position past every real record).

Resynchronisation: a restarted sim starts again from episode k, step 0, which the order above
refuses. A restarted sim is a new DDS writer, so its stream is bound anew
(publisher_binding.StreamBinding); the node then calls ``rebind()``, and each copy's next
record is taken as its position. Records refused here come from the bound writer itself (the
nodes refuse every other writer's before this check), so a bound sim whose records were lost
(a contested stretch, the shield refused them) may still resync: after ``RESYNC_AFTER``
consecutive refused records that follow each other, the copy adopts them. Both count in
``resyncs``. Without a binding in front (a pure-core caller), that rule is the only one.

``TokenBucket``: ``rate`` tokens per second up to ``burst``; times are passed in (seconds).
"""
from __future__ import annotations

from typing import Sequence

ORDER_CAUSES = ("replayed_step", "out_of_order_step")


MAX_EPISODE_ADVANCE = 1024  # without a stride: how far one new episode id may jump ahead of the last
RESYNC_AFTER = 3  # consecutive refused records of the bound writer that follow each other before a copy adopts them


class StepOrder:
    def __init__(self, episode_stride: int | None = None, max_episode_advance: int = MAX_EPISODE_ADVANCE,
                 skip_ahead: bool = False):
        self.skip_ahead = bool(skip_ahead)
        self.stride = None if episode_stride is None else int(episode_stride)
        if self.stride is not None and self.stride < 1 or int(max_episode_advance) < 1:
            raise ValueError(f"episode_stride and max_episode_advance must be >= 1, got {episode_stride}, "
                             f"{max_episode_advance}")
        self.max_episode_advance = int(max_episode_advance)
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
            follows = step > previous_step if self.skip_ahead else step == previous_step + 1
            return None if follows and not final else "out_of_order_step"
        if episode < previous_episode or step != 0:
            return "out_of_order_step"
        if self.stride is not None and episode != previous_episode + self.stride:
            return "out_of_order_step"
        if episode - previous_episode > self.max_episode_advance:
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

    def accept(self, records: Sequence) -> int:
        """Take the records as their copies' positions; returns how many of them ended a resync run."""
        resynced = 0
        for record in records:
            candidate = self._candidate.pop(int(record.copy), None)
            resynced += candidate is not None and candidate[1] >= RESYNC_AFTER
            self.last[int(record.copy)] = (int(record.episode), int(record.step),
                                           bool(record.terminated or record.truncated))
        self.resyncs += resynced
        return resynced

    def rebind(self) -> None:
        """The stream's publisher changed (a restarted sim): each copy's next record sets its position."""
        if self.last:
            self.resyncs += 1
        self.last.clear()
        self._candidate.clear()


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
