"""Routes the copies of each batched safeplan message into one MCAP file per episode (no rclpy).

The recorder node splits every StepBatch / ActionBatch / InterventionBatch / PolicyInfoBatch
by copy, serialises each copy's own message (Step, Action, Intervention, PolicyInfo) and
hands ``add(topic, copy, episode, step, cdr, log_time_ns, final)`` the bytes and ids; this
core never decodes them. Episode ids are unique per run, so a message goes to the file of
its episode; a file holds one copy (a message naming another copy is refused and counted).

A step record with terminated or truncated set (``final``) ends its episode. Messages on
other topics can still overtake it on the way (the last executed action, its
intervention), so the file is closed ``grace_ns`` later by ``close_ended(now)`` (the node
calls it on a timer) and anything arriving after that is refused and counted. At most
``close_budget`` files are closed per call, so a burst of K episodes ending at once never
holds the node's executor for K file closes in one callback. ``close_all`` finishes
whatever is still open (on shutdown), so every file is complete and readable.

Bounded, whatever arrives (no message can make it crash or grow without bound):

* at most ``max_open_episodes`` files are open (0 = max(64, 4 * copies); a run has at most
  2K open: K running and K in their grace period); a message that would open one more is
  refused (``too_many_open``) -- nothing already open is ever closed early for it;
* with ``copies`` known (custom_data), an episode id that does not fit the run's scheme
  (copy k runs episodes k, k + K, k + 2K, ...; lockstep.LockstepSim) is refused
  (``off_scheme``); ids outside uint64 / copies outside uint32 are ``bad_id``;
* an episode that went ``idle_timeout_ns`` without a message and without its final step is
  closed by ``close_idle(now)`` as incomplete; so are those still open at ``close_all``.

An episode closed without its final step is written as ``episode_NNNNNN_incomplete.mcap``
(custom_data ``incomplete``: the reason, starting "no final step"), never under the complete
name: replay reads it, the learner skips it with a warning. Stale ``episode_*.mcap.tmp``
files of a recorder that was killed are renamed ``episode_NNNNNN_incomplete.mcap`` when the
recorder starts (``recovered``): nothing is deleted, and replay reads them up to their last
chunk. One recorder per folder.

File names are ``episode_%06d.mcap`` of the uint64 id (at most 20 digits). An episode whose
file already exists is refused (``exists``) and never overwritten. Every refusal is counted
by cause in ``refused`` (``dropped`` is their sum; ``last_refusal`` describes the latest).

Step indices are checked on arrival: a step that is not the previous one + 1 counts in
``gaps`` (and ``last_gap`` names it), so lost deliveries show up live, not only when the
file is read.
"""
from __future__ import annotations

import os
from pathlib import Path

from .mcap_io import TOPIC_TYPES, EpisodeWriter, StepData, encode

__all__ = ["TOPIC_TYPES", "EpisodeRecorder", "REFUSALS", "episode_path", "incomplete_path", "recover_stale"]

REFUSALS = ("closed", "unknown_topic", "wrong_copy", "bad_id", "off_scheme", "too_many_open", "exists", "write_error")
UINT64, UINT32 = 2**64, 2**32


def episode_path(folder, episode: int) -> Path:
    return Path(folder) / f"episode_{episode:06d}.mcap"


def incomplete_path(folder, episode: int | str) -> Path:
    """``episode_NNNNNN_incomplete.mcap``, or with ``_2``, ``_3`` ... when that exists (never overwritten)."""
    stem = f"episode_{episode:06d}" if isinstance(episode, int) else episode
    path, n = Path(folder) / f"{stem}_incomplete.mcap", 1
    while path.exists():
        n += 1
        path = Path(folder) / f"{stem}_incomplete_{n}.mcap"
    return path


def recover_stale(folder) -> list[Path]:
    """Rename the ``episode_*.mcap.tmp`` a killed recorder left to ``episode_*_incomplete.mcap`` (kept, marked)."""
    recovered = []
    for temporary in sorted(Path(folder).glob("episode_*.mcap.tmp")):
        target = incomplete_path(folder, temporary.name[:-len(".mcap.tmp")])
        os.replace(temporary, target)
        recovered.append(target)
    return recovered


def _number(value) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        return 0


