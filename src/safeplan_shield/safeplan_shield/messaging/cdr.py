"""The batch messages <-> CDR bytes, written and read without rclpy message objects (no rclpy).

StepBatch and ActionBatch are written and read (validated); InterventionBatch and PolicyInfoBatch
are written, and an InterventionBatch's entries are read for display (the sim's scene).

The sim, policy and shield nodes publish these bytes as they are and subscribe in raw mode (rclpy
publishes and takes serialised messages), so a step's messages never become Python Step, Header
and Time objects: rclpy builds ~10 objects per copy per message and converts them in C, which
costs more than the rest of a K=16 step (docs/benchmarks.md, issue 24).

Layout: XCDR1 little endian, as rmw_fastrtps writes it. After the 4-byte encapsulation header,
each primitive is aligned to its size relative to the body's start; a string is a uint32 length
(with its NUL) and the bytes; a sequence is a uint32 count, then its elements (a float64 sequence
is 8-aligned only when it has elements). Padding bytes are written as zeros (rclpy leaves them
undefined). tests/test_cdr.py checks that rclpy reads these bytes as the same messages and that
these decoders read rclpy's bytes as messages.step_batch_records / action_batch_records do.

Decoding is the trust boundary's, with the same rules and messages as messages.py's record
functions (a ValueError naming the field). Bytes that are not a well-formed message (truncated,
a big-endian or unknown encapsulation, a bool byte other than 0 or 1 (rclpy 7.1.6 reads any nonzero
byte as True), a string without its NUL,
a count larger than the bytes) raise ``Undecodable``, a ValueError too.
"""
from __future__ import annotations

import math
import struct
from typing import Sequence

import numpy as np

from safeplan_interfaces.msg import Intervention

from ..core.records import ActionRecord, StepRecord
from ..core.shield import Reason

_LE = b"\x00\x01\x00\x00"  # CDR_LE, no options
_U32, _I32_U32, _U64 = struct.Struct("<I"), struct.Struct("<iI"), struct.Struct("<Q")
_F64_2, _BOOL_2 = struct.Struct("<dd"), struct.Struct("<BB")  # writing
_REASON_CLUSTER = struct.Struct("<B3xiI")  # reason (right after step, 4-aligned), cluster, candidates
_PLAN, _VALUES_VERSION = struct.Struct("<ii"), struct.Struct("<dddI")
_EMPTY_FRAME = _U32.pack(1) + b"\0"  # frame_id "": length 1 (its NUL)
NS = 1_000_000_000
REASON_CODES = {reason: getattr(Intervention, reason.name) for reason in Reason}  # Intervention.msg's constants
REASONS = {code: reason for reason, code in REASON_CODES.items()}


class Undecodable(ValueError):
    """The bytes are not a well-formed little-endian CDR message of the expected type."""


# --- writing ------------------------------------------------------------------------------------
class _Writer:
    __slots__ = ("out",)

    def __init__(self):
        self.out = bytearray(_LE)

    def align(self, size: int) -> None:
        self.out += b"\0" * (-(len(self.out) - 4) % size)

    def stamp(self, stamp_ns: int) -> None:
        """std_msgs/Header with an empty frame_id: stamp (sec, nanosec), then the string."""
        self.align(4)
        self.out += _I32_U32.pack(*divmod(int(stamp_ns), NS))
        self.out += _EMPTY_FRAME

    def ids(self, copy: int, episode: int, step: int) -> None:
        self.align(4)
        self.out += _U32.pack(int(copy))
        self.align(8)
        self.out += _U64.pack(int(episode))
        self.out += _U32.pack(int(step))

    def doubles(self, values) -> None:
        array = np.ascontiguousarray(values, dtype="<f8").ravel()
        self.align(4)
        self.out += _U32.pack(array.size)
        if array.size:
            self.align(8)
            self.out += array.tobytes()


def _batch(stamp_ns: int, count: int) -> _Writer:
    """A writer holding a batch's header (stamped ``stamp_ns``, empty frame_id) and its entry count."""
    w = _Writer()
    w.stamp(stamp_ns)
    w.align(4)
    w.out += _U32.pack(count)
    return w


