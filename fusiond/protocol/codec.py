"""Protocol v1's codec: ``encode`` a message to one datagram, and a validating ``decode``.

Every component of fusiond (simulated and real controllers, the daemon, its clients) exchanges one
MessagePack map per UDP datagram, at most :data:`~fusiond.protocol.limits.MAX_DATAGRAM` bytes.  The contract
is written out in ``docs/PROTOCOL.md``; this module is its single implementation, over the message types of
:mod:`fusiond.protocol.messages` and the rules of :mod:`fusiond.protocol.limits`.

``decode`` never raises anything but :class:`~fusiond.protocol.limits.ProtocolError`, whose ``reason`` is one
of :data:`~fusiond.protocol.limits.REASONS`, so the daemon can count and drop a bad datagram without it
touching the estimator.

The decoder is on the daemon's hot path (one call per datagram, up to 4 kHz): it is written as straight-line
checks on the unpacked dict, without reflection, and measured by ``bench/codec.py``.  Every name it uses is
bound in this module (imported by name, not looked up through another module), so the split of the protocol
into three modules costs a decode nothing.  Its two per-tick cases (a plain well-formed imu datagram, a pose
datagram) are also compiled (``fusiond/protocol/_codec.c``): fast paths that take only what they can do
exactly and leave the rest, and every rejection, to the Python here.
"""

from __future__ import annotations

import math
import os

import msgpack

from fusiond.protocol.limits import (
    DEFAULT_LIMITS,
    MAX_COOKIE,
    MAX_DATAGRAM,
    PROTOCOL_VERSION,
    UINT32_MAX,
    UINT64_MAX,
    Limits,
    ProtocolError,
)
from fusiond.protocol.messages import TYPE_NAMES, Ack, Dmp, Imu, Message, Pos, Pose, Quat, Sub, Unsub, Vec3

try:  # the two per-tick cases compiled (fusiond/protocol/_codec.c): fast paths that fall back to the Python below
    from fusiond.protocol import _codec

    _codec.init(Imu)
    _fast_imu, _fast_pose = _codec.imu, _codec.pose
except ImportError:  # not built (no C compiler at install): the Python alone, the same results
    _fast_imu = _fast_pose = None
if os.environ.get("FUSIOND_PURE_PYTHON"):  # the Python alone, as for the estimator's kernels
    _fast_imu = _fast_pose = None


def compiled() -> bool:
    """True when the compiled fast paths are in use (built, and ``FUSIOND_PURE_PYTHON`` not set)."""
    return _fast_imu is not None


def slot_filler(cls):
    """A callable for ``cls(*fields)`` (every field given, positionally) that fills the slots of a slots dataclass.

    With the compiled codec: for a dataclass with ``slots=True``, all of whose fields are positional ``__init__``
    arguments and that has no ``__post_init__``, the object its generated ``__init__`` makes, without running
    it (~0.5 us for a pose's eleven fields); called any other way, or for a class of another shape, it calls
    ``cls``.  Without the compiled codec: ``cls`` itself.
    """
    return cls if _fast_imu is None else _codec.filler(cls)


# ----------------------------------------------------------------------------
# encode


def _opt(d: dict, key: str, value) -> None:
    if value is not None:
        d[key] = value


def _floats(v) -> list:
    # float() so numpy scalars (float32/float64) pack as MessagePack floats
    return [float(c) for c in v]


def _header(msg, t: str) -> dict:
    d = {"v": PROTOCOL_VERSION, "t": t, "dev": msg.dev, "seq": msg.seq, "ts": msg.ts}
    _opt(d, "tx", msg.tx)
    return d


