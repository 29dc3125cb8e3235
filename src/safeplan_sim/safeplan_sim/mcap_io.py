"""Per-episode MCAP files that rosbag2 (``ros2 bag info`` / ``play``) and Foxglove read (no rclpy).

An episode file carries one copy's own messages, typed safeplan_interfaces/msg/Step,
Action, Intervention and PolicyInfo (the recorder splits each live batch by copy), on the
topic names of the live graph (``step``, ``proposed_action``, ``executed_action``,
``intervention``, ``policy_info``), and, when the sim draws one, its scene: ``scene`` and
``scene_static`` (visualization_msgs/msg/MarkerArray, SCENE_TOPICS), stored as recorded, never
decoded by these readers (``read_file`` keeps them apart, in ``EpisodeFile.scene``), and the
Foxglove layout as the metadata record ``foxglove.layout``.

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
killed mid-write loses at most its last chunk (see replay.read_recording).

``read_file`` checks every CRC, the footer and the layout (``check_layout``: the schema texts
by SHA-256, the encodings, exactly the episode topics) and refuses a finished file that fails
any check whole, in one line naming it; only a killed recording (no DataEnd) is read in part.
"""
from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import os
import re
import struct
import sys
import zlib
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np
import yaml
from safeplan_shield.core.records import StepRecord
from mcap.writer import Writer

# Every safeplan data topic is reliable, volatile, keep last QUEUE_DEPTH (safeplan_shield.messaging.messages).
QUEUE_DEPTH = 1000
STEP, ACTION = "safeplan_interfaces/msg/Step", "safeplan_interfaces/msg/Action"
INTERVENTION, POLICY_INFO = "safeplan_interfaces/msg/Intervention", "safeplan_interfaces/msg/PolicyInfo"
TOPIC_TYPES = {"step": STEP, "proposed_action": ACTION, "executed_action": ACTION, "intervention": INTERVENTION,
               "policy_info": POLICY_INFO}
EPISODE_TOPICS = {f"/{name}": type_name for name, type_name in TOPIC_TYPES.items()}  # the channels of a file, un-namespaced
# The sim's scene (issue 23): optional channels, stored as recorded and never decoded by safeplan's readers
# (read_file keeps them apart, in EpisodeFile.scene); files recorded before them hold none.
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
SCENE_TOPICS = {"scene": MARKER_ARRAY, "scene_static": MARKER_ARRAY}
SCENE_TYPES = frozenset(SCENE_TOPICS.values())
RECORDED_TYPES = frozenset(TOPIC_TYPES.values()) | SCENE_TYPES
SCHEMA_ENCODING, MESSAGE_ENCODING = "ros2msg", "cdr"
# SHA-256 of schema texts the recorder wrote before the installed ones: Intervention.msg before
# plan_id / plan_step (commits e09e772 and 1997b22); a file with any other text is refused.
EARLIER_DEFINITIONS = {INTERVENTION: frozenset({
    "b2ee29c1089a8812302fa6b5bd16d1131b3879ea9d842b774c41d34a2fb30e9b",
    "a7f2697d3d63699dcaf7bdf4f286c85da9b3a4c57fa255b5717cd1f259e344ba"})}
OLD_TYPES = frozenset({"std_msgs/msg/Float64MultiArray", "std_msgs/msg/String"})
# Reliable, volatile, keep last QUEUE_DEPTH: the QoS every safeplan data topic offers.
QOS = [{"history": "keep_last", "depth": QUEUE_DEPTH, "reliability": "reliable", "durability": "volatile",
        "deadline": {"sec": 0, "nsec": 0}, "lifespan": {"sec": 0, "nsec": 0}, "liveliness": "automatic",
        "liveliness_lease_duration": {"sec": 0, "nsec": 0}, "avoid_ros_namespace_conventions": False}]
QOS_TEXT = yaml.safe_dump(QOS, sort_keys=False)
# scene_static is transient local, depth 1 (a late subscriber gets the episode's static markers)
STATIC_QOS = [{**QOS[0], "depth": 1, "durability": "transient_local"}]
TOPIC_QOS = {"scene_static": STATIC_QOS}


def offered_qos(topic: str) -> list:
    """The QoS profiles a topic's channel records (by its last name component)."""
    return TOPIC_QOS.get(topic.rsplit("/", 1)[-1], QOS)