class EpisodeRecorder:
    def __init__(self, folder, topics: dict[str, str] | None = None, custom_data: dict | None = None,
                 grace_ns: int = 500_000_000, close_budget: int = 4, max_open_episodes: int = 0,
                 idle_timeout_ns: int = 30_000_000_000):
        self.folder = Path(folder)
        self.topics = dict(topics or {f"/{name}": t for name, t in TOPIC_TYPES.items()})
        self.step_topics = {t for t, type_name in self.topics.items() if type_name.endswith("/Step")}
        self.custom_data = dict(custom_data or {})
        self.copies = max(0, _number(self.custom_data.get("copies")))  # 0: unknown, no scheme check
        self.max_open = int(max_open_episodes) if max_open_episodes else max(64, 4 * self.copies)
        self.idle_timeout_ns = int(idle_timeout_ns)  # 0: never close an idle episode
        self.writers: dict[int, EpisodeWriter] = {}
        self.copy_of: dict[int, int] = {}
        self.last_step: dict[int, int] = {}
        self.last_active: dict[int, int] = {}  # episode -> log time of its latest message
        self.finished: list[Path] = []  # every file closed, complete or not
        self.incomplete: list[Path] = []  # those closed without their final step
        self.closed_episodes: set[int] = set()
        self.ending: dict[int, int] = {}  # episode -> log time of its final step
        self.grace_ns = int(grace_ns)
        self.close_budget = max(1, int(close_budget))
        self.refused = dict.fromkeys(REFUSALS, 0)
        self.last_refusal = ""
        self.gaps, self.last_gap = 0, ""
        self.folder.mkdir(parents=True, exist_ok=True)
        self.recovered = recover_stale(self.folder)

    @property
    def dropped(self) -> int:
        """Every message refused, whatever the cause."""
        return sum(self.refused.values())

    def _refuse(self, cause: str, text: str) -> bool:
        self.refused[cause] += 1
        self.last_refusal = f"{cause}: {text}"
        return False

    def _open(self, copy: int, episode: int) -> EpisodeWriter | None:
        path = episode_path(self.folder, episode)
        if path.exists():
            self._refuse("exists", f"{path} already exists (never overwritten; record into an empty folder)")
            return None
        try:
            writer = EpisodeWriter(path, self.topics, {**self.custom_data, "episode": episode, "copy": copy})
        except OSError as error:
            self._refuse("write_error", f"cannot open {path}: {error}")
            return None
        self.writers[episode], self.copy_of[episode] = writer, copy
        return writer

    def add(self, topic: str, copy: int, episode: int, step: int, cdr: bytes, log_time_ns: int,
            final: bool = False) -> bool:
        """One copy's serialised message; False (counted by cause in ``refused``) when it is not stored."""
        if topic not in self.topics:
            return self._refuse("unknown_topic", f"{topic!r}")
        if not (type(episode) is int and 0 <= episode < UINT64 and type(copy) is int and 0 <= copy < UINT32):
            return self._refuse("bad_id", f"episode {episode!r} copy {copy!r}")
        writer = self.writers.get(episode)
        if writer is None:
            if episode in self.closed_episodes:
                return self._refuse("closed", f"{topic} for episode {episode}, whose file is closed")
            if self.copies and (copy >= self.copies or episode % self.copies != copy):
                return self._refuse("off_scheme", f"episode {episode} of copy {copy} with {self.copies} copies")
            if len(self.writers) >= self.max_open:
                return self._refuse("too_many_open", f"episode {episode}: {len(self.writers)} files open "
                                                     f"(max_open_episodes {self.max_open})")
            writer = self._open(copy, episode)
            if writer is None:
                return False
        elif self.copy_of[episode] != copy:
            return self._refuse("wrong_copy", f"{topic} for episode {episode} names copy {copy}, "
                                              f"its file's is {self.copy_of[episode]}")
        try:
            writer.write_cdr(topic, cdr, log_time_ns)
        except Exception as error:  # noqa: BLE001 - a full disk or a bad value: counted, never a crash
            return self._refuse("write_error", f"episode {episode}: {type(error).__name__}: {error}")
        self.last_active[episode] = log_time_ns
        if topic in self.step_topics:
            previous = self.last_step.get(episode, -1)
            if step != previous + 1:
                self.gaps += 1
                self.last_gap = f"episode {episode} (copy {copy}): step {step} after step {previous}"
            self.last_step[episode] = step
            if final:
                self.ending[episode] = log_time_ns
        return True

    def add_record(self, topic: str, record, log_time_ns: int) -> bool:
        """A StepData / ActionData / InterventionData / PolicyInfoData, encoded here (tests and tools)."""
        final = isinstance(record, StepData) and (record.terminated or record.truncated)
        return self.add(topic, record.copy, record.episode, record.step, encode(record), log_time_ns, final)

    def close_ended(self, now_ns: int) -> list[Path]:
        """Close up to ``close_budget`` episodes whose final step came at least ``grace_ns`` before ``now_ns``."""
        done = sorted(episode for episode, stamp in self.ending.items() if now_ns - stamp >= self.grace_ns)
        for episode in done[:self.close_budget]:
            self._close(episode)
        return self.finished

    def close_idle(self, now_ns: int) -> list[Path]:
        """Close as incomplete up to ``close_budget`` episodes without a final step and without a message
        for ``idle_timeout_ns``; returns the incomplete files."""
        if self.idle_timeout_ns > 0:
            idle = sorted(e for e, stamp in self.last_active.items()
                          if e not in self.ending and now_ns - stamp >= self.idle_timeout_ns)
            for episode in idle[:self.close_budget]:
                self._close(episode, f"no final step: idle for {self.idle_timeout_ns / 1e9:g} s")
        return self.incomplete

    def _close(self, episode: int, incomplete: str = "") -> None:
        if episode not in self.ending and not incomplete:
            incomplete = "no final step: the recorder stopped mid-episode"
        self.ending.pop(episode, None)
        self.last_step.pop(episode, None)
        self.last_active.pop(episode, None)
        self.copy_of.pop(episode, None)
        writer = self.writers.pop(episode)
        self.closed_episodes.add(episode)
        try:
            path = writer.close(incomplete_path(self.folder, episode) if incomplete else None, incomplete)
        except Exception as error:  # noqa: BLE001 - the .tmp stays (recovered at the next start)
            self._refuse("write_error", f"closing episode {episode}: {type(error).__name__}: {error}")
            return
        self.finished.append(path)
        if incomplete:
            self.incomplete.append(path)

    def close_all(self) -> list[Path]:
        for episode in sorted(self.writers):
            self._close(episode)
        return self.finished

    def report(self) -> dict:
        """Counts for the node's shutdown summary and /diagnostics."""
        return {"open": len(self.writers), "files": len(self.finished), "incomplete": len(self.incomplete),
                "recovered": len(self.recovered), "gaps": self.gaps, "refused": self.dropped,
                **{f"refused_{cause}": n for cause, n in self.refused.items()}}
