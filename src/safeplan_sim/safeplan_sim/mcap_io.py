"""Per-episode MCAP files that rosbag2 (``ros2 bag info`` / ``play``) and Foxglove read (no rclpy).

An episode file carries one copy's own messages, typed safeplan_interfaces/msg/Step,
Action, Intervention and PolicyInfo (the recorder splits each live batch by copy), on the
topic names of the live graph (``step``, ``proposed_action``, ``executed_action``,
``intervention``, ``policy_info``).

rosbag2's MCAP conventions (rosbag2_storage_mcap, Jazzy), all written here: profile
``ros2``; one schema per message type, shared by every channel of that type, named
``pkg/msg/Type`` with encoding ``ros2msg`` and the complete definition as rosbag2's
LocalMessageDefinitionSource builds it from the installed ``share/<pkg>/msg/<Type>.msg``
files (the file text unchanged, comments included, then each dependency, depth first in
sorted order, after ``\\n``, a line of 80 '=' and ``MSG: pkg/Type``); channels with
message encoding ``cdr`` and metadata ``offered_qos_profiles`` (a YAML sequence, bag
version 9 string policies) and ``topic_type_hash`` (the type's RIHS01 hash from the
installed ``<Type>.json``); and a ``rosbag2`` metadata record whose
``serialized_metadata`` is the YAML bag metadata. mcap-ros2-support's Writer adds
neither of the last two, so this uses mcap's Writer.

Messages arrive already CDR-serialised (the recorder node serialises each copy's message
with rclpy, in C); ``encode_*`` below build the same bytes without rclpy for tests and
tools. ``decode_*`` read them back without rclpy, with a small CDR reader for these fixed
layouts (mcap-ros2-support's dynamic decoder reads them too, several times slower), and
validate every field.

Files are written to ``<name>.tmp`` and renamed on close, so a crash never leaves a
truncated file under the final name. Chunks are small (CHUNK_BYTES), so a recording
killed mid-write loses at most its last chunk (see replay.read_partial).
"""
from __future__ import annotations

import functools
import json
import math
import os
import re
import struct
import sys
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer

# Every safeplan data topic is reliable, volatile, keep last QUEUE_DEPTH (safeplan_shield.messages).
QUEUE_DEPTH = 1000
STEP, ACTION = "safeplan_interfaces/msg/Step", "safeplan_interfaces/msg/Action"
INTERVENTION, POLICY_INFO = "safeplan_interfaces/msg/Intervention", "safeplan_interfaces/msg/PolicyInfo"
TOPIC_TYPES = {"step": STEP, "proposed_action": ACTION, "executed_action": ACTION, "intervention": INTERVENTION,
               "policy_info": POLICY_INFO}
RECORDED_TYPES = frozenset(TOPIC_TYPES.values())
OLD_TYPES = frozenset({"std_msgs/msg/Float64MultiArray", "std_msgs/msg/String"})
# Reliable, volatile, keep last QUEUE_DEPTH: the QoS every safeplan data topic offers.
QOS = [{"history": "keep_last", "depth": QUEUE_DEPTH, "reliability": "reliable", "durability": "volatile",
        "deadline": {"sec": 0, "nsec": 0}, "lifespan": {"sec": 0, "nsec": 0}, "liveliness": "automatic",
        "liveliness_lease_duration": {"sec": 0, "nsec": 0}, "avoid_ros_namespace_conventions": False}]
QOS_TEXT = yaml.safe_dump(QOS, sort_keys=False)
CHUNK_BYTES = 64 * 1024
_SEPARATOR = "=" * 80
# rosbag2's MSG_FIELD_TYPE_REGEX and PRIMITIVE_TYPES (local_message_definition_source.cpp)
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
               "int64", "uint64", "string"}


class OldLayoutError(ValueError):
    """A file recorded before safeplan_interfaces (Float64MultiArray / String channels)."""


def _split(type_name: str) -> tuple[str, str, str]:
    parts = type_name.split("/")
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    raise ValueError(f"invalid message type name {type_name!r}")