CHUNK_BYTES = 64 * 1024
_SEPARATOR = "=" * 80
# rosbag2's MSG_FIELD_TYPE_REGEX and PRIMITIVE_TYPES (local_message_definition_source.cpp)
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
               "int64", "uint64", "string"}


CUSTOM_CRC = "crc32"  # key of the CRC of the up-front `safeplan` metadata record's other entries
INCOMPLETE = "incomplete"  # custom_data key of a file closed without its final step (the reason)
LAYOUT_METADATA = "foxglove.layout"  # the metadata record of an embedded Foxglove layout (foxglove-sdk's name)


def custom_crc(custom: dict) -> str:
    """CRC32 (8 hex digits) of a custom-data dict in a canonical form (sorted JSON)."""
    return f"{zlib.crc32(json.dumps(custom, sort_keys=True).encode()):08x}"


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
def known_definitions(type_name: str) -> frozenset:
    """SHA-256 (hex) of every schema text a reader accepts for ``type_name``: what the recorder writes
    now (``message_definition``) and EARLIER_DEFINITIONS."""
    current = hashlib.sha256(message_definition(type_name).encode()).hexdigest()
    return frozenset({current}) | EARLIER_DEFINITIONS.get(type_name, frozenset())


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


def _finite(value: float, kind: str, field: str) -> float:
    if not math.isfinite(value):
        raise ValueError(f"{kind}: {field} must be finite, got {value}")
    return value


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
    plan_id: int = -1  # PLAN_STEP (plan_horizon > 1): the stored plan executed; -1 otherwise
    plan_step: int = -1  # PLAN_STEP: which of its actions (0 = the first); -1 otherwise


class PolicyInfoData(NamedTuple):
    copy: int
    episode: int
    step: int
    log_prob: float
    value: float
    cost_value: float
    version: int


REASON_NAMES = ("not_in_danger", "proposed_kept", "replaced", "no_candidate", "released",
                "plan_step")  # Intervention.msg codes


def encode_step(s: StepRecord) -> bytes:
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


_SMALL = [struct.Struct(f"<{n}d") for n in range(9)]  # short sequences (actions) read without NumPy's overhead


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
    if count < len(_SMALL):
        small = _SMALL[count].unpack_from(body, pos)
        if not all(map(math.isfinite, small)):
            raise ValueError(f"{kind}: {field} must be finite, got NaN or Inf")
        return np.array(small), pos + 8 * count
    values = np.frombuffer(body, "<f8", count, pos).copy()
    if not np.isfinite(values).all():
        raise ValueError(f"{kind}: {field} must be finite, got NaN or Inf")
    return values, pos + 8 * count


def decode_step(data: bytes) -> StepRecord:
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
    return StepRecord(episode, step, reward, cost, bool(terminated), bool(truncated), feature, obs, copy, sec * 1_000_000_000 + nanosec)


def encode_action(a: ActionData) -> bytes:
    out = _Out()
    out.put("I", a.copy, 4), out.put("Q", a.episode, 8), out.put("I", a.step, 4)
    out.doubles(a.action)
    return out.bytes()


# Fixed leading fields of Action, Intervention and PolicyInfo at their CDR offsets (copy, episode, step, ...)
_ACTION_HEAD, _INTERVENTION_HEAD = struct.Struct("<I4xQI"), struct.Struct("<I4xQIB3xiI")
_POLICY_INFO, _PLAN = struct.Struct("<I4xQI4xdddI"), struct.Struct("<ii")


def _body(data: bytes, kind: str) -> memoryview:
    if len(data) < 4 or bytes(data[:2]) != b"\x00\x01":
        raise ValueError(f"{kind}: not little-endian CDR")
    return memoryview(data)[4:]


def decode_action(data: bytes) -> ActionData:
    body = _body(data, "action")
    try:
        copy, episode, step = _ACTION_HEAD.unpack_from(body, 0)
    except struct.error:
        raise ValueError("action: message ends early") from None
    return ActionData(copy, episode, step, _doubles_at(body, _ACTION_HEAD.size, "action", "action")[0])