def encode_step_batch(records: Sequence[StepRecord], stamp_ns: int) -> bytes:
    """messages.step_batch_message(records, stamp) as CDR: the batch stamped ``stamp_ns`` and each entry
    with its record's stamp_ns, or ``stamp_ns`` when the record has none."""
    w = _batch(stamp_ns, len(records))
    for r in records:
        w.stamp(r.stamp_ns or stamp_ns)
        w.ids(r.copy, r.episode, r.step)
        w.align(8)
        w.out += _F64_2.pack(float(r.reward), float(r.cost))
        w.out += _BOOL_2.pack(bool(r.terminated), bool(r.truncated))
        w.doubles(r.feature)
        w.doubles(r.obs)
    return bytes(w.out)


def encode_action_batch(records: Sequence, stamp_ns: int) -> bytes:
    """messages.action_batch_message(records, stamp) as CDR (records: messages.ActionRecord)."""
    w = _batch(stamp_ns, len(records))
    for r in records:
        w.ids(r.copy, r.episode, r.step)
        w.doubles(r.action)
    return bytes(w.out)


def encode_intervention_batch(records: Sequence, stamp_ns: int) -> bytes:
    """messages.intervention_batch_message(records, stamp) as CDR (records: messages.InterventionRecord)."""
    w = _batch(stamp_ns, len(records))
    for r in records:
        w.ids(r.copy, r.episode, r.step)
        w.out += _REASON_CLUSTER.pack(REASON_CODES[r.reason], int(r.cluster), int(r.candidates))
        w.doubles(r.proposed)
        w.doubles(r.executed)
        w.align(4)
        w.out += _PLAN.pack(int(r.plan_id), int(r.plan_step))
    return bytes(w.out)


def encode_policy_info_batch(records: Sequence, stamp_ns: int) -> bytes:
    """messages.policy_info_batch_message(records, stamp) as CDR (records: messages.PolicyInfoRecord)."""
    w = _batch(stamp_ns, len(records))
    for r in records:
        w.ids(r.copy, r.episode, r.step)
        w.align(8)
        w.out += _VALUES_VERSION.pack(float(r.log_prob), float(r.value), float(r.cost_value), int(r.version))
    return bytes(w.out)


# --- reading ------------------------------------------------------------------------------------
# Offsets are the body's (after the encapsulation header). struct.error (a read past the end) becomes
# Undecodable in _decode; every length is checked against the bytes before it is used.
_HEADER, _COPY, _EPISODE_STEP = struct.Struct("<iII"), struct.Struct("<I"), struct.Struct("<QI")
_COST_FLAGS = struct.Struct("<ddBB")


def _body(data) -> bytearray:
    """The message body as one writable copy (the records' arrays are views of it)."""
    if len(data) < 4 or bytes(data[:2]) != _LE[:2]:
        raise Undecodable(f"not a little-endian CDR message (encapsulation {bytes(data[:2]).hex() or 'missing'}, "
                          "expected 0001)")
    return bytearray(data[4:])


def _header(body: bytearray, pos: int) -> tuple[int, int]:
    """(the stamp in ns, the offset after it) of a std_msgs/Header at 4-aligned ``pos``."""
    sec, nanosec, length = _HEADER.unpack_from(body, pos)
    end = pos + 12 + length
    if length < 1 or end > len(body) or body[end - 1] != 0:
        raise Undecodable(f"frame_id: a string of length {length} without its NUL in the bytes")
    return sec * NS + nanosec, end


def _count(body: bytearray, kind: str, copies: int | None, min_bytes: int) -> tuple[int, int]:
    """(the batch's entry count, the offset of its first entry) after the batch header at 0."""
    pos = _header(body, 0)[1]
    pos += -pos % 4
    (n,) = _COPY.unpack_from(body, pos)
    if n * min_bytes > len(body) - pos - 4:
        raise Undecodable(f"a sequence of {n} entries does not fit in the {len(body) - pos - 4} bytes left")
    if copies is not None and n != copies:
        raise ValueError(f"{kind} batch must hold {copies} copies, got {n}")
    return n, pos + 4


