"""Routes a stream of safeplan topic messages into one MCAP file per episode (no rclpy).

Every message is sorted by the episode id it carries (data[0] of step and action
arrays, ``"episode"`` of intervention JSON). A step record with terminated or
truncated set is that episode's last message: its file is closed then. ``close_all``
finishes whatever is still open (on shutdown), so every file is complete and readable.
"""
from __future__ import annotations

import json
from pathlib import Path

from .mcap_io import EpisodeWriter, float_array

TOPIC_TYPES = {"step": "std_msgs/msg/Float64MultiArray", "proposed_action": "std_msgs/msg/Float64MultiArray",
               "executed_action": "std_msgs/msg/Float64MultiArray", "intervention": "std_msgs/msg/String"}


class EpisodeRecorder:
    def __init__(self, folder, topics: dict[str, str] | None = None, custom_data: dict | None = None):
        self.folder = Path(folder)
        self.topics = dict(topics or {f"/{name}": t for name, t in TOPIC_TYPES.items()})
        self.custom_data = dict(custom_data or {})
        self.writers: dict[int, EpisodeWriter] = {}
        self.finished: list[Path] = []
        self.dropped = 0

    def _writer(self, episode: int) -> EpisodeWriter:
        if episode not in self.writers:
            path = self.folder / f"episode_{episode:06d}.mcap"
            if path.exists() or episode in {int(p.stem.split("_")[1]) for p in self.finished}:
                raise ValueError(f"{path} already exists; record into an empty folder")
            self.writers[episode] = EpisodeWriter(path, self.topics, {**self.custom_data, "episode": episode})
        return self.writers[episode]

    def add_array(self, topic: str, data, log_time_ns: int) -> None:
        """A Float64MultiArray message (step or action layout)."""
        if len(data) < 2:
            self.dropped += 1
            return
        episode = int(data[0])
        self._writer(episode).write(topic, float_array(data), log_time_ns)
        if topic.endswith("step") and len(data) >= 6 and (data[4] or data[5]):
            self.finished.append(self.writers.pop(episode).close())

    def add_text(self, topic: str, text: str, log_time_ns: int) -> None:
        """A String message whose JSON names its episode (the intervention record)."""
        try:
            episode = int(json.loads(text)["episode"])
        except (ValueError, KeyError, TypeError):
            self.dropped += 1
            return
        if episode in self.writers:
            self.writers[episode].write(topic, {"data": text}, log_time_ns)
        else:
            self.dropped += 1  # its episode already ended: nothing may follow the final step

    def close_all(self) -> list[Path]:
        for episode in sorted(self.writers):
            self.finished.append(self.writers.pop(episode).close())
        return self.finished