def encode_intervention(i: InterventionData) -> bytes:
    out = _Out()
    out.put("I", i.copy, 4), out.put("Q", i.episode, 8), out.put("I", i.step, 4)
    out.put("B", i.reason, 1), out.put("i", i.cluster, 4), out.put("I", i.candidates, 4)
    out.doubles(i.proposed), out.doubles(i.executed)
    out.put("i", i.plan_id, 4), out.put("i", i.plan_step, 4)
    return out.bytes()


def decode_intervention(data: bytes, plan_fields: bool = True) -> InterventionData:
    """``plan_fields`` False: a message of the schema recorded before plan_id / plan_step (both -1 then;
    the bytes after ``executed`` are serialiser padding, which rclpy leaves uninitialised)."""
    body = _body(data, "intervention")
    try:
        copy, episode, step, reason, cluster, candidates = _INTERVENTION_HEAD.unpack_from(body, 0)
    except struct.error:
        raise ValueError("intervention: message ends early") from None
    if reason >= len(REASON_NAMES):
        raise ValueError(f"intervention: reason must be 0..{len(REASON_NAMES) - 1}, got {reason}")
    if cluster < -1:
        raise ValueError(f"intervention: cluster must be >= -1, got {cluster}")
    proposed, pos = _doubles_at(body, _INTERVENTION_HEAD.size, "intervention", "proposed")
    executed, pos = _doubles_at(body, pos, "intervention", "executed")
    plan_id = plan_step = -1
    if plan_fields:
        pos += -pos % 4
        if pos + _PLAN.size > len(body):
            raise ValueError("intervention: message ends early")
        plan_id, plan_step = _PLAN.unpack_from(body, pos)
        if plan_id < -1 or plan_step < -1 or (plan_id == -1) != (plan_step == -1):
            raise ValueError(f"intervention: plan_id and plan_step must both be -1 or both >= 0, got {plan_id}, {plan_step}")
    return InterventionData(copy, episode, step, reason, cluster, candidates, proposed, executed, plan_id, plan_step)


def encode_policy_info(p: PolicyInfoData) -> bytes:
    out = _Out()
    out.put("I", p.copy, 4), out.put("Q", p.episode, 8), out.put("I", p.step, 4)
    out.put("d", p.log_prob, 8), out.put("d", p.value, 8), out.put("d", p.cost_value, 8), out.put("I", p.version, 4)
    return out.bytes()


def decode_policy_info(data: bytes) -> PolicyInfoData:
    body = _body(data, "policy_info")
    try:
        copy, episode, step, log_prob, value, cost_value, version = _POLICY_INFO.unpack_from(body, 0)
    except struct.error:
        raise ValueError("policy_info: message ends early") from None
    for field, number in (("log_prob", log_prob), ("value", value), ("cost_value", cost_value)):
        _finite(number, "policy_info", field)
    return PolicyInfoData(copy, episode, step, log_prob, value, cost_value, version)


DECODERS = {STEP: decode_step, ACTION: decode_action, INTERVENTION: decode_intervention, POLICY_INFO: decode_policy_info}
ENCODERS = {StepRecord: encode_step, ActionData: encode_action, InterventionData: encode_intervention,
            PolicyInfoData: encode_policy_info}