def _ids(body: bytearray, pos: int, k: int | None, kind: str) -> tuple[int, int, int, int]:
    """(copy, episode, step, the offset after them) at ``pos``; the copy must be k (None: any)."""
    pos += -pos % 4
    (copy,) = _COPY.unpack_from(body, pos)
    if k is not None and copy != k:
        raise ValueError(f"{kind} batch entry {k} is for copy {copy}: copies must be 0..K-1 in order")
    pos += 4
    pos += -pos % 8
    episode, step = _EPISODE_STEP.unpack_from(body, pos)
    return copy, episode, step, pos + 12


def _doubles(body: bytearray, pos: int, field: str, size: int | None) -> tuple[np.ndarray, int]:
    """(a float64 sequence at ``pos`` as a (n,) view, the offset after it); its size and finiteness checked."""
    pos += -pos % 4
    (n,) = _COPY.unpack_from(body, pos)
    pos += 4
    if n:
        pos += -pos % 8
    if pos + 8 * n > len(body):
        raise Undecodable(f"truncated: {field} needs {pos + 8 * n} bytes, the message has {len(body)}")
    if size is not None and n != size:
        raise ValueError(f"{field} must have {size} values, got {n}")
    array = np.frombuffer(body, "<f8", n, pos)
    if not np.isfinite(array).all():
        raise ValueError(f"{field} must be finite, got NaN or Inf")
    return array, pos + 8 * n


def _decode(read, data, *args) -> list:
    try:
        return read(_body(data), *args)
    except struct.error:
        raise Undecodable(f"truncated: a field lies past the end of the {len(data)} bytes") from None


def _step_entries(body: bytearray, feature_dim: int, copies: int | None, obs_dim: int | None) -> list[StepRecord]:
    n, pos = _count(body, "step", copies, 44)  # an entry's fixed part is at least 44 bytes
    records = []
    for k in range(n):
        stamp, pos = _header(body, pos + (-pos % 4))
        copy, episode, step, pos = _ids(body, pos, k, "step")
        pos += -pos % 8
        reward, cost, terminated, truncated = _COST_FLAGS.unpack_from(body, pos)
        if terminated > 1 or truncated > 1:
            raise Undecodable(f"a bool byte must be 0 or 1, got {max(terminated, truncated)}")
        if not math.isfinite(cost):
            raise ValueError(f"cost must be finite, got {cost}")
        if not 0.0 <= cost <= 1.0:
            raise ValueError(f"cost must be in [0, 1], got {cost}")
        if not math.isfinite(reward):
            raise ValueError(f"reward must be finite, got {reward}")
        feature, pos = _doubles(body, pos + 18, "feature", feature_dim)
        obs, pos = _doubles(body, pos, "observation", obs_dim)
        records.append(StepRecord(episode, step, reward, cost, bool(terminated), bool(truncated), feature, obs, copy, stamp))
    return records


def _action_entries(body: bytearray, action_dim: int, copies: int | None) -> list:
    n, pos = _count(body, "action", copies, 20)  # at least 20 bytes each
    records = []
    for k in range(n):
        copy, episode, step, pos = _ids(body, pos, k, "action")
        action, pos = _doubles(body, pos, "action", action_dim)
        records.append(ActionRecord(episode, step, action, copy))
    return records


def decode_step_batch(data, feature_dim: int, copies: int | None = None, obs_dim: int | None = None) -> list[StepRecord]:
    """StepBatch CDR bytes -> the K StepRecords, exactly messages.step_batch_records of the same message."""
    return _decode(_step_entries, data, feature_dim, copies, obs_dim)


def decode_action_batch(data, action_dim: int, copies: int | None = None) -> list:
    """ActionBatch CDR bytes -> the K ActionRecords, exactly messages.action_batch_records of the same message."""
    return _decode(_action_entries, data, action_dim, copies)