def to_dict(msg: Message) -> dict:
    """The MessagePack map of ``msg`` as a plain dict (keys of PROTOCOL.md)."""
    tm = type(msg)
    if tm is Imu:
        d = _header(msg, "imu")
        d["a"] = _floats(msg.a)
        d["g"] = _floats(msg.g)
        _opt(d, "n", msg.n)
    elif tm is Dmp:
        d = _header(msg, "dmp")
        d["q"] = _floats(msg.q)
    elif tm is Pos:
        d = _header(msg, "pos")
        d["p"] = None if msg.p is None else _floats(msg.p)
        _opt(d, "e", msg.e)
        _opt(d, "n", msg.n)
    elif tm is Pose:
        d = _pose_map(msg.dev, msg.seq, msg.ts, msg.tx, msg.imu_seq, msg.p, msg.q, msg.ypr, msg.m, msg.lat,
                      msg.p_sigma, msg.q_sigma, msg.ov)
    elif tm is Sub or tm is Unsub or tm is Ack:
        d = {"v": PROTOCOL_VERSION, "t": TYPE_NAMES[tm], "dev": msg.dev}
        if tm is Ack:
            d["lease_s"] = msg.lease_s
            if msg.dev is None:
                del d["dev"]
        elif tm is Unsub and msg.dev is None:
            del d["dev"]
        _opt(d, "seq", msg.seq)
        _opt(d, "ts", msg.ts)
        _opt(d, "tx", msg.tx)
        _opt(d, "ck", None if msg.ck is None else bytes(msg.ck))
    else:
        raise TypeError(f"not a protocol message: {msg!r}")
    return d


_packer = msgpack.Packer(use_bin_type=True)


def _pose_map(dev, seq, ts, tx, imu_seq, p, q, ypr, m, lat, ps, qs, ov) -> dict:
    """The ``pose`` map (keys in the order of PROTOCOL.md; optional ones only when set)."""
    d = {"v": PROTOCOL_VERSION, "t": "pose", "dev": dev, "seq": seq, "ts": ts}
    if tx is not None:
        d["tx"] = tx
    d["imu_seq"] = imu_seq
    d["p"] = [float(p[0]), float(p[1]), float(p[2])]
    d["q"] = [float(q[0]), float(q[1]), float(q[2]), float(q[3])]
    d["ypr"] = [float(ypr[0]), float(ypr[1]), float(ypr[2])]
    d["m"] = m
    d["lat"] = lat
    if ps is not None:
        d["ps"] = float(ps)
    if qs is not None:
        d["qs"] = float(qs)
    if ov is not None:
        d["ov"] = ov
    return d


def encode_pose(dev: int, seq: int, ts: int, imu_seq: int, p, q, ypr, m: int, lat: int,
                ps: float | None = None, qs: float | None = None, ov: int | None = None) -> bytes:
    """The ``pose`` datagram of these fields: the bytes ``encode(Pose(...))`` gives (without ``tx``).

    The daemon's publishing path (once per pose), written without the intermediate
    :class:`Pose` (building one per pose, then its dict, would cost more than the packing itself).
    Compiled when built (``_codec.pose``, the same bytes); arguments it does not take go the Python way.
    """
    if _fast_pose is not None:
        data = _fast_pose(PROTOCOL_VERSION, dev, seq, ts, imu_seq, p, q, ypr, m, lat, ps, qs, ov)
        if data is not None:
            return data  # at most ~230 bytes: never too_large
    d = _pose_map(dev, seq, ts, None, imu_seq, p, q, ypr, m, lat, ps, qs, ov)
    data = _packer.pack(d)
    if len(data) > MAX_DATAGRAM:
        raise ProtocolError("too_large", f"{len(data)} bytes > {MAX_DATAGRAM}")
    return data


def encode(msg: Message) -> bytes:
    """Serialize ``msg`` to one datagram (MessagePack map).

    Raises
    ------
    ProtocolError
        ``too_large`` if the datagram would exceed :data:`MAX_DATAGRAM`.
    """
    data = _packer.pack(to_dict(msg))
    if len(data) > MAX_DATAGRAM:
        raise ProtocolError("too_large", f"{len(data)} bytes > {MAX_DATAGRAM}")
    return data


# ----------------------------------------------------------------------------
# decode

_MISSING = object()


def _int(d: dict, key: str, lo: int, hi: int) -> int:
    x = d.get(key, _MISSING)
    if x is _MISSING:
        raise ProtocolError("missing_key", key)
    if type(x) is not int:
        raise ProtocolError("bad_type", f"{key} must be an integer")
    if x < lo or x > hi:
        raise ProtocolError("out_of_range", f"{key}={x} outside [{lo}, {hi}]")
    return x


