"""Routes the copies of each batched safeplan message into one MCAP file per episode (no rclpy).

The recorder node splits every StepBatch / ActionBatch / InterventionBatch / PolicyInfoBatch
by copy, serialises each copy's own message (Step, Action, Intervention, PolicyInfo) and
hands ``add(topic, copy, episode, step, cdr, log_time_ns, final)`` the bytes and ids; this
core never decodes them. Episode ids are unique per run, so a message goes to the file of
its episode; a file holds one copy (a message naming another copy is dropped and counted).

A step record with terminated or truncated set (``final``) ends its episode. Messages on
other topics can still overtake it on the way (the last executed action, its
intervention), so the file is closed ``grace_ns`` later by ``close_ended(now)`` (the node
calls it on a timer) and anything arriving after that is dropped and counted. At most
``close_budget`` files are closed per call, so a burst of K episodes ending at once never
holds the node's executor for K file closes in one callback. ``close_all`` finishes
whatever is still open (on shutdown), so every file is complete and readable.

Step indices are checked on arrival: a step that is not the previous one + 1 counts in
``gaps`` (and ``last_gap`` names it), so lost deliveries show up live, not only when the
file is read.
"""
from __future__ import annotations

from pathlib import Path

from .mcap_io import TOPIC_TYPES, EpisodeWriter, StepData, encode

__all__ = ["TOPIC_TYPES", "EpisodeRecorder"]


class EpisodeRecorder:
    def __init__(self, folder, topics: dict[str, str] | None = None, custom_data: dict | None = None,
                 grace_ns: int = 500_000_000, close_budget: int = 4):
        self.folder = Path(folder)
        self.topics = dict(topics or {f"/{name}": t for name, t in TOPIC_TYPES.items()})
        self.step_topics = {t for t, type_name in self.topics.items() if type_name.endswith("/Step")}
        self.custom_data = dict(custom_data or {})
        self.writers: dict[int, EpisodeWriter] = {}
        self.copy_of: dict[int, int] = {}
        self.last_step: dict[int, int] = {}
        self.finished: list[Path] = []
        self.closed_episodes: set[int] = set()
        self.ending: dict[int, int] = {}  # episode -> log time of its final step
        self.grace_ns = int(grace_ns)
        self.close_budget = max(1, int(close_budget))
        self.dropped = 0  # messages for a closed episode, of the wrong copy, or on an unknown topic
        self.gaps, self.last_gap = 0, ""

    def _writer(self, copy: int, episode: int) -> EpisodeWriter:
        writer = self.writers.get(episode)
        if writer is None:
            path = self.folder / f"episode_{episode:06d}.mcap"
            if path.exists():
                raise ValueError(f"{path} already exists; record into an empty folder")
            writer = self.writers[episode] = EpisodeWriter(path, self.topics,
                                                           {**self.custom_data, "episode": episode, "copy": copy})
            self.copy_of[episode] = copy
        return writer

    def add(self, topic: str, copy: int, episode: int, step: int, cdr: bytes, log_time_ns: int,
            final: bool = False) -> bool:
        """One copy's serialised message; False (and counted in ``dropped``) when it cannot be stored."""
        if episode in self.closed_episodes or topic not in self.topics:
            self.dropped += 1  # arrived after its episode's file was closed
            return False
        writer = self._writer(copy, episode)
        if self.copy_of[episode] != copy:
            self.dropped += 1
            return False
        writer.write_cdr(topic, cdr, log_time_ns)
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

    def _close(self, episode: int) -> None:
        self.ending.pop(episode, None)
        self.last_step.pop(episode, None)
        self.copy_of.pop(episode, None)
        self.finished.append(self.writers.pop(episode).close())
        self.closed_episodes.add(episode)

    def close_all(self) -> list[Path]:
        for episode in sorted(self.writers):
            self._close(episode)
        return self.finished