def _intervention_entries(body: bytearray) -> list[tuple]:
    n, pos = _count(body, "intervention", None, 32)  # at least 32 bytes each
    entries = []
    for k in range(n):
        copy, episode, step, pos = _ids(body, pos, None, "intervention")  # any copy order: display only
        reason, cluster, candidates = _REASON_CLUSTER.unpack_from(body, pos)
        pos = _doubles(body, pos + 12, "proposed", None)[1]
        pos = _doubles(body, pos, "executed", None)[1]
        pos += -pos % 4
        plan_id, plan_step = _PLAN.unpack_from(body, pos)
        entries.append((copy, episode, step, reason, cluster, candidates, plan_id, plan_step))
        pos += 8
    return entries


def intervention_entries(data) -> list[tuple]:
    """InterventionBatch CDR bytes -> (copy, episode, step, reason code, cluster, candidates, plan_id,
    plan_step) per entry, for display: only the structure and the action vectors' finiteness are checked."""
    return _decode(_intervention_entries, data)


# --- splitting a batch into its entries' own messages (the recorder) ----------------------------
# Each entry type's fields in order: "h" a std_msgs/Header, "1"/"4"/"8" a primitive of that size,
# "s" a float64 sequence.
ENTRY_LAYOUTS = {"step": "h484881" "1ss", "action": "484s", "intervention": "4841" "44ss44", "policy_info": "4848884"}


def _entry(body: bytearray, pos: int, layout: str, out: _Writer | None) -> int:
    """Walk one entry at ``pos`` (the offset after it is returned); with ``out``, copy its fields into
    ``out`` with the alignment they need there (nothing is interpreted but lengths)."""
    for field in layout:
        if field == "h":
            pos += -pos % 4
            start = pos
            pos = _header(body, pos)[1]
            if out is not None:
                out.align(4)
                out.out += body[start:pos]
        elif field == "s":
            pos += -pos % 4
            (n,) = _COPY.unpack_from(body, pos)
            pos += 4
            if n:
                pos += -pos % 8
            if pos + 8 * n > len(body):
                raise Undecodable(f"truncated: a sequence needs {pos + 8 * n} bytes, the message has {len(body)}")
            if out is not None:
                out.align(4)
                out.out += _U32.pack(n)
                if n:
                    out.align(8)
                    out.out += body[pos:pos + 8 * n]
            pos += 8 * n
        else:
            size = int(field)
            pos += -pos % size
            if pos + size > len(body):
                raise Undecodable(f"truncated: a field needs {pos + size} bytes, the message has {len(body)}")
            if out is not None:
                out.align(size)
                out.out += body[pos:pos + size]
            pos += size
    return pos


def _split(body: bytearray, kind: str) -> list[tuple[int, int, int, bool, bytes]]:
    layout = ENTRY_LAYOUTS[kind]
    n, pos = _count(body, kind, None, 20)
    entries = []
    for _ in range(n):
        pos += -pos % 4
        start = pos
        # 8-aligned: the same alignment as at a message's start, so the entry's bytes are its message's body
        out = None if start % 8 == 0 else _Writer()
        end = _entry(body, start, layout, out)
        data = _LE + bytes(body[start:end]) if out is None else bytes(out.out)
        copy, episode, step, after = _ids(body, _header(body, start)[1] if layout[0] == "h" else start, None, kind)
        final = False
        if kind == "step":  # reward and cost (8-aligned), then the terminated and truncated bytes
            after += -after % 8
            final = any(body[after + 16:after + 18])
        entries.append((copy, episode, step, final, data))
        pos = end
    return entries


def split_batch(data, kind: str) -> list[tuple[int, int, int, bool, bytes]]:
    """A batch's CDR bytes -> (copy, episode, step, final, the entry as its own CDR message) per entry, in
    order; ``kind`` is an ENTRY_LAYOUTS key. Nothing but the structure is checked: each entry's own
    message is validated where it is stored (the recorder's record_checks). ``final``: a step entry
    whose terminated or truncated byte is set."""
    return _decode(_split, data, kind)