def _opt_int(d: dict, key: str, lo: int, hi: int) -> int | None:
    x = d.get(key)
    if x is None:
        return None
    if type(x) is not int:
        raise ProtocolError("bad_type", f"{key} must be an integer")
    if x < lo or x > hi:
        raise ProtocolError("out_of_range", f"{key}={x} outside [{lo}, {hi}]")
    return x


def _num(x, key: str) -> float:
    tx = type(x)
    if tx is float:
        if x - x != 0.0:  # nan - nan is nan, inf - inf is nan
            raise ProtocolError("non_finite", key)
        return x
    if tx is int:
        return float(x)
    raise ProtocolError("bad_type", f"{key} must hold numbers")


def _vec(d: dict, key: str, n: int) -> tuple:
    x = d.get(key, _MISSING)
    if x is _MISSING:
        raise ProtocolError("missing_key", key)
    if type(x) is not tuple or len(x) != n:
        raise ProtocolError("bad_type", f"{key} must be an array of {n} numbers")
    return tuple([_num(c, key) for c in x])


def _bound(v: tuple, key: str, limit: float) -> None:
    for c in v:
        if c > limit or c < -limit:
            raise ProtocolError("out_of_range", f"|{key}| > {limit:g}")


def _head(d: dict) -> tuple[int, int, int, int | None]:
    return (
        _int(d, "dev", 0, 255),
        _int(d, "seq", 0, UINT32_MAX),
        _int(d, "ts", 0, UINT64_MAX),
        _opt_int(d, "tx", 0, UINT64_MAX),
    )


def _quat(d: dict, key: str, limits: Limits) -> Quat:
    q = _vec(d, key, 4)
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if abs(norm - 1.0) > limits.quat_norm_tol:
        raise ProtocolError("out_of_range", f"|{key}|={norm:.6f} is not a unit quaternion")
    return q


def _position(d: dict, key: str, limits: Limits) -> Vec3:
    p = _vec(d, key, 3)
    lo, hi = limits.workspace_min, limits.workspace_max
    if not (lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]):
        raise ProtocolError("out_of_range", f"{key}={p} outside the workspace")
    return p


def _imu(d: dict, limits: Limits) -> Imu:
    """An ``imu`` map; the common well-formed case checked inline (200-4000 a second on the hot path).

    Anything the inline checks do not accept (a missing key, a wrong type, a value out of
    range, NaN: comparisons with NaN are false) goes through :func:`_imu_checked`, which
    names the reason; both return the same :class:`Imu` for a valid map.
    """
    get = d.get
    dev, seq, ts, a, g, tx, n = get("dev"), get("seq"), get("ts"), get("a"), get("g"), get("tx"), get("n")
    if (type(dev) is int and 0 <= dev <= 255 and type(seq) is int and 0 <= seq <= UINT32_MAX
            and type(ts) is int and 0 <= ts <= UINT64_MAX
            and (tx is None or (type(tx) is int and 0 <= tx <= UINT64_MAX))
            and (n is None or (type(n) is int and 1 <= n <= 65535))
            and type(a) is tuple and len(a) == 3 and type(g) is tuple and len(g) == 3):
        a0, a1, a2 = a
        g0, g1, g2 = g
        am, gm = limits.accel_max, limits.gyro_max
        if (type(a0) is float and type(a1) is float and type(a2) is float and type(g0) is float
                and type(g1) is float and type(g2) is float
                and -am <= a0 <= am and -am <= a1 <= am and -am <= a2 <= am
                and -gm <= g0 <= gm and -gm <= g1 <= gm and -gm <= g2 <= gm):
            return Imu(dev, seq, ts, a, g, tx, n)
    return _imu_checked(d, limits)


def _imu_checked(d: dict, limits: Limits) -> Imu:
    dev, seq, ts, tx = _head(d)
    a = _vec(d, "a", 3)
    _bound(a, "a", limits.accel_max)
    g = _vec(d, "g", 3)
    _bound(g, "g", limits.gyro_max)
    return Imu(dev, seq, ts, a, g, tx, _opt_int(d, "n", 1, 65535))