def encode(record) -> bytes:
    """A StepRecord / ActionData / InterventionData / PolicyInfoData as the CDR bytes rclpy would write."""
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

    def __init__(self, path, topics: dict[str, str], custom_data: dict[str, str] | None = None,
                 layout: str | None = None):
        """``layout``: a Foxglove layout (JSON text), stored as the metadata record ``foxglove.layout`` (key
        '') as foxglove-sdk's MCAPWriter.write_layout stores one."""
        unknown = sorted(set(topics.values()) - RECORDED_TYPES)
        if unknown:
            raise ValueError(f"unsupported message type(s) {', '.join(unknown)}; supported: {', '.join(sorted(RECORDED_TYPES))}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._temporary = self.path.with_name(self.path.name + ".tmp")
        self._stream = self._temporary.open("wb")
        # chunk CRCs, the data-section CRC (DataEnd) and the summary CRC: every reader checks them
        self._writer = Writer(self._stream, chunk_size=CHUNK_BYTES, enable_crcs=True, enable_data_crcs=True)
        self._writer.start(profile="ros2", library="safeplan")
        self._custom_data = {k: str(v) for k, v in (custom_data or {}).items()}
        if self._custom_data:  # also up front, so a file killed before close still names its task and seed;
            # with its own CRC, since a killed file has no data-section CRC to cover it
            self._writer.add_metadata("safeplan", {**self._custom_data, CUSTOM_CRC: custom_crc(self._custom_data)})
        if layout:
            self._writer.add_metadata(LAYOUT_METADATA, {"": layout})
        self._channels, self._counts, self._types, schemas = {}, {}, dict(topics), {}
        for topic, type_name in topics.items():
            if type_name not in schemas:  # one schema per type, shared by every channel of that type (rosbag2)
                schemas[type_name] = self._writer.register_schema(type_name, SCHEMA_ENCODING,
                                                                  message_definition(type_name).encode())
            self._channels[topic] = self._writer.register_channel(
                topic, MESSAGE_ENCODING, schemas[type_name],
                metadata={"offered_qos_profiles": yaml.safe_dump(offered_qos(topic), sort_keys=False),
                          "topic_type_hash": type_hash(type_name)})
            self._counts[topic] = 0
        self._first, self._last = None, None

    def write(self, topic: str, record, log_time_ns: int) -> None:
        """A StepRecord / ActionData / InterventionData / PolicyInfoData, encoded here."""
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

    def close(self, final_path=None, incomplete: str = "") -> Path:
        """Write the rosbag2 metadata record, finish the file and move it to its final name (``final_path``
        when given, e.g. the ``.incomplete.mcap`` name). ``incomplete`` (a reason) is stored in the rosbag2
        custom_data as ``incomplete``, so readers can refuse the episode for training."""
        start, end = self._first or 0, self._last or 0
        custom = {**self._custom_data, **({INCOMPLETE: incomplete} if incomplete else {})}
        target = Path(final_path) if final_path is not None else self.path
        metadata = {
            "version": 9, "storage_identifier": "mcap", "duration": {"nanoseconds": end - start},
            "starting_time": {"nanoseconds_since_epoch": start}, "message_count": sum(self._counts.values()),
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic, "type": self._types[topic], "serialization_format": "cdr",
                                    "offered_qos_profiles": offered_qos(topic),
                                    "type_description_hash": type_hash(self._types[topic])},
                 "message_count": count} for topic, count in self._counts.items()],
            "compression_format": "", "compression_mode": "", "relative_file_paths": [target.name],
            "files": [{"path": target.name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": end - start}, "message_count": sum(self._counts.values())}],
            "custom_data": custom, "ros_distro": "jazzy"}
        dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
        self._writer.add_metadata("rosbag2", {"serialized_metadata": yaml.dump(metadata, Dumper=dumper, sort_keys=False)})
        self._writer.finish()
        self._stream.close()
        if target.exists():  # never overwrite a file (os.replace would)
            raise FileExistsError(f"{target} already exists; {self._temporary} kept")
        os.replace(self._temporary, target)
        return target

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


# --- reading: every CRC checked, every record accounted for ------------------------------------------
MAGIC = b"\x89MCAP0\r\n"
_FOOTER = struct.Struct("<BQQQI")  # opcode, record length (20), summary_start, summary_offset_start, summary_crc
MAX_CHUNK_BYTES = 256 * 1024 * 1024  # a chunk claiming more than this (uncompressed) is corrupt, never allocated


class RawMessage(NamedTuple):
    topic: str
    type: str
    log_time_ns: int
    cdr: bytes  # the serialised message, as recorded
    sequence: int = 0
    plan_fields: bool = True  # Intervention: the recorded schema has plan_id / plan_step (False: recorded before them)


class EpisodeFile(NamedTuple):
    """What ``read_file`` read: only data whose CRCs were checked."""
    path: Path
    metadata: dict  # the rosbag2 bag metadata ({"custom_data": ...} alone for a killed file)
    messages: list  # RawMessage of the episode topics, in log-time order (file order among equal times)
    problem: str | None  # None for a complete file; one line for a truncated one read up to where it breaks
    schemas: tuple = ()  # the schema names recorded
    scene: list = []  # RawMessage of the scene topics (SCENE_TOPICS), in log-time order, never decoded here

    @property
    def custom(self) -> dict:
        return dict(self.metadata.get("custom_data") or {})

    @property
    def incomplete(self) -> str:
        """'' for a complete recording; else why not (killed mid-write, or closed without a final step)."""
        if self.problem:
            return "the recording was cut off (recorder killed mid-write)"
        return str(self.custom.get(INCOMPLETE, ""))


def _reason(error: BaseException) -> str:
    text = str(error).strip()
    text = text.splitlines()[0] if text else ""
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def has_end(data: bytes) -> bool:
    """Whether the bytes end as a finished MCAP file does: the closing magic, or a footer record (opcode
    0x02, length 20) where it belongs. A killed recording ends inside a record and has neither; a file
    with either was finished and must pass every check (so a damaged footer length or closing magic
    cannot make a finished file pass for a cut-off one, read in part)."""
    if len(data) < 2 * len(MAGIC) + _FOOTER.size:
        return False
    opcode, length = _FOOTER.unpack_from(data, len(data) - len(MAGIC) - _FOOTER.size)[:2]
    return data[-len(MAGIC):] == MAGIC or (opcode == 0x02 and length == 20)


class LayoutError(ValueError):
    """A file whose schemas or channels are not the ones the recorder writes (one line, naming the file)."""


def check_layout(path, schemas, channels) -> None:
    """Refuse a file unless its schemas and channels are exactly what EpisodeWriter writes: the schema
    encoding ``ros2msg`` and a definition text in ``known_definitions`` (the full text with its
    dependencies, compared by SHA-256), one schema per type used; channels with message encoding
    ``cdr``, exactly one per episode topic (``TOPIC_TYPES``, by the last name component, so namespaces
    and remaps that keep it are fine) and at most one per scene topic (``SCENE_TOPICS``), each of its
    topic's type. OldLayoutError for a
    pre-safeplan_interfaces file; LayoutError otherwise: ``<file>: not a readable MCAP episode (wrong
    layout: <cause>)``. ``schemas``, ``channels``: mcap Schema / Channel records by id."""
    check_types(path, {s.name for s in schemas.values()})

    def refuse(cause: str):
        raise LayoutError(f"{path}: not a readable MCAP episode (wrong layout: {cause})")
    for schema in schemas.values():
        if schema.encoding != SCHEMA_ENCODING:
            refuse(f"schema {schema.name} has encoding {schema.encoding[:40]!r}, expected {SCHEMA_ENCODING!r}")
        digest = hashlib.sha256(schema.data).hexdigest()
        if digest not in known_definitions(schema.name):
            refuse(f"schema {schema.name}: its definition text (sha256 {digest[:16]}) is not the one the "
                   "recorder writes")
    names: dict[str, str] = {}
    expected = {**TOPIC_TYPES, **SCENE_TOPICS}
    for channel in sorted(channels.values(), key=lambda c: c.id):
        topic, schema = channel.topic, schemas[channel.schema_id]
        name = topic.rsplit("/", 1)[-1]
        if name not in expected:
            refuse(f"channel {topic[:80]!r} is not an episode topic ({', '.join(expected)})")
        if schema.name != expected[name]:
            refuse(f"channel {topic!r} has type {schema.name}, expected {expected[name]}")
        if channel.message_encoding != MESSAGE_ENCODING:
            refuse(f"channel {topic!r} has message encoding {channel.message_encoding[:40]!r}, "
                   f"expected {MESSAGE_ENCODING!r}")
        if name in names:
            refuse(f"two {name} channels, {names[name]!r} and {topic!r}")
        names[name] = topic
    missing = [name for name in TOPIC_TYPES if name not in names]
    if missing:
        refuse(f"no {', '.join(missing)} channel")
    unused = sorted({s.name for s in schemas.values()} - {expected[name] for name in names})
    if unused or len(schemas) != len({s.name for s in schemas.values()}):
        refuse(f"schemas used by no channel or repeated: {', '.join(unused) or 'a repeated type'}")


def _chunk_records(chunk) -> list:
    """The records of a chunk, after checking its CRC (always: a CRC field of 0 must match data whose
    CRC is 0) and its sizes; never allocates more than MAX_CHUNK_BYTES."""
    from mcap.stream_reader import breakup_chunk
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise ValueError(f"chunk claims {chunk.uncompressed_size} bytes uncompressed")
    if chunk.compression == "zstd":
        import zstandard
        raw = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame
        raw = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        raw = chunk.data
    else:
        raise ValueError(f"unknown chunk compression {chunk.compression[:20]!r}")
    if len(raw) != chunk.uncompressed_size:
        raise ValueError(f"chunk holds {len(raw)} bytes, its record says {chunk.uncompressed_size}")
    crc = zlib.crc32(raw)
    if crc != chunk.uncompressed_crc:
        raise ValueError(f"chunk CRC mismatch (recorded {chunk.uncompressed_crc:08x}, computed {crc:08x})")
    import dataclasses
    return breakup_chunk(dataclasses.replace(chunk, compression="", data=raw), validate_crc=False)


class _Records:
    """Schemas, channels and messages taken from CRC-checked chunks."""

    def __init__(self):
        self.schemas, self.channels, self.messages, self.chunks = {}, {}, [], 0

    def take_chunk(self, chunk) -> None:
        from mcap.records import Channel, Message as McapMessage, Schema
        records = _chunk_records(chunk)  # raises before anything of a bad chunk is kept
        schemas, channels, messages = dict(self.schemas), dict(self.channels), []
        for record in records:
            if isinstance(record, Schema):
                if schemas.setdefault(record.id, record) != record:
                    raise ValueError(f"schema {record.id} redefined")
            elif isinstance(record, Channel):
                if record.schema_id not in schemas:
                    raise ValueError(f"channel {record.id} names unknown schema {record.schema_id}")
                if channels.setdefault(record.id, record) != record:
                    raise ValueError(f"channel {record.id} redefined")
            elif isinstance(record, McapMessage):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise ValueError(f"message on unknown channel {record.channel_id}")
                schema = schemas[channel.schema_id]
                messages.append(RawMessage(channel.topic, schema.name, record.log_time, bytes(record.data),
                                           record.sequence, schema.name != INTERVENTION or b"plan_id" in schema.data))
        self.schemas, self.channels = schemas, channels
        self.messages.extend(messages)
        self.chunks += 1


def _bag_metadata(record) -> dict:
    text = record.metadata.get("serialized_metadata", "")
    bag = yaml.safe_load(text) if text else {}
    if not isinstance(bag, dict):
        raise ValueError("rosbag2 metadata is not a mapping")
    return bag


def _checked_custom(record) -> dict:
    """The up-front `safeplan` record's custom data; ValueError when its own CRC does not match."""
    custom = dict(record.metadata)
    recorded = custom.pop(CUSTOM_CRC, None)
    if recorded is None:
        raise ValueError("the safeplan metadata record has no CRC (recorded before CRCs)")
    if recorded != custom_crc(custom):
        raise ValueError("safeplan metadata record CRC mismatch")
    return custom


def _read_complete(path: Path, data: bytes) -> EpisodeFile:
    from mcap.records import Channel, Chunk, DataEnd, Footer, Metadata, Schema, Statistics
    from mcap.stream_reader import StreamReader
    if not data.startswith(MAGIC):
        raise ValueError("no MCAP magic at the start")
    if data[-len(MAGIC):] != MAGIC:
        raise ValueError("no MCAP magic at the end")
    opcode, length, summary_start, _, summary_crc = _FOOTER.unpack_from(data, len(data) - len(MAGIC) - _FOOTER.size)
    if opcode != 0x02 or length != 20:
        raise ValueError(f"footer record opcode {opcode:#04x} length {length}, expected 0x02 and 20")
    if not 0 < summary_start < len(data) - len(MAGIC) - _FOOTER.size:
        raise ValueError("no summary section (unfinished recording?)")
    crc = zlib.crc32(data[summary_start:len(data) - len(MAGIC) - 4])
    if summary_crc != crc:
        raise ValueError(f"summary CRC mismatch (recorded {summary_crc:08x}, computed {crc:08x})")
    records, metadata, bag, data_end, statistics = _Records(), {}, None, None, None
    summary_schemas, summary_channels = {}, {}
    stream = StreamReader(io.BytesIO(data), emit_chunks=True, validate_crcs=True, record_size_limit=len(data))
    for record in stream.records:  # DataEnd's data-section CRC is checked by StreamReader when it is not 0
        if isinstance(record, DataEnd):
            data_end = record
        elif data_end is None:
            if isinstance(record, Chunk):
                records.take_chunk(record)
            elif isinstance(record, Metadata):
                if record.name in metadata:
                    raise ValueError(f"two {record.name!r} metadata records")
                metadata[record.name] = record
            elif isinstance(record, (Schema, Channel)) or type(record).__name__ == "Message":
                raise ValueError(f"a {type(record).__name__} record outside a chunk")
        elif isinstance(record, Schema):
            summary_schemas[record.id] = record
        elif isinstance(record, Channel):
            summary_channels[record.id] = record
        elif isinstance(record, Statistics):
            statistics = record
        elif isinstance(record, Footer):
            break
    if data_end is None:
        raise ValueError("no DataEnd record")
    check_layout(path, records.schemas, records.channels)
    # A data-section CRC of 0 (files recorded before it was written): the metadata records outside the
    # chunks are then checked by redundancy instead (the safeplan record against the rosbag2 one, the
    # counts of the rosbag2 record and of the CRC-checked summary against the data).
    if summary_schemas != records.schemas or summary_channels != records.channels:
        raise ValueError("the summary's schemas / channels differ from the data's")
    counts: dict[int, int] = {}
    if statistics is None:
        raise ValueError("no Statistics record in the summary")
    channel_ids = {(c.topic, records.schemas[c.schema_id].name): c.id for c in records.channels.values()}
    for message in records.messages:
        key = channel_ids[(message.topic, message.type)]
        counts[key] = counts.get(key, 0) + 1
    if (statistics.message_count != len(records.messages) or statistics.chunk_count != records.chunks
            or {k: v for k, v in statistics.channel_message_counts.items() if v} != counts):
        raise ValueError(f"the summary counts {statistics.message_count} messages in {statistics.chunk_count} chunks, "
                         f"the data holds {len(records.messages)} in {records.chunks}")
    if "rosbag2" not in metadata:
        raise ValueError("no rosbag2 metadata record")
    bag = _bag_metadata(metadata["rosbag2"])
    if bag.get("message_count") != len(records.messages):
        raise ValueError(f"rosbag2 metadata counts {bag.get('message_count')!r} messages, the file holds "
                         f"{len(records.messages)}")
    listed = bag.get("topics_with_message_count")
    names = sorted(str((t.get("topic_metadata") or {}).get("name")) for t in listed if isinstance(t, dict)) \
        if isinstance(listed, list) else None
    if names != sorted(c.topic for c in records.channels.values()):
        raise ValueError("the rosbag2 metadata's topics differ from the file's channels")
    if "safeplan" in metadata:
        custom = dict(metadata["safeplan"].metadata)
        if CUSTOM_CRC in custom:  # older files have no CRC of their own: the comparison below checks them
            custom = _checked_custom(metadata["safeplan"])
        stored = bag.get("custom_data") or {}
        if not isinstance(stored, dict):
            raise ValueError("the rosbag2 custom_data is not a mapping")
        if any(stored.get(k) != v for k, v in custom.items()):
            raise ValueError("the rosbag2 custom_data differs from the safeplan metadata record")
    messages, scene = _split_scene(records.messages)
    return EpisodeFile(path, bag, messages, None, tuple(sorted({s.name for s in records.schemas.values()})), scene)


def _split_scene(messages) -> tuple[list, list]:
    """(episode-topic messages, scene messages), each in log-time order."""
    ordered = sorted(messages, key=lambda m: m.log_time_ns)
    return [m for m in ordered if m.type not in SCENE_TYPES], [m for m in ordered if m.type in SCENE_TYPES]


class _Finished(Exception):
    """A file without the MCAP end that holds a DataEnd record: it was finished, then damaged."""


def _read_partial(path: Path, data: bytes) -> EpisodeFile:
    """A file without its end (a killed recording): every CRC-checked chunk before the first record that
    is incomplete or corrupt. The up-front safeplan metadata is kept only when its own CRC matches.
    Reaching a DataEnd record means the file was finished (the writer writes it in ``finish``): its end
    is damaged, and it is refused whole (``_Finished``), never read in part."""
    from mcap.records import Channel, Chunk, DataEnd, Metadata, Schema
    from mcap.stream_reader import StreamReader
    buffered = io.BufferedReader(io.BytesIO(data))  # so tell() is the record boundary StreamReader reached
    records, custom, offset, problem = _Records(), None, 0, None
    try:
        for record in StreamReader(buffered, emit_chunks=True, validate_crcs=True,
                                   record_size_limit=len(data)).records:
            if isinstance(record, Chunk):
                records.take_chunk(record)
            elif isinstance(record, Metadata) and record.name == "safeplan" and custom is None:
                custom = _checked_custom(record)
            elif isinstance(record, DataEnd):
                raise _Finished(f"a DataEnd record at byte {offset} (a finished file) but no valid MCAP end")
            elif isinstance(record, (Schema, Channel)) or type(record).__name__ == "Message":
                raise ValueError(f"a {type(record).__name__} record outside a chunk")
            offset = buffered.tell()
    except _Finished:
        raise
    except Exception as error:  # the first incomplete or corrupt record
        problem = f"{path}: breaks at byte {offset} of {len(data)} ({_reason(error)}); " \
                  f"{len(records.messages)} messages before it are complete"
    if problem is None:
        problem = f"{path}: has no MCAP footer (unfinished recording); {len(records.messages)} messages read"
    if not records.messages:
        raise ValueError(problem)
    check_layout(path, records.schemas, records.channels)
    metadata = {"custom_data": custom} if custom is not None else {}
    messages, scene = _split_scene(records.messages)
    return EpisodeFile(path, metadata, messages, problem, tuple(sorted({s.name for s in records.schemas.values()})),
                       scene)


def read_file(path, partial: bool = False) -> EpisodeFile:
    """Read one episode file, checking every CRC (chunks, data section, summary), the footer, that the
    summary, the rosbag2 metadata and the data agree, and the layout (``check_layout``: schema texts and
    encodings, exactly the episode topics). A finished file (``has_end``) that fails any check is a
    ValueError of one line, ``<file>: not a readable MCAP episode (corrupt: <cause>)`` or ``(wrong
    layout: <cause>)``, and is never read in part. A file without that end (a recorder killed mid-write)
    is read up to where it breaks when ``partial`` (the result's ``problem`` says where, in one line),
    else refused; one holding a DataEnd record was finished and is refused as corrupt. Never returns
    data that a CRC did not check."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ValueError(f"{path}: cannot read ({error.strerror or error})") from None
    if has_end(data):
        try:
            return _read_complete(path, data)
        except (OldLayoutError, LayoutError):
            raise
        except Exception as error:
            raise ValueError(f"{path}: not a readable MCAP episode (corrupt: {_reason(error)})") from None
    if not partial:
        raise ValueError(f"{path}: not a readable MCAP episode (truncated or unfinished: no MCAP footer; "
                         "`safeplan replay` reads what a killed recording holds)")
    try:
        return _read_partial(path, data)
    except (OldLayoutError, LayoutError):
        raise
    except _Finished as error:
        raise ValueError(f"{path}: not a readable MCAP episode (corrupt: {error})") from None
    except ValueError as error:
        raise ValueError(str(error).splitlines()[0]) from None


class Message(NamedTuple):
    topic: str
    type: str
    log_time_ns: int
    data: object  # decoded: StepRecord / ActionData / InterventionData / PolicyInfoData


def decode_raw(message: RawMessage):
    """The decoded record of one raw message (no file context: errors are the decoder's)."""
    if message.type == INTERVENTION:
        return decode_intervention(message.cdr, message.plan_fields)
    return DECODERS[message.type](message.cdr)


def decode_message(path, message: RawMessage):
    """The decoded record; ValueError (one line, naming the file, topic and message) when it does not validate."""
    try:
        return decode_raw(message)
    except Exception as error:  # noqa: BLE001 - any decoder failure is a bad record, never a crash
        text = str(error) if isinstance(error, ValueError) else _reason(error)
        raise ValueError(f"{path}: {message.topic} message {message.sequence}: {text}".splitlines()[0]) from None


def read_episode(path) -> tuple[dict, Iterator[Message]]:
    """(bag metadata, decoded messages in log-time order) of one complete episode file, every CRC checked
    and every message decoded and validated before it returns; ValueError (one line, naming the file) for
    a corrupt, truncated or invalid file, OldLayoutError for a pre-safeplan_interfaces one."""
    file = read_file(path)
    decoded = [Message(m.topic, m.type, m.log_time_ns, decode_message(file.path, m)) for m in file.messages]
    return file.metadata, iter(decoded)
