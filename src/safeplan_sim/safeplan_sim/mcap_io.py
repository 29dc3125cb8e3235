"""Per-episode MCAP files that rosbag2 (``ros2 bag info`` / ``play``) and Foxglove read (no rclpy).

rosbag2's MCAP conventions (rosbag2_storage_mcap, Jazzy), all written here:
profile ``ros2``; schemas ``pkg/msg/Type`` with encoding ``ros2msg`` and the complete
.msg text (dependencies after a line of 80 '=' and ``MSG: pkg/Type``); channels with
message encoding ``cdr`` and metadata ``offered_qos_profiles`` (a YAML sequence, bag
version 9 string policies) and ``topic_type_hash``; and a ``rosbag2`` metadata record
whose ``serialized_metadata`` is the YAML bag metadata. mcap-ros2-support's Writer adds
neither of the last two, so this uses mcap's Writer with mcap-ros2's CDR encoders.

Files are written to ``<name>.tmp`` and renamed on close, so a crash never leaves a
truncated file under the final name. Chunks are small (CHUNK_BYTES), so a recording
killed mid-write loses at most its last chunk (see replay.read_partial).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from safeplan_shield.wire import QUEUE_DEPTH

_SEPARATOR = "=" * 80
_MULTIARRAY_DEPS = (
    f"{_SEPARATOR}\nMSG: std_msgs/MultiArrayLayout\n"
    "MultiArrayDimension[] dim # Array of dimension properties\n"
    "uint32 data_offset        # padding elements at front of data\n"
    f"{_SEPARATOR}\nMSG: std_msgs/MultiArrayDimension\n"
    "string label   # label of given dimension\n"
    "uint32 size    # size of given dimension (in type units)\n"
    "uint32 stride  # stride of given dimension\n")
SCHEMAS = {
    "std_msgs/msg/Float64MultiArray": "MultiArrayLayout  layout        # specification of data layout\n"
                                      "float64[]         data          # array of data\n" + _MULTIARRAY_DEPS,
    "std_msgs/msg/String": "string data\n",
}
# Reliable, volatile, keep last QUEUE_DEPTH: the QoS every safeplan data topic offers.
QOS = [{"history": "keep_last", "depth": QUEUE_DEPTH, "reliability": "reliable", "durability": "volatile",
        "deadline": {"sec": 0, "nsec": 0}, "lifespan": {"sec": 0, "nsec": 0}, "liveliness": "automatic",
        "liveliness_lease_duration": {"sec": 0, "nsec": 0}, "avoid_ros_namespace_conventions": False}]


CHUNK_BYTES = 64 * 1024


class Message(NamedTuple):
    topic: str
    type: str
    log_time_ns: int
    data: object  # decoded message (attributes as the .msg fields)


def float_array(values) -> dict:
    """A std_msgs/Float64MultiArray as the dict the CDR encoder takes."""
    return {"layout": {"dim": [], "data_offset": 0}, "data": [float(v) for v in values]}


def cdr_float_array(data: bytes, count: int | None = None) -> np.ndarray:
    """The ``data`` field of a CDR std_msgs/Float64MultiArray with an empty layout (how safeplan
    publishes): 4 bytes encapsulation, dim count, data_offset, data length, padding, float64s."""
    if len(data) < 20 or data[4:8] != b"\0\0\0\0":
        raise ValueError("not a Float64MultiArray with an empty layout")
    length = int(np.frombuffer(data, "<u4", 1, 12)[0])
    if len(data) < 20 + 8 * length:
        raise ValueError(f"Float64MultiArray claims {length} values in {len(data)} bytes")
    return np.frombuffer(data, "<f8", length if count is None else min(count, length), 20)


def cdr_string(data: bytes) -> str:
    """The ``data`` field of a CDR std_msgs/String."""
    if len(data) < 8:
        raise ValueError("not a String")
    length = int(np.frombuffer(data, "<u4", 1, 4)[0])
    return bytes(data[8:8 + max(length - 1, 0)]).decode()


class EpisodeWriter:
    """Write one episode: ``write(topic, message_dict, log_time_ns)`` then ``close()``."""

    def __init__(self, path, topics: dict[str, str], custom_data: dict[str, str] | None = None):
        unknown = sorted(set(topics.values()) - set(SCHEMAS))
        if unknown:
            raise ValueError(f"unsupported message type(s) {', '.join(unknown)}; supported: {', '.join(SCHEMAS)}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._temporary = self.path.with_name(self.path.name + ".tmp")
        self._stream = self._temporary.open("wb")
        self._writer = Writer(self._stream, chunk_size=CHUNK_BYTES)
        self._writer.start(profile="ros2", library="safeplan")
        self._custom_data = {k: str(v) for k, v in (custom_data or {}).items()}
        if self._custom_data:  # also up front, so a file killed before close still names its task and seed
            self._writer.add_metadata("safeplan", self._custom_data)
        self._channels, self._encoders, self._counts, self._types = {}, {}, {}, dict(topics)
        qos_text = yaml.safe_dump(QOS, sort_keys=False)
        for topic, type_name in topics.items():
            schema_id = self._writer.register_schema(type_name, "ros2msg", SCHEMAS[type_name].encode())
            self._channels[topic] = self._writer.register_channel(
                topic, "cdr", schema_id, metadata={"offered_qos_profiles": qos_text, "topic_type_hash": ""})
            self._encoders[topic] = serialize_dynamic(type_name, SCHEMAS[type_name])[type_name]
            self._counts[topic] = 0
        self._first, self._last = None, None

    def write(self, topic: str, message: dict, log_time_ns: int) -> None:
        self.write_cdr(topic, self._encoders[topic](message) if topic in self._encoders else b"", log_time_ns)

    def write_cdr(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """An already CDR-serialised message (what an rclpy ``raw=True`` subscription hands over)."""
        if topic not in self._channels:
            raise ValueError(f"topic {topic!r} was not registered; registered: {', '.join(self._channels)}")
        self._writer.add_message(self._channels[topic], log_time=log_time_ns, data=bytes(data),
                                 publish_time=log_time_ns, sequence=self._counts[topic])
        self._counts[topic] += 1
        self._first = log_time_ns if self._first is None else min(self._first, log_time_ns)
        self._last = log_time_ns if self._last is None else max(self._last, log_time_ns)

    def close(self) -> Path:
        """Write the rosbag2 metadata record, finish the file and move it to its final name."""
        start, end = self._first or 0, self._last or 0
        metadata = {
            "version": 9, "storage_identifier": "mcap", "duration": {"nanoseconds": end - start},
            "starting_time": {"nanoseconds_since_epoch": start}, "message_count": sum(self._counts.values()),
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic, "type": self._types[topic], "serialization_format": "cdr",
                                    "offered_qos_profiles": QOS, "type_description_hash": ""},
                 "message_count": count} for topic, count in self._counts.items()],
            "compression_format": "", "compression_mode": "", "relative_file_paths": [self.path.name],
            "files": [{"path": self.path.name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": end - start}, "message_count": sum(self._counts.values())}],
            "custom_data": self._custom_data, "ros_distro": "jazzy"}
        self._writer.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(metadata, sort_keys=False)})
        self._writer.finish()
        self._stream.close()
        os.replace(self._temporary, self.path)
        return self.path

    def __enter__(self):
        return self

    def __exit__(self, kind, value, traceback):
        if kind is None:
            self.close()
        else:  # keep nothing half-written under the final name
            self._stream.close()
            self._temporary.unlink(missing_ok=True)


def read_episode(path) -> tuple[dict, Iterator[Message]]:
    """(bag metadata, messages in log-time order) of one episode file; ValueError naming a bad file."""
    path = Path(path)
    try:
        stream = path.open("rb")
        reader = make_reader(stream)
        summary = reader.get_summary()
        metadata = {}
        for record in reader.iter_metadata():
            if record.name == "rosbag2":
                metadata = yaml.safe_load(record.metadata.get("serialized_metadata", "")) or {}
    except Exception as error:
        raise ValueError(f"{path}: not a readable MCAP episode ({type(error).__name__}: {error})".splitlines()[0]) from None
    if summary is None:
        raise ValueError(f"{path}: MCAP file has no summary (unfinished recording?)")
    decoders = {}

    def messages() -> Iterator[Message]:
        with stream:
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                if schema.name not in decoders:
                    decoders[schema.name] = generate_dynamic(schema.name, schema.data.decode())[schema.name]
                yield Message(channel.topic, schema.name, message.log_time, decoders[schema.name](message.data))

    return metadata, messages()