def _dmp(d: dict, limits: Limits) -> Dmp:
    dev, seq, ts, tx = _head(d)
    return Dmp(dev, seq, ts, _quat(d, "q", limits), tx)


def _pos(d: dict, limits: Limits) -> Pos:
    dev, seq, ts, tx = _head(d)
    if "p" not in d:
        raise ProtocolError("missing_key", "p")
    p = None if d["p"] is None else _position(d, "p", limits)
    e = d.get("e")
    if e is not None:
        e = _num(e, "e")
        if e < 0.0:
            raise ProtocolError("out_of_range", "e < 0")
    n = _opt_int(d, "n", 0, 255)
    return Pos(dev, seq, ts, p, tx, e, n)


def _pose(d: dict, limits: Limits) -> Pose:
    """A ``pose`` map; the well-formed case checked inline (a client decodes 200-4000 a second).

    As :func:`_imu`: what the inline checks do not accept goes through :func:`_pose_checked`,
    which names the reason; both return the same :class:`Pose` for a valid map.
    """
    get = d.get
    dev, seq, ts, tx, imu_seq, m, lat = get("dev"), get("seq"), get("ts"), get("tx"), get("imu_seq"), get("m"), get("lat")
    p, q, ypr, ps, qs, ov = get("p"), get("q"), get("ypr"), get("ps"), get("qs"), get("ov")
    if (type(dev) is int and 0 <= dev <= 255 and type(seq) is int and 0 <= seq <= UINT32_MAX
            and type(ts) is int and 0 <= ts <= UINT64_MAX and (tx is None or (type(tx) is int and 0 <= tx <= UINT64_MAX))
            and type(imu_seq) is int and 0 <= imu_seq <= UINT32_MAX and type(m) is int and 0 <= m <= 3
            and type(lat) is int and -_I64 <= lat < _I64
            and (ps is None or (type(ps) is float and 0.0 <= ps < _INF))
            and (qs is None or (type(qs) is float and 0.0 <= qs < _INF))
            and (ov is None or (type(ov) is int and 1 <= ov <= 65535))
            and type(p) is tuple and len(p) == 3 and type(q) is tuple and len(q) == 4
            and type(ypr) is tuple and len(ypr) == 3):
        p0, p1, p2 = p
        w, x, y, z = q
        r0, r1, r2 = ypr
        if (type(p0) is float and type(p1) is float and type(p2) is float and type(w) is float and type(x) is float
                and type(y) is float and type(z) is float and type(r0) is float and type(r1) is float
                and type(r2) is float
                and -_INF < p0 < _INF and -_INF < p1 < _INF and -_INF < p2 < _INF  # finite: NaN compares false
                and -_INF < r0 < _INF and -_INF < r1 < _INF and -_INF < r2 < _INF
                and abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) <= limits.quat_norm_tol):
            return Pose(dev, seq, ts, imu_seq, p, q, ypr, m, lat, tx, ps, qs, ov)
    return _pose_checked(d, limits)


_I64 = 2**63
_INF = float("inf")


def _pose_checked(d: dict, limits: Limits) -> Pose:
    dev, seq, ts, tx = _head(d)
    imu_seq = _int(d, "imu_seq", 0, UINT32_MAX)
    p = _vec(d, "p", 3)
    q = _quat(d, "q", limits)
    ypr = _vec(d, "ypr", 3)
    m = _int(d, "m", 0, 3)
    lat = _int(d, "lat", -(2**63), 2**63 - 1)
    return Pose(dev, seq, ts, imu_seq, p, q, ypr, m, lat, tx, _opt_sigma(d, "ps"), _opt_sigma(d, "qs"),
                _opt_int(d, "ov", 1, 65535))


def _opt_sigma(d: dict, key: str) -> float | None:
    """An optional non-negative uncertainty (``ps`` mm, ``qs`` deg)."""
    x = d.get(key)
    if x is None:
        return None
    x = _num(x, key)
    if x < 0.0:
        raise ProtocolError("out_of_range", f"{key} < 0")
    return x


