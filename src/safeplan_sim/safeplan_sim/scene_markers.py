"""scene.Frame -> the CDR bytes of a visualization_msgs/MarkerArray (no rclpy).

The sim node publishes these bytes as they are (rclpy publishes serialised messages): the
markers are written straight into CDR (XCDR1 little endian, as rmw_fastrtps writes it),
several times cheaper than building Marker objects and letting rclpy convert them, which
costs ~35 us a marker. tests/test_scene.py checks the bytes equal rclpy's
serialize_message of the same markers, for every task.

Every marker: frame ``map`` (scene.FRAME_ID), action ADD, no lifetime, not frame locked, the
frame's stamp; ``points`` only for LINE_STRIP; every other field empty.
"""
from __future__ import annotations

import struct

from .scene import FRAME_ID, Shape

_ENCAPSULATION = b"\x00\x01\x00\x00"
_U32, _TIME, _HEAD = struct.Struct("<I"), struct.Struct("<iI"), struct.Struct("<iii")
_POSE = struct.Struct("<10d")  # position, orientation, scale
_COLOUR_TAIL = struct.Struct("<4fiI?")  # color, lifetime, frame_locked
_POINT = struct.Struct("<3d")
ADD = 0


def _string(out: bytearray, text: bytes) -> None:
    out += b"\0" * (-len(out) % 4)
    out += _U32.pack(len(text) + 1)
    out += text
    out += b"\0"


_EMPTY = _U32.pack(1) + b"\0\0\0\0"  # an empty string, then the padding to the next 4-byte boundary
# From a 4-aligned offset: colors (none), texture_resource, texture (stamp 0, frame_id, format, data), uv_coordinates
_BEFORE_TEXT = _U32.pack(0) + _EMPTY + _TIME.pack(0, 0) + _EMPTY + _EMPTY + _U32.pack(0) + _U32.pack(0)
# From a 4-aligned offset after the text: mesh_resource, mesh_file (filename, data), mesh_use_embedded_materials
_AFTER_TEXT = _EMPTY + _EMPTY + _U32.pack(0) + b"\0"


def _marker(out: bytearray, shape: Shape, head: bytes) -> None:
    out += b"\0" * (-len(out) % 4)
    out += head  # stamp, frame_id (4-aligned after it)
    _string(out, shape.ns.encode())
    out += b"\0" * (-len(out) % 4)
    out += _HEAD.pack(int(shape.id), int(shape.kind), ADD)
    out += b"\0" * (-len(out) % 8)
    out += _POSE.pack(*shape.position, *shape.orientation, *shape.scale)
    out += _COLOUR_TAIL.pack(*shape.rgba, 0, 0, False)
    out += b"\0\0\0"  # to 4 (the pose left it 8-aligned, the colour tail adds 25 bytes)
    out += _U32.pack(len(shape.points))
    if shape.points:
        out += b"\0" * (-len(out) % 8)
        for point in shape.points:
            out += _POINT.pack(*point)
    out += _BEFORE_TEXT
    text = shape.text.encode()
    out += _U32.pack(len(text) + 1)
    out += text
    out += b"\0" * (4 - len(text) % 4)  # the NUL and the padding to 4
    out += _AFTER_TEXT


def encode_marker_array(frames) -> bytes:
    """One MarkerArray of the shapes of ``frames`` (scene.Frame), each marker stamped with its frame's stamp."""
    out = bytearray()
    count = sum(len(frame.shapes) for frame in frames)
    out += _U32.pack(count)
    frame_id = FRAME_ID.encode()
    frame_id = _U32.pack(len(frame_id) + 1) + frame_id + b"\0" * (4 - len(frame_id) % 4)
    for frame in frames:
        head = _TIME.pack(int(frame.stamp_ns // 1_000_000_000), int(frame.stamp_ns % 1_000_000_000)) + frame_id
        for shape in frame.shapes:
            _marker(out, shape, head)
    return _ENCAPSULATION + bytes(out)


# -- reading one copy's scene message back (the recorder files it by this, without decoding it) ---------
MAX_MARKERS = 4096  # markers in one message; more is refused


_STRING_END = struct.Struct("<I")


def scene_key(cdr: bytes) -> tuple[int, int]:
    """(copy, stamp_ns) of one copy's scene MarkerArray (scene.py: every marker in frame ``map``, namespace
    ``copy<k>/...`` of one k, one stamp); ValueError naming what is wrong when it is not one. Walks every
    field of every marker with bounds checks (nothing is allocated for its arrays)."""
    from .scene import copy_of_namespace
    if len(cdr) < 8 or bytes(cdr[:2]) != b"\x00\x01":
        raise ValueError("scene: not little-endian CDR")
    body = memoryview(cdr)[4:]
    end, unpack = len(body), _U32.unpack_from
    frame = FRAME_ID.encode()

    def string(pos: int) -> tuple[int, int]:  # (start, end of the text without its NUL), the next offset
        pos += -pos % 4
        n = unpack(body, pos)[0]
        stop = pos + 4 + n
        if n < 1 or stop > end or body[stop - 1] != 0:
            raise ValueError("scene: a string past the end or without its NUL")
        return pos + 4, stop

    def sequence(pos: int, size: int, align: int) -> int:
        pos += -pos % 4
        n = unpack(body, pos)[0]
        pos += 4
        if n:
            pos += -pos % align
        return pos + n * size

    try:
        count, pos, key = unpack(body, 0)[0], 4, None
        if not 0 < count <= MAX_MARKERS:
            raise ValueError(f"scene: {count} markers (1 to {MAX_MARKERS})")
        for _ in range(count):
            pos += -pos % 4
            sec, nanosec = _TIME.unpack_from(body, pos)
            start, pos = string(pos + 8)
            if body[start:pos - 1] != frame:
                raise ValueError(f"scene: a marker not in frame {FRAME_ID!r}")
            start, pos = string(pos)
            marker_key = (copy_of_namespace(bytes(body[start:pos - 1]).decode(errors="replace")),
                          sec * 1_000_000_000 + nanosec)
            if marker_key[0] is None or sec < 0 or (key is not None and marker_key != key):
                raise ValueError("scene: markers of several copies or stamps, or outside a copy<k>/ namespace")
            key = marker_key
            pos += -pos % 4 + 12  # id, type, action
            pos += -pos % 8 + 105  # pose, scale, color, lifetime, frame_locked
            pos = sequence(sequence(pos, 24, 8), 16, 4)  # points, colors
            pos = string(pos)[1]  # texture_resource
            pos += -pos % 4 + 8  # texture.header.stamp
            pos = sequence(string(string(pos)[1])[1], 1, 1)  # texture: frame_id, format, data
            pos = sequence(pos, 8, 4)  # uv_coordinates
            pos = string(string(string(pos)[1])[1])[1]  # text, mesh_resource, mesh_file.filename
            pos = sequence(pos, 1, 1) + 1  # mesh_file.data, mesh_use_embedded_materials
            if pos > end:
                raise ValueError("scene: message ends early")
    except struct.error:
        raise ValueError("scene: message ends early") from None
    if not 0 <= end - pos < 4:
        raise ValueError(f"scene: {end - pos} bytes after the last marker")
    return key
