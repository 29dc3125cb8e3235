"""Routes a stream of safeplan topic messages into one MCAP file per episode (no rclpy).

Every message is sorted by the episode id it carries (data[0] of step and action
arrays, ``"episode"`` of intervention JSON). A step record with terminated or
truncated set ends its episode; messages on other topics can still overtake it on the
way (the last executed action, its intervention), so the file is closed ``grace_ns``
later by ``close_ended(now)`` (the node calls it on a timer) and anything arriving after
that is dropped and counted. ``close_all`` finishes whatever is still open (on
shutdown), so every file is complete and readable.
"""
from __future__ import annotations

import json
from pathlib import Path

from .mcap_io import EpisodeWriter, cdr_float_array, cdr_string, float_array

TOPIC_TYPES = {"step": "std_msgs/msg/Float64MultiArray", "proposed_action": "std_msgs/msg/Float64MultiArray",
               "executed_action": "std_msgs/msg/Float64MultiArray", "intervention": "std_msgs/msg/String",
               "policy_info": "std_msgs/msg/Float64MultiArray"}


class EpisodeRecorder:
    def __init__(self, folder, topics: dict[str, str] | None = None, custom_data: dict | None = None,
                 grace_ns: int = 500_000_000):
        self.folder = Path(folder)
        self.topics = dict(topics or {f"/{name}": t for name, t in TOPIC_TYPES.items()})
        self.custom_data = dict(custom_data or {})
        self.writers: dict[int, EpisodeWriter] = {}
        self.finished: list[Path] = []
        self.closed_episodes: set[int] = set()
        self.ending: dict[int, int] = {}  # episode -> log time of its final step
        self.grace_ns = int(grace_ns)
        self.dropped = 0  # messages with no episode id, or arriving after their episode's final step

    def _writer(self, episode: int) -> EpisodeWriter:
        if episode not in self.writers:
            path = self.folder / f"episode_{episode:06d}.mcap"
            if path.exists():
                raise ValueError(f"{path} already exists; record into an empty folder")
            self.writers[episode] = EpisodeWriter(path, self.topics, {**self.custom_data, "episode": episode})
        return self.writers[episode]

    def add_array(self, topic: str, data, log_time_ns: int, cdr: bytes | None = None) -> None:
        """A Float64MultiArray message (step or action layout); ``cdr``: its serialised bytes, stored as they are."""
        if len(data) < 2 or not float(data[0]).is_integer():
            self.dropped += 1
            return
        episode = int(data[0])
        if episode in self.closed_episodes:
            self.dropped += 1  # arrived after its episode's file was closed
            return
        writer = self._writer(episode)
        if cdr is None:
            writer.write(topic, float_array(data), log_time_ns)
        else:
            writer.write_cdr(topic, cdr, log_time_ns)
        if topic.endswith("step") and len(data) >= 6 and (data[4] or data[5]):
            self.ending[episode] = log_time_ns

    def add_array_cdr(self, topic: str, cdr: bytes, log_time_ns: int) -> None:
        """A serialised Float64MultiArray straight from an rclpy ``raw=True`` subscription (no decode, no re-encode)."""
        try:
            header = cdr_float_array(cdr, 6)
        except ValueError:
            self.dropped += 1
            return
        self.add_array(topic, header, log_time_ns, cdr)

    def add_text(self, topic: str, text: str, log_time_ns: int, cdr: bytes | None = None) -> None:
        """A String message whose JSON names its episode (the intervention record)."""
        try:
            episode = int(json.loads(text)["episode"])
        except (ValueError, KeyError, TypeError):
            self.dropped += 1
            return
        if episode in self.writers and episode not in self.closed_episodes:
            if cdr is None:
                self.writers[episode].write(topic, {"data": text}, log_time_ns)
            else:
                self.writers[episode].write_cdr(topic, cdr, log_time_ns)
        else:
            self.dropped += 1  # its episode already ended: nothing may follow the final step

    def add_text_cdr(self, topic: str, cdr: bytes, log_time_ns: int) -> None:
        try:
            text = cdr_string(cdr)
        except (ValueError, UnicodeDecodeError):
            self.dropped += 1
            return
        self.add_text(topic, text, log_time_ns, cdr)

    def close_ended(self, now_ns: int) -> list[Path]:
        """Close every episode whose final step came at least ``grace_ns`` before ``now_ns``."""
        done = [episode for episode, stamp in self.ending.items() if now_ns - stamp >= self.grace_ns]
        for episode in sorted(done):
            self._close(episode)
        return self.finished

    def _close(self, episode: int) -> None:
        self.ending.pop(episode, None)
        self.finished.append(self.writers.pop(episode).close())
        self.closed_episodes.add(episode)

    def close_all(self) -> list[Path]:
        for episode in sorted(self.writers):
            self._close(episode)
        return self.finished