def _share_file(type_name: str, suffix: str) -> Path:
    package, namespace, name = _split(type_name)
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p] + [sys.prefix]
    for prefix in prefixes:
        path = Path(prefix) / "share" / package / namespace / f"{name}{suffix}"
        if path.is_file():
            return path
    raise ValueError(f"no installed {package}/{namespace}/{name}{suffix} under {', '.join(prefixes)}")


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The complete ros2msg definition of ``type_name`` exactly as rosbag2 writes it into a schema."""
    seen: set[str] = set()

    def text_of(name: str) -> str:
        package = _split(name)[0]
        text = _share_file(name, ".msg").read_text()
        dependencies = set()
        for match in _FIELD_TYPE.finditer(text):
            field_type = match.group(1)
            if field_type not in _PRIMITIVES:
                dependencies.add(field_type if "/" in field_type else f"{package}/{field_type}")
        for dependency in sorted(dependencies):
            if dependency not in seen:
                seen.add(dependency)
                text += f"\n{_SEPARATOR}\nMSG: {dependency}\n" + text_of(dependency)
        return text

    return text_of(type_name)


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The RIHS01 type hash of ``type_name`` from its installed type description (.json)."""
    description = json.loads(_share_file(type_name, ".json").read_text())
    package, namespace, name = _split(type_name)
    full = f"{package}/{namespace}/{name}"
    for entry in description.get("type_hashes", []):
        if entry.get("type_name") == full:
            return entry["hash_string"]
    raise ValueError(f"{full}: no type hash in its installed .json")


# --- CDR (XCDR1 little endian, as rmw_fastrtps writes it) -----------------------------------------
class _Out:
    def __init__(self):
        self.parts, self.size = [b"\x00\x01\x00\x00"], 0

    def _align(self, n: int) -> None:
        pad = -self.size % n
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad

    def put(self, fmt: str, value, align: int) -> None:
        self._align(align)
        data = struct.pack("<" + fmt, value)
        self.parts.append(data)
        self.size += len(data)

    def string(self, text: str) -> None:
        data = text.encode() + b"\0"
        self.put("I", len(data), 4)
        self.parts.append(data)
        self.size += len(data)

    def doubles(self, values) -> None:
        values = np.ascontiguousarray(values, dtype="<f8").ravel()
        self.put("I", values.size, 4)
        if values.size:  # Fast CDR aligns a sequence's elements only when it has any
            self._align(8)
            self.parts.append(values.tobytes())
            self.size += 8 * values.size

    def bytes(self) -> bytes:
        return b"".join(self.parts)


class _In:
    def __init__(self, data: bytes, kind: str):
        if len(data) < 4 or bytes(data[:2]) != b"\x00\x01":
            raise ValueError(f"{kind}: not little-endian CDR")
        self.data, self.pos, self.kind = memoryview(data)[4:], 0, kind

    def get(self, fmt: str, size: int):
        self.pos += -self.pos % size
        if self.pos + size > len(self.data):
            raise ValueError(f"{self.kind}: message ends early")
        value = struct.unpack_from("<" + fmt, self.data, self.pos)[0]
        self.pos += size
        return value

    def skip_string(self) -> None:
        length = self.get("I", 4)
        if self.pos + length > len(self.data):
            raise ValueError(f"{self.kind}: message ends early")
        self.pos += length

    def doubles(self, field: str) -> np.ndarray:
        count = self.get("I", 4)
        if not count:
            return np.zeros(0)
        self.pos += -self.pos % 8
        if self.pos + 8 * count > len(self.data):
            raise ValueError(f"{self.kind}: {field} claims {count} values past the end of the message")
        values = np.frombuffer(self.data, "<f8", count, self.pos).astype(np.float64)
        self.pos += 8 * count
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{self.kind}: {field} must be finite, got NaN or Inf")
        return values


def _finite(value: float, kind: str, field: str) -> float:
    if not math.isfinite(value):
        raise ValueError(f"{kind}: {field} must be finite, got {value}")
    return value


