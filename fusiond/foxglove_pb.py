"""Protobuf wire encoding of the few Foxglove messages fusiond logs, by hand (no SDK objects).

Measured (``bench/foxglove_view.py``, part 2, lab VM under load): a pose encoded here and logged
costs about 16 us of the caller's CPU, the same pose built with the SDK's classes and encoded by the
SDK about 9 us: this encoding is not the cheaper one, and the SDK's classes may replace it.

The layouts follow the schemas the SDK advertises (``foxglove.messages.X.get_schema()``):

- ``google.protobuf.Timestamp``: ``seconds`` (1, int64), ``nanos`` (2, int32);
- ``foxglove.Vector3`` / ``Point3``: ``x, y, z`` (1-3, double); ``foxglove.Quaternion``: ``x, y, z, w``
  (1-4, double); ``foxglove.Color``: ``r, g, b, a`` (1-4, double);
- ``foxglove.Pose``: ``position`` (1), ``orientation`` (2);
- ``foxglove.PoseInFrame``: ``timestamp`` (1), ``frame_id`` (2), ``pose`` (3);
  ``foxglove.Point3InFrame``: ``timestamp`` (1), ``frame_id`` (2), ``point`` (3);
- ``foxglove.SceneUpdate``: ``entities`` (2, repeated ``SceneEntity``: ``timestamp`` 1, ``frame_id`` 2,
  ``id`` 3, ``cubes`` 8, ``spheres`` 9, ``cylinders`` 10); ``CubePrimitive`` / ``SpherePrimitive``: ``pose``
  1, ``size`` 2, ``color`` 3; ``CylinderPrimitive``: ``pose`` 1, ``size`` 2, ``bottom_scale`` 3, ``top_scale``
  4, ``color`` 5.

Every scalar is written, zeros included (proto3 decoders accept an explicit default), so each
message of a kind has the same length apart from its timestamp's varints.  Units are the
caller's: the Foxglove ones (metres, seconds) at this level.
"""

from __future__ import annotations

import struct

_VEC3 = struct.Struct("<BdBdBd")  # x, y, z doubles with their tags (fields 1-3, wire type 1)
_VEC4 = struct.Struct("<BdBdBdBd")  # x, y, z, w (or r, g, b, a)
_POSE = struct.Struct("<BB" "BdBdBd" "BB" "BdBdBdBd")  # Pose{position: Vector3, orientation: Quaternion}
_T1, _T2, _T3, _T4 = 0x09, 0x11, 0x19, 0x21  # tags of double fields 1-4
_POSE_LEN = _POSE.size  # 67 bytes


def varint(n: int) -> bytes:
    """``n`` (>= 0) as a protobuf varint."""
    if n < 0x80:
        return bytes((n,))
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def field(num: int, payload: bytes) -> bytes:
    """A length-delimited field (a message, a string, bytes): tag, length, payload."""
    return varint(num << 3 | 2) + varint(len(payload)) + payload


def timestamp(us: int) -> bytes:
    """``google.protobuf.Timestamp`` of ``us`` microseconds since the epoch (>= 0), its bytes."""
    s, rem = divmod(int(us), 1_000_000)
    return b"\x08" + varint(s) + b"\x10" + varint(rem * 1000)


def vector3(x: float, y: float, z: float) -> bytes:
    """``foxglove.Vector3`` (or ``Point3``)."""
    return _VEC3.pack(_T1, x, _T2, y, _T3, z)


def quaternion(w: float, x: float, y: float, z: float) -> bytes:
    """``foxglove.Quaternion`` from ``(w, x, y, z)`` (fusiond's order; the schema's is ``x, y, z, w``)."""
    return _VEC4.pack(_T1, x, _T2, y, _T3, z, _T4, w)


def color(r: float, g: float, b: float, a: float) -> bytes:
    """``foxglove.Color``, each component in [0, 1]."""
    return _VEC4.pack(_T1, r, _T2, g, _T3, b, _T4, a)


def pose(px: float, py: float, pz: float, qw: float, qx: float, qy: float, qz: float) -> bytes:
    """``foxglove.Pose``: position (m) and orientation ``(w, x, y, z)``."""
    return _POSE.pack(0x0A, 27, _T1, px, _T2, py, _T3, pz, 0x12, 36, _T1, qx, _T2, qy, _T3, qz, _T4, qw)


def frame_id(name: str) -> bytes:
    """The ``frame_id`` field (2) of the ``...InFrame`` messages and of ``SceneEntity``."""
    return field(2, name.encode())


def pose_in_frame(stamp: bytes, frame: bytes, pose_bytes: bytes) -> bytes:
    """``foxglove.PoseInFrame`` from a :func:`timestamp`, a :func:`frame_id` and a :func:`pose`."""
    return b"\x0a" + bytes((len(stamp),)) + stamp + frame + b"\x1a" + bytes((_POSE_LEN,)) + pose_bytes


def point3_in_frame(stamp: bytes, frame: bytes, x: float, y: float, z: float) -> bytes:
    """``foxglove.Point3InFrame`` from a :func:`timestamp`, a :func:`frame_id` and a point (m)."""
    return b"\x0a" + bytes((len(stamp),)) + stamp + frame + b"\x1a\x1b" + _VEC3.pack(_T1, x, _T2, y, _T3, z)


def primitive(pose_bytes: bytes, size: bytes, color_bytes: bytes, extra: bytes = b"") -> bytes:
    """A ``CubePrimitive`` / ``SpherePrimitive`` (``extra`` empty), or a ``CylinderPrimitive`` with its
    ``bottom_scale`` and ``top_scale`` in ``extra`` (:func:`cylinder_scales`): pose, size (m), color."""
    if extra:  # cylinder: color is field 5, after the scales
        return field(1, pose_bytes) + field(2, size) + extra + field(5, color_bytes)
    return field(1, pose_bytes) + field(2, size) + field(3, color_bytes)


def cylinder_scales(bottom: float, top: float) -> bytes:
    """``bottom_scale`` (3) and ``top_scale`` (4) of a ``CylinderPrimitive``."""
    return struct.pack("<BdBd", _T3, bottom, _T4, top)


def entity_tail(frame: bytes, ident: str, cubes=(), spheres=(), cylinders=()) -> bytes:
    """A ``SceneEntity`` without its timestamp: frame, id and primitives (each from :func:`primitive`);
    prefix it per message with :func:`entity`."""
    out = frame + field(3, ident.encode())
    for c in cubes:
        out += field(8, c)
    for s in spheres:
        out += field(9, s)
    for c in cylinders:
        out += field(10, c)
    return out


def entity(stamp: bytes, tail: bytes) -> bytes:
    """One ``entities`` field (2) of a ``SceneUpdate``: the entity's timestamp and :func:`entity_tail`."""
    return field(2, b"\x0a" + bytes((len(stamp),)) + stamp + tail)
