"""StepBatch and ActionBatch <-> CDR bytes, written and read without rclpy message objects (no rclpy).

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

import struct
from typing import Sequence

import numpy as np

from ..core.records import StepRecord

_LE = b"\x00\x01\x00\x00"  # CDR_LE, no options
_U32, _I32_U32, _U64 = struct.Struct("<I"), struct.Struct("<iI"), struct.Struct("<Q")
_STEP_SCALARS = struct.Struct("<IQI")  # copy (at 4-aligned), episode (8-aligned), step: read piecewise
_F64_2, _BOOL_2 = struct.Struct("<dd"), struct.Struct("<BB")
_EMPTY_FRAME = _U32.pack(1) + b"\0"  # frame_id "": length 1 (its NUL)
NS = 1_000_000_000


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


def encode_step_batch(records: Sequence[StepRecord], stamp_ns: int) -> bytes:
    """messages.step_batch_message(records, stamp) as CDR: the batch stamped ``stamp_ns`` and each entry
    with its record's stamp_ns, or ``stamp_ns`` when the record has none."""
    w = _Writer()
    w.stamp(stamp_ns)
    w.align(4)
    w.out += _U32.pack(len(records))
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
    w = _Writer()
    w.stamp(stamp_ns)
    w.align(4)
    w.out += _U32.pack(len(records))
    for r in records:
        w.ids(r.copy, r.episode, r.step)
        w.doubles(r.action)
    return bytes(w.out)


# --- reading ------------------------------------------------------------------------------------
class _Reader:
    __slots__ = ("data", "pos")

    def __init__(self, data):
        data = bytes(data)
        if len(data) < 4 or data[:2] != _LE[:2]:
            raise Undecodable("not a little-endian CDR message (encapsulation "
                              f"{data[:2].hex() or 'missing'}, expected 0001)")
        self.data, self.pos = data, 4

    def align(self, size: int) -> None:
        self.pos += -(self.pos - 4) % size

    def take(self, st: struct.Struct, size: int = 0) -> tuple:
        if size:
            self.align(size)
        end = self.pos + st.size
        if end > len(self.data):
            raise Undecodable(f"truncated: {len(self.data)} bytes, a field needs {end}")
        values = st.unpack_from(self.data, self.pos)
        self.pos = end
        return values

    def stamp_ns(self) -> int:
        sec, nanosec = self.take(_I32_U32, 4)
        (length,) = self.take(_U32)
        end = self.pos + length
        if length < 1 or end > len(self.data) or self.data[end - 1] != 0:
            raise Undecodable(f"frame_id: a string of length {length} without its NUL in the bytes")
        self.pos = end
        return sec * NS + nanosec

    def count(self, item_bytes: int) -> int:
        (n,) = self.take(_U32, 4)
        if n * item_bytes > len(self.data) - self.pos:
            raise Undecodable(f"a sequence of {n} entries does not fit in the {len(self.data) - self.pos} bytes left")
        return n

    def ids(self) -> tuple[int, int, int]:
        (copy,) = self.take(_U32, 4)
        (episode,) = self.take(_U64, 8)
        (step,) = self.take(_U32)
        return copy, episode, step

    def doubles(self, field: str, size: int | None) -> np.ndarray:
        n = self.count(8)
        if n:
            self.align(8)
            if self.pos + 8 * n > len(self.data):
                raise Undecodable(f"truncated: {field} needs {self.pos + 8 * n} bytes, the message has {len(self.data)}")
        array = np.frombuffer(self.data, "<f8", n, self.pos).astype(np.float64)
        self.pos += 8 * n
        if size is not None and n != size:
            raise ValueError(f"{field} must have {size} values, got {n}")
        if not np.isfinite(array).all():
            raise ValueError(f"{field} must be finite, got NaN or Inf")
        return array

    def flags(self) -> tuple[bool, bool]:
        values = self.take(_BOOL_2)
        if max(values) > 1:
            raise Undecodable(f"a bool byte must be 0 or 1, got {max(values)}")
        return bool(values[0]), bool(values[1])


def _in_copy_order(copy: int, k: int, kind: str) -> None:
    if copy != k:
        raise ValueError(f"{kind} batch entry {k} is for copy {copy}: copies must be 0..K-1 in order")


def _entries(reader: _Reader, kind: str, copies: int | None, min_bytes: int) -> int:
    reader.stamp_ns()  # the batch's own header: nothing of it is a record's
    n = reader.count(min_bytes)
    if copies is not None and n != copies:
        raise ValueError(f"{kind} batch must hold {copies} copies, got {n}")
    return n


def decode_step_batch(data, feature_dim: int, copies: int | None = None, obs_dim: int | None = None) -> list[StepRecord]:
    """StepBatch CDR bytes -> the K StepRecords, exactly messages.step_batch_records of the same message."""
    reader = _Reader(data)
    records = []
    for k in range(_entries(reader, "step", copies, 44)):  # an entry's fixed part is at least 44 bytes
        stamp = reader.stamp_ns()
        copy, episode, step = reader.ids()
        _in_copy_order(copy, k, "step")
        reward, cost = reader.take(_F64_2, 8)
        terminated, truncated = reader.flags()
        if not np.isfinite(cost):
            raise ValueError(f"cost must be finite, got {cost}")
        if not 0.0 <= cost <= 1.0:
            raise ValueError(f"cost must be in [0, 1], got {cost}")
        if not np.isfinite(reward):
            raise ValueError(f"reward must be finite, got {reward}")
        feature = reader.doubles("feature", feature_dim)
        obs = reader.doubles("observation", obs_dim)
        records.append(StepRecord(episode, step, reward, cost, terminated, truncated, feature, obs, copy, stamp))
    return records


def decode_action_batch(data, action_dim: int, copies: int | None = None) -> list:
    """ActionBatch CDR bytes -> the K ActionRecords, exactly messages.action_batch_records of the same message."""
    from .messages import ActionRecord  # messages imports this module
    reader = _Reader(data)
    records = []
    for k in range(_entries(reader, "action", copies, 20)):  # at least 20 bytes each
        copy, episode, step = reader.ids()
        _in_copy_order(copy, k, "action")
        records.append(ActionRecord(episode, step, reader.doubles("action", action_dim), copy))
    return records