class StepData(NamedTuple):
    copy: int
    episode: int
    step: int
    reward: float  # r_{t-1}
    cost: float  # c_t
    terminated: bool
    truncated: bool
    feature: np.ndarray
    obs: np.ndarray
    stamp_ns: int = 0


class ActionData(NamedTuple):
    copy: int
    episode: int
    step: int
    action: np.ndarray


class InterventionData(NamedTuple):
    copy: int
    episode: int
    step: int
    reason: int  # the Intervention.msg constant
    cluster: int
    candidates: int
    proposed: np.ndarray
    executed: np.ndarray


class PolicyInfoData(NamedTuple):
    copy: int
    episode: int
    step: int
    log_prob: float
    value: float
    cost_value: float
    version: int


REASON_NAMES = ("not_in_danger", "proposed_kept", "replaced", "no_candidate", "released")  # Intervention.msg codes


def encode_step(s: StepData) -> bytes:
    out = _Out()
    out.put("i", int(s.stamp_ns // 1_000_000_000), 4)
    out.put("I", int(s.stamp_ns % 1_000_000_000), 4)
    out.string("")
    out.put("I", s.copy, 4), out.put("Q", s.episode, 8), out.put("I", s.step, 4)
    out.put("d", s.reward, 8), out.put("d", s.cost, 8)
    out.put("?", bool(s.terminated), 1), out.put("?", bool(s.truncated), 1)
    out.doubles(s.feature), out.doubles(s.obs)
    return out.bytes()


_U32, _I32, _U64, _F64, _TIME = struct.Struct("<I"), struct.Struct("<i"), struct.Struct("<Q"), struct.Struct("<d"), struct.Struct("<iI")
_COST_FLAGS = struct.Struct("<ddBB")


def _doubles_at(body: memoryview, pos: int, kind: str, field: str) -> tuple[np.ndarray, int]:
    pos += -pos % 4
    if pos + 4 > len(body):
        raise ValueError(f"{kind}: message ends early")
    count = _U32.unpack_from(body, pos)[0]
    pos += 4
    if not count:
        return np.zeros(0), pos
    pos += -pos % 8
    if pos + 8 * count > len(body):
        raise ValueError(f"{kind}: {field} claims {count} values past the end of the message")
    values = np.frombuffer(body, "<f8", count, pos).astype(np.float64)
    if not np.isfinite(values).all():
        raise ValueError(f"{kind}: {field} must be finite, got NaN or Inf")
    return values, pos + 8 * count


def decode_step(data: bytes) -> StepData:
    """The fixed Step layout read with precomputed offsets (about 3x faster than the generic reader)."""
    if len(data) < 4 or bytes(data[:2]) != b"\x00\x01":
        raise ValueError("step: not little-endian CDR")
    body = memoryview(data)[4:]
    try:
        sec, nanosec = _TIME.unpack_from(body, 0)
        pos = 12 + _U32.unpack_from(body, 8)[0]  # past header.frame_id
        pos += -pos % 4
        copy = _U32.unpack_from(body, pos)[0]
        pos += 4
        pos += -pos % 8
        episode = _U64.unpack_from(body, pos)[0]
        step = _U32.unpack_from(body, pos + 8)[0]
        pos += 12
        pos += -pos % 8
        reward, cost, terminated, truncated = _COST_FLAGS.unpack_from(body, pos)
    except struct.error:
        raise ValueError("step: message ends early") from None
    if not (math.isfinite(reward) and math.isfinite(cost)):
        raise ValueError(f"step: reward and cost must be finite, got {reward}, {cost}")
    if not 0.0 <= cost <= 1.0:
        raise ValueError(f"step: cost must be in [0, 1], got {cost}")
    if terminated > 1 or truncated > 1:
        raise ValueError("step: terminated / truncated must be 0 or 1")
    feature, pos = _doubles_at(body, pos + 18, "step", "feature")
    obs, _ = _doubles_at(body, pos, "step", "observation")
    return StepData(copy, episode, step, reward, cost, bool(terminated), bool(truncated), feature, obs,
                    sec * 1_000_000_000 + nanosec)


def encode_action(a: ActionData) -> bytes:
    out = _Out()
    out.put("I", a.copy, 4), out.put("Q", a.episode, 8), out.put("I", a.step, 4)
    out.doubles(a.action)
    return out.bytes()


def decode_action(data: bytes) -> ActionData:
    cdr = _In(data, "action")
    return ActionData(cdr.get("I", 4), cdr.get("Q", 8), cdr.get("I", 4), cdr.doubles("action"))


def encode_intervention(i: InterventionData) -> bytes:
    out = _Out()
    out.put("I", i.copy, 4), out.put("Q", i.episode, 8), out.put("I", i.step, 4)
    out.put("B", i.reason, 1), out.put("i", i.cluster, 4), out.put("I", i.candidates, 4)
    out.doubles(i.proposed), out.doubles(i.executed)
    return out.bytes()


def decode_intervention(data: bytes) -> InterventionData:
    cdr = _In(data, "intervention")
    copy, episode, step, reason = cdr.get("I", 4), cdr.get("Q", 8), cdr.get("I", 4), cdr.get("B", 1)
    if reason >= len(REASON_NAMES):
        raise ValueError(f"intervention: reason must be 0..{len(REASON_NAMES) - 1}, got {reason}")
    cluster, candidates = cdr.get("i", 4), cdr.get("I", 4)
    if cluster < -1:
        raise ValueError(f"intervention: cluster must be >= -1, got {cluster}")
    return InterventionData(copy, episode, step, reason, cluster, candidates, cdr.doubles("proposed"),
                            cdr.doubles("executed"))


def encode_policy_info(p: PolicyInfoData) -> bytes:
    out = _Out()
    out.put("I", p.copy, 4), out.put("Q", p.episode, 8), out.put("I", p.step, 4)
    out.put("d", p.log_prob, 8), out.put("d", p.value, 8), out.put("d", p.cost_value, 8), out.put("I", p.version, 4)
    return out.bytes()


def decode_policy_info(data: bytes) -> PolicyInfoData:
    cdr = _In(data, "policy_info")
    copy, episode, step = cdr.get("I", 4), cdr.get("Q", 8), cdr.get("I", 4)
    values = [_finite(cdr.get("d", 8), "policy_info", f) for f in ("log_prob", "value", "cost_value")]
    return PolicyInfoData(copy, episode, step, *values, cdr.get("I", 4))


DECODERS = {STEP: decode_step, ACTION: decode_action, INTERVENTION: decode_intervention, POLICY_INFO: decode_policy_info}
ENCODERS = {StepData: encode_step, ActionData: encode_action, InterventionData: encode_intervention,
            PolicyInfoData: encode_policy_info}


def encode(record) -> bytes:
    """A StepData / ActionData / InterventionData / PolicyInfoData as the CDR bytes rclpy would write."""
    return ENCODERS[type(record)](record)


def check_types(path, types) -> None:
    """OldLayoutError (one line, naming the file) for a pre-safeplan_interfaces recording, ValueError for
    any other type this project does not record."""
    types = set(types)
    if types & OLD_TYPES:
        raise OldLayoutError(f"{path}: recorded in the old std_msgs/Float64MultiArray layout (before "
                             "safeplan_interfaces); this version reads only typed Step/Action files, re-record it")
    unknown = sorted(types - RECORDED_TYPES)
    if unknown:
        raise ValueError(f"{path}: unsupported message type(s) {', '.join(unknown)}")


class EpisodeWriter:
    """Write one episode: ``write_cdr(topic, cdr_bytes, log_time_ns)`` (or ``write(topic, record, ...)``), then ``close()``."""

    def __init__(self, path, topics: dict[str, str], custom_data: dict[str, str] | None = None):
        unknown = sorted(set(topics.values()) - RECORDED_TYPES)
        if unknown:
            raise ValueError(f"unsupported message type(s) {', '.join(unknown)}; supported: {', '.join(sorted(RECORDED_TYPES))}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._temporary = self.path.with_name(self.path.name + ".tmp")
        self._stream = self._temporary.open("wb")
        self._writer = Writer(self._stream, chunk_size=CHUNK_BYTES)
        self._writer.start(profile="ros2", library="safeplan")
        self._custom_data = {k: str(v) for k, v in (custom_data or {}).items()}
        if self._custom_data:  # also up front, so a file killed before close still names its task and seed
            self._writer.add_metadata("safeplan", self._custom_data)
        self._channels, self._counts, self._types, schemas = {}, {}, dict(topics), {}
        for topic, type_name in topics.items():
            if type_name not in schemas:  # one schema per type, shared by every channel of that type (rosbag2)
                schemas[type_name] = self._writer.register_schema(type_name, "ros2msg",
                                                                  message_definition(type_name).encode())
            self._channels[topic] = self._writer.register_channel(
                topic, "cdr", schemas[type_name],
                metadata={"offered_qos_profiles": QOS_TEXT, "topic_type_hash": type_hash(type_name)})
            self._counts[topic] = 0
        self._first, self._last = None, None

    def write(self, topic: str, record, log_time_ns: int) -> None:
        """A StepData / ActionData / InterventionData / PolicyInfoData, encoded here."""
        self.write_cdr(topic, encode(record), log_time_ns)

    def write_cdr(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """An already CDR-serialised message of the channel's type."""
        channel = self._channels.get(topic)
        if channel is None:
            raise ValueError(f"topic {topic!r} was not registered; registered: {', '.join(self._channels)}")
        self._writer.add_message(channel, log_time=log_time_ns, data=data, publish_time=log_time_ns,
                                 sequence=self._counts[topic])
        self._counts[topic] += 1
        if self._first is None:
            self._first = self._last = log_time_ns
        elif log_time_ns > self._last:
            self._last = log_time_ns
        elif log_time_ns < self._first:
            self._first = log_time_ns

    def close(self) -> Path:
        """Write the rosbag2 metadata record, finish the file and move it to its final name."""
        start, end = self._first or 0, self._last or 0
        metadata = {
            "version": 9, "storage_identifier": "mcap", "duration": {"nanoseconds": end - start},
            "starting_time": {"nanoseconds_since_epoch": start}, "message_count": sum(self._counts.values()),
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic, "type": self._types[topic], "serialization_format": "cdr",
                                    "offered_qos_profiles": QOS, "type_description_hash": type_hash(self._types[topic])},
                 "message_count": count} for topic, count in self._counts.items()],
            "compression_format": "", "compression_mode": "", "relative_file_paths": [self.path.name],
            "files": [{"path": self.path.name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": end - start}, "message_count": sum(self._counts.values())}],
            "custom_data": self._custom_data, "ros_distro": "jazzy"}
        dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
        self._writer.add_metadata("rosbag2", {"serialized_metadata": yaml.dump(metadata, Dumper=dumper, sort_keys=False)})
        self._writer.finish()
        self._stream.close()
        os.replace(self._temporary, self.path)
        return self.path

    def discard(self) -> None:
        self._stream.close()
        self._temporary.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, kind, value, traceback):
        if kind is None:
            self.close()
        else:  # keep nothing half-written under the final name
            self.discard()


class Message(NamedTuple):
    topic: str
    type: str
    log_time_ns: int
    data: object  # decoded: StepData / ActionData / InterventionData / PolicyInfoData


def read_episode(path) -> tuple[dict, Iterator[Message]]:
    """(bag metadata, decoded messages in log-time order) of one episode file; ValueError (one line,
    naming the file) for a bad file, OldLayoutError for a pre-safeplan_interfaces one."""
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
        stream.close()
        raise ValueError(f"{path}: MCAP file has no summary (unfinished recording?)")
    try:
        check_types(path, (s.name for s in summary.schemas.values()))
    except ValueError:
        stream.close()
        raise

    def messages() -> Iterator[Message]:
        with stream:
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                try:
                    data = DECODERS[schema.name](message.data)
                except ValueError as error:
                    raise ValueError(f"{path}: {channel.topic} message {message.sequence}: {error}") from None
                yield Message(channel.topic, schema.name, message.log_time, data)

    return metadata, messages()
