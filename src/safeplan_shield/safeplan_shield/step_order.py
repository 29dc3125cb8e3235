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

``TokenBucket``: ``rate`` tokens per second up to ``burst``; times are passed in (seconds).
"""
from __future__ import annotations

from typing import Sequence

ORDER_CAUSES = ("replayed_step", "out_of_order_step")


class StepOrder:
    def __init__(self, episode_stride: int | None = None):
        self.stride = None if episode_stride is None else int(episode_stride)
        self.last: dict[int, tuple[int, int, bool]] = {}  # copy -> (episode, step, final)

    def cause(self, record) -> str | None:
        """The refusal cause of one record (a StepRecord), or None when it follows its copy's last one."""
        copy, episode, step = int(record.copy), int(record.episode), int(record.step)
        last = self.last.get(copy)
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

    def check(self, records: Sequence) -> str | None:
        """The cause of the first record of a batch that does not follow its copy, or None."""
        for record in records:
            cause = self.cause(record)
            if cause is not None:
                return cause
        return None

    def accept(self, records: Sequence) -> None:
        for record in records:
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