def _client_dev(d: dict) -> int | None:
    dev = d.get("dev")
    if dev is None:
        return None
    if type(dev) is not int:
        raise ProtocolError("bad_type", "dev must be an integer or nil")
    if dev < 0 or dev > 255:
        raise ProtocolError("out_of_range", f"dev={dev} outside [0, 255]")
    return dev


def _client_tail(d: dict) -> tuple:
    return (
        _opt_int(d, "seq", 0, UINT32_MAX),
        _opt_int(d, "ts", 0, UINT64_MAX),
        _opt_int(d, "tx", 0, UINT64_MAX),
    )


def _opt_cookie(d: dict) -> bytes | None:
    """The optional ``ck`` (MessagePack bin, at most :data:`~fusiond.protocol.limits.MAX_COOKIE` bytes)."""
    ck = d.get("ck")
    if ck is None:
        return None
    if type(ck) is not bytes:
        raise ProtocolError("bad_type", "ck must be bin")
    if len(ck) > MAX_COOKIE:
        raise ProtocolError("out_of_range", f"ck longer than {MAX_COOKIE} bytes")
    return ck


def _sub(d: dict, limits: Limits) -> Sub:
    if "dev" not in d:
        raise ProtocolError("missing_key", "dev")
    return Sub(_client_dev(d), *_client_tail(d), _opt_cookie(d))


def _unsub(d: dict, limits: Limits) -> Unsub:
    return Unsub(_client_dev(d), *_client_tail(d), _opt_cookie(d))


def _ack(d: dict, limits: Limits) -> Ack:
    return Ack(_int(d, "lease_s", 0, 3600), _client_dev(d), *_client_tail(d), _opt_cookie(d))


_PARSERS = {"imu": _imu, "dmp": _dmp, "pos": _pos, "pose": _pose, "sub": _sub, "unsub": _unsub, "ack": _ack}


def decode(data: bytes, limits: Limits = DEFAULT_LIMITS) -> Message:
    """Parse and validate one datagram.

    Parameters
    ----------
    data : bytes
        The datagram's payload.
    limits : Limits
        Physical ranges (sensor full scales, workspace box in mm).

    Returns
    -------
    Message
        An :class:`Imu`, :class:`Dmp`, :class:`Pos`, :class:`Pose`,
        :class:`Sub`, :class:`Unsub` or :class:`Ack`.  Unknown keys are
        ignored (the protocol's extension rule).

    Raises
    ------
    ProtocolError
        With ``reason`` in :data:`REASONS`; never any other exception.
    """
    if len(data) > MAX_DATAGRAM:
        raise ProtocolError("too_large", f"{len(data)} bytes > {MAX_DATAGRAM}")
    if _fast_imu is not None:
        # a plain well-formed imu datagram, compiled (fusiond/protocol/_codec.c); None for anything else,
        # which the Python below decodes or rejects with its reason, as without the compiled path
        msg = _fast_imu(data, limits.accel_max, limits.gyro_max, PROTOCOL_VERSION)
        if msg is not None:
            return msg
    try:
        d = msgpack.unpackb(data, raw=False, use_list=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises a zoo of types; all mean the same here
        raise ProtocolError("bad_msgpack", type(exc).__name__) from None
    if type(d) is not dict:
        raise ProtocolError("not_a_map", type(d).__name__)
    v = d.get("v", _MISSING)
    if v is _MISSING:
        raise ProtocolError("missing_key", "v")
    if type(v) is not int:
        raise ProtocolError("bad_type", "v must be an integer")
    if v != PROTOCOL_VERSION:
        raise ProtocolError("bad_version", f"v={v}")
    t = d.get("t", _MISSING)
    if t is _MISSING:
        raise ProtocolError("missing_key", "t")
    if type(t) is not str:
        raise ProtocolError("bad_type", "t must be a string")
    parser = _PARSERS.get(t)
    if parser is None:
        raise ProtocolError("unknown_type", repr(t)[:40])
    return parser(d, limits)


