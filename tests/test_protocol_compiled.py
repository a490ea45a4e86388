"""The compiled codec (fusiond/protocol/_codec.c) against the Python it stands in for.

``decode`` tries the compiled imu decoder first and ``encode_pose`` the compiled pose encoder; each takes
only what it can do exactly and returns None for the rest, which the Python handles.  So, for every
datagram and every pose below, the outcome with the compiled path must be the outcome without it: the same
message (the same ints, the same float bits) or the same rejection reason, the same bytes.  The inputs are
built byte by byte, to reach the MessagePack forms a Python packer never writes (float32, signed ints,
str8 keys, map16, duplicated keys, trailing bytes), and the firmware's own format.  Fixed seeds.
"""

from __future__ import annotations

import math
import os
import random
import struct

import msgpack
import numpy as np
import pytest

from fusiond.protocol import codec
from fusiond.protocol.codec import decode, encode, encode_pose
from fusiond.protocol.limits import DEFAULT_LIMITS, UINT32_MAX, UINT64_MAX, ProtocolError
from fusiond.protocol.messages import Imu

AM, GM = DEFAULT_LIMITS.accel_max, DEFAULT_LIMITS.gyro_max
built = codec._fast_imu is not None
needs_build = pytest.mark.skipif(not built, reason="fusiond.protocol._codec is not built")


def test_the_compiled_codec_is_built():
    """The venv of `make test` builds it (setup.py); FUSIOND_PURE_PYTHON marks a deliberate pure run."""
    assert built or os.environ.get("FUSIOND_PURE_PYTHON")


# ----------------------------------------------------------------------------
# MessagePack written by hand


def _str(s: str, form: str = "fix") -> bytes:
    b = s.encode()
    if form == "fix":
        return bytes([0xA0 | len(b)]) + b
    return b"\xd9" + bytes([len(b)]) + b  # str8


def _uint(x: int, form: str = "short") -> bytes:
    if form == "short":
        return msgpack.packb(x)
    head, fmt = {"u8": (b"\xcc", ">B"), "u16": (b"\xcd", ">H"), "u32": (b"\xce", ">I"), "u64": (b"\xcf", ">Q"),
                 "i8": (b"\xd0", ">b"), "i16": (b"\xd1", ">h"), "i32": (b"\xd2", ">i"), "i64": (b"\xd3", ">q")}[form]
    return head + struct.pack(fmt, x)


def _float(x: float, width: int) -> bytes:
    return b"\xca" + struct.pack(">f", x) if width == 32 else b"\xcb" + struct.pack(">d", x)


def _vec(xs, width: int) -> bytes:
    return bytes([0x90 | len(xs)]) + b"".join(_float(x, width) for x in xs)


def _map(pairs, form: str = "fix") -> bytes:
    n = len(pairs)
    head = bytes([0x80 | n]) if form == "fix" and n < 16 else (b"\xde" + struct.pack(">H", n) if form != "m32"
                                                               else b"\xdf" + struct.pack(">I", n))
    return head + b"".join(k + v for k, v in pairs)


def _fits(x: int, form: str) -> bool:
    lo, hi = {"short": (0, UINT64_MAX), "u8": (0, 255), "u16": (0, 65535), "u32": (0, UINT32_MAX),
              "u64": (0, UINT64_MAX), "i8": (-128, 127), "i16": (-32768, 32767), "i32": (-2**31, 2**31 - 1),
              "i64": (-2**63, 2**63 - 1)}[form]
    return lo <= x <= hi


_EDGES = [0, 1, 127, 128, 255, 256, 65535, 65536, UINT32_MAX, UINT32_MAX + 1, 2**63 - 1, 2**63, UINT64_MAX]


def _int_value(rng: random.Random, lo: int, hi: int) -> int:
    r = rng.random()
    if r < 0.5:
        return rng.randint(lo, hi)
    if r < 0.9:
        return rng.choice([x for x in _EDGES if lo <= x <= hi] + [lo, hi])
    return rng.choice([-1, -128, hi + 1, 2**32, 2**64 - 1])


def _int_bytes(rng: random.Random, x: int) -> bytes:
    forms = [f for f in ("short", "u8", "u16", "u32", "u64", "i8", "i16", "i32", "i64") if _fits(x, f)]
    return _uint(x, rng.choice(forms)) if forms else _uint(0)


def _component(rng: random.Random, lim: float, width: int) -> bytes:
    r = rng.random()
    if r < 0.8:
        return _float(rng.uniform(-lim, lim), width)
    return rng.choice([_float(lim, 64), _float(-lim, 64), _float(math.nextafter(lim, math.inf), 64),
                       _float(float("nan"), width), _float(float("inf"), width), _float(-0.0, width),
                       _float(2 * lim, width), msgpack.packb(3), msgpack.packb(True), msgpack.packb(None)])


def _imu_pairs(rng: random.Random) -> list:
    width = rng.choice([32, 64])  # the firmware sends float32, the Python controllers float64
    kf = "fix" if rng.random() < 0.95 else "str8"
    pairs = [(_str("v", kf), _int_bytes(rng, 1 if rng.random() < 0.95 else rng.choice([0, 2]))),
             (_str("t", kf), _str("imu") if rng.random() < 0.95 else rng.choice([_str("dmp"), _str("imu", "str8"),
                                                                               _str("im"), msgpack.packb(3)])),
             (_str("dev", kf), _int_bytes(rng, _int_value(rng, 0, 255))),
             (_str("seq", kf), _int_bytes(rng, _int_value(rng, 0, UINT32_MAX))),
             (_str("ts", kf), _int_bytes(rng, _int_value(rng, 0, UINT64_MAX)))]
    for key, lim in (("a", AM), ("g", GM)):
        if rng.random() < 0.9:
            v = b"\x93" + b"".join(_component(rng, lim, width) for _ in range(3))
        else:
            v = rng.choice([_vec([0.1, 0.2], width), _vec([0.1] * 4, width), b"\xdc\x00\x03" + _vec([0.1] * 3, width)[1:],
                            msgpack.packb([0.1, 0.2, 0.3]), msgpack.packb("abc"), msgpack.packb(None)])
        pairs.append((_str(key, kf), v))
    if rng.random() < 0.6:
        pairs.append((_str("tx", kf), msgpack.packb(None) if rng.random() < 0.2
                      else _int_bytes(rng, _int_value(rng, 0, UINT64_MAX))))
    if rng.random() < 0.4:
        pairs.append((_str("n", kf), msgpack.packb(None) if rng.random() < 0.2
                      else _int_bytes(rng, _int_value(rng, 1, 65535) if rng.random() < 0.8 else rng.choice([0, 65536]))))
    rng.shuffle(pairs)
    r = rng.random()
    if r < 0.05:
        del pairs[rng.randrange(len(pairs))]  # a key missing
    elif r < 0.10:
        pairs.append(pairs[rng.randrange(len(pairs))])  # a key twice (msgpack keeps the last)
    elif r < 0.15:
        k = rng.randrange(len(pairs))
        pairs.append((pairs[k][0], _int_bytes(rng, 7)))  # a key twice, the second with another value
    elif r < 0.20:
        pairs.insert(rng.randrange(len(pairs) + 1), (_str("note"), msgpack.packb([1, {"x": 2}])))  # an unknown key
    elif r < 0.22:
        pairs.insert(0, (msgpack.packb(7), msgpack.packb(1)))  # an int key
    return pairs


def _outcome(data: bytes):
    """The message (its fields, floats as their bits) or the rejection reason of ``decode(data)``."""
    try:
        m = decode(data)
    except ProtocolError as exc:
        return ("rejected", exc.reason)
    fields = []
    for name in m.__slots__:
        x = getattr(m, name)
        if type(x) is tuple:
            x = tuple((type(c).__name__, c.hex() if type(c) is float else c) for c in x)
        fields.append((name, type(x).__name__, x))
    return (type(m).__name__, tuple(fields))


def _python_outcome(monkeypatch, data: bytes):
    with monkeypatch.context() as mp:
        mp.setattr(codec, "_fast_imu", None)
        return _outcome(data)


@needs_build
def test_compiled_imu_decode_gives_the_pythons_message_or_rejection_on_fuzzed_datagrams(monkeypatch):
    rng = random.Random(20261217)
    taken = accepted = 0
    kinds = set()
    for i in range(6000):
        pairs = _imu_pairs(rng)
        data = _map(pairs, rng.choice(["fix"] * 8 + ["m16", "m32"]))
        r = rng.random()
        if r < 0.06:
            data = data[: rng.randrange(len(data))]  # truncated
        elif r < 0.09:
            data = data + rng.choice([b"\x00", b"\xc0", msgpack.packb({"v": 1})])  # trailing bytes
        fast = codec._fast_imu(data, AM, GM, 1)
        taken += fast is not None
        want = _python_outcome(monkeypatch, data)
        got = _outcome(data)
        assert got == want, (i, data.hex())
        accepted += want[0] == "Imu"
        kinds.add(want[0] if want[0] != "rejected" else want[1])
    # not vacuous: the compiled path took a good share, and the fuzz reached accepted and rejected datagrams
    # (885 of the 1367 the Python accepts: the rest hold int components, duplicated or unknown keys, str8 keys)
    assert taken > 800 and taken > 0.6 * accepted, (taken, accepted)
    assert "Imu" in kinds and {"missing_key", "bad_type", "out_of_range", "bad_msgpack", "non_finite"} <= kinds, kinds


@needs_build
def test_the_firmwares_float32_imu_datagram_is_decoded_compiled_to_msgpacks_doubles():
    # fusion_wire.cpp's layout: v, t, dev, seq, ts, tx, a, g with float32 components
    a, g = (0.1234, -9.80665, 3.5), (0.01, -0.02, 1.5)
    data = _map([(_str("v"), _uint(1)), (_str("t"), _str("imu")), (_str("dev"), _uint(3)), (_str("seq"), _uint(70000)),
                 (_str("ts"), _uint(123456789012, "u64")), (_str("tx"), _uint(123456789999, "u64")),
                 (_str("a"), _vec(a, 32)), (_str("g"), _vec(g, 32))])
    m = codec._fast_imu(data, AM, GM, 1)
    ref = msgpack.unpackb(data, use_list=False)
    assert m == Imu(3, 70000, 123456789012, ref["a"], ref["g"], 123456789999, None)
    assert [x.hex() for x in m.a] == [float(np.float32(x)).hex() for x in a]  # widened exactly, not rounded again


@needs_build
def test_a_valid_imu_datagram_the_compiled_path_does_not_take_is_decoded_by_the_python():
    # integer components and an unknown key: valid, but not the plain case; the Python decodes them
    data = msgpack.packb({"v": 1, "t": "imu", "dev": 1, "seq": 2, "ts": 3, "a": [0, 0, 9], "g": [0.0, 0.0, 0.0],
                          "note": "x"})
    assert codec._fast_imu(data, AM, GM, 1) is None
    assert decode(data) == Imu(1, 2, 3, (0.0, 0.0, 9.0), (0.0, 0.0, 0.0))


@needs_build
def test_compiled_imu_decode_round_trips_what_encode_writes():
    rng = random.Random(7)
    for _ in range(500):
        m = Imu(rng.randint(0, 255), rng.randint(0, UINT32_MAX), rng.randint(0, UINT64_MAX),
                tuple(rng.uniform(-AM, AM) for _ in range(3)), tuple(rng.uniform(-GM, GM) for _ in range(3)),
                rng.choice([None, rng.randint(0, UINT64_MAX)]), rng.choice([None, rng.randint(1, 65535)]))
        assert codec._fast_imu(encode(m), AM, GM, 1) == m


@needs_build
def test_a_compiled_imu_is_the_object_the_class_builds():
    # the decoder fills the dataclass's slots rather than calling it: the same object in every respect
    from fusiond.protocol import _codec

    assert _codec.slots_filled()  # the shipped Imu is a slots dataclass of the seven fields
    m = Imu(3, 70000, 123456789012, (0.5, -9.75, 3.5), (0.01, -0.02, 1.5), None, 4)
    got = codec._fast_imu(encode(m), AM, GM, 1)
    assert type(got) is Imu and got == m and hash(got) == hash(m) and repr(got) == repr(m)
    assert [getattr(got, f) for f in Imu.__match_args__] == [getattr(m, f) for f in Imu.__match_args__]
    got.n = 5  # plain slots, as __init__ leaves them (immutable by contract only)
    assert got.n == 5 and not hasattr(got, "__dict__")


def test_a_message_class_of_another_shape_is_called_rather_than_filled():
    pytest.importorskip("fusiond.protocol._codec")
    from dataclasses import dataclass

    from fusiond.protocol import _codec

    @dataclass(slots=True)
    class Checked:  # a __post_init__ the slots could not stand in for
        dev: int
        seq: int
        ts: int
        a: tuple
        g: tuple
        tx: object = None
        n: object = None

        def __post_init__(self):
            self.n = "checked"

    @dataclass(slots=True)
    class Reordered:  # the decoder's seven fields, another order: positional arguments go to other fields
        seq: int
        dev: int
        ts: int
        a: tuple
        g: tuple
        tx: object = None
        n: object = None

    data = encode(Imu(1, 2, 3, (0.0, 0.0, 9.5), (0.0, 0.0, 0.0)))
    try:
        _codec.init(Checked)
        assert not _codec.slots_filled()
        got = _codec.imu(data, AM, GM, 1)
        assert type(got) is Checked and got.n == "checked"
        _codec.init(Reordered)
        assert not _codec.slots_filled()
        got = _codec.imu(data, AM, GM, 1)
        assert type(got) is Reordered and (got.seq, got.dev) == (1, 2)  # called: Reordered(dev, seq, ...) as before
    finally:
        _codec.init(Imu)
    assert _codec.slots_filled() and type(_codec.imu(data, AM, GM, 1)) is Imu


@needs_build
def test_a_slot_filler_makes_the_object_its_dataclass_makes():
    import gc
    from dataclasses import dataclass, field

    from fusiond.core.poses import PoseEstimate, new_pose

    args = (1, 2, 3, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 2.0), 3, 99, 0.5, 0.1, None)
    a, b = new_pose(*args), PoseEstimate(*args)
    assert new_pose is not PoseEstimate and type(a) is PoseEstimate
    assert a == b and hash(a) == hash(b) and repr(a) == repr(b) and gc.is_tracked(a) == gc.is_tracked(b)
    assert all(getattr(a, f) is getattr(b, f) for f in PoseEstimate.__match_args__)  # the arguments themselves
    assert new_pose(*args[:8]) == PoseEstimate(*args[:8])  # defaults left out: the class is called
    assert new_pose(*args[:8], merged=4).merged == 4  # keywords: the class is called
    with pytest.raises(TypeError):
        new_pose(*args, 5)  # what the class says of a twelfth argument

    @dataclass(slots=True)
    class Post:
        x: int

        def __post_init__(self):
            self.x += 1

    @dataclass(slots=True)
    class Hidden:
        x: int
        y: int = field(init=False, default=7)

    @dataclass(slots=True)
    class Keyword:
        x: int
        y: int = field(kw_only=True, default=2)

    @dataclass
    class NoSlots:
        x: int

    @dataclass(slots=True)
    class Written:
        x: int

        def __init__(self, x):  # written in the class: dataclass keeps it
            self.x = 2 * x

    @dataclass(slots=True, init=False)
    class NoInit:
        x: int

    for cls in (Post, Hidden, Keyword, NoSlots, Written, NoInit, int):  # __init__ does more than store, or no slots
        assert codec.slot_filler(cls) is cls


# ----------------------------------------------------------------------------
# pose encode

_INT_EDGES = [0, 1, 31, 32, 127, 128, 255, 256, 65535, 65536, UINT32_MAX, UINT32_MAX + 1, 2**63 - 1, 2**63,
              UINT64_MAX, -1, -31, -32, -33, -127, -128, -129, -32768, -32769, -2**31, -2**31 - 1, -2**63]


def _pose_args(rng: random.Random):
    def i(lo=0, hi=UINT64_MAX):
        return rng.choice([x for x in _INT_EDGES if lo <= x <= hi]) if rng.random() < 0.4 else rng.randint(lo, hi)

    def f():
        r = rng.random()
        if r < 0.7:
            return rng.uniform(-1e3, 1e3)
        return rng.choice([0.0, -0.0, 1e308, -1e-308, 5e-324, float("inf"), float("nan"), np.float64(1.25),
                           7, -3, 2**70])

    def vec(n):
        v = tuple(f() for _ in range(n))
        r = rng.random()
        return list(v) if r < 0.1 else (v + (9.0,) if r < 0.15 else v)

    opt = (lambda g: None if rng.random() < 0.3 else g())
    return (i(0, 255), i(0, UINT32_MAX), i(), i(0, UINT32_MAX), vec(3), vec(4), vec(3), i(0, 3),
            i(-2**63, 2**63 - 1), opt(f), opt(f), opt(lambda: i(1, 65535)))


def _python_pose(monkeypatch, args) -> bytes:
    with monkeypatch.context() as mp:
        mp.setattr(codec, "_fast_pose", None)
        return encode_pose(*args)


@needs_build
def test_compiled_pose_encode_writes_msgpacks_bytes_for_fuzzed_poses(monkeypatch):
    rng = random.Random(20261218)
    taken = 0
    for k in range(4000):
        args = _pose_args(rng)
        taken += codec._fast_pose(1, *args) is not None
        assert encode_pose(*args) == _python_pose(monkeypatch, args), (k, args)
    assert taken > 3000, taken


@needs_build
def test_a_pose_the_compiled_encoder_does_not_take_is_packed_by_the_python(monkeypatch):
    # numpy float32 components and an array: float() of them is the Python's (the same bytes either way)
    args = (1, 2, 3, 4, np.array([1.0, 2.0, 3.0]), (np.float32(0.5), 0.5, 0.5, 0.5), (0.0, 1.0, 2.0), 3, 180,
            np.float32(0.1), None, None)
    assert codec._fast_pose(1, *args) is None
    assert encode_pose(*args) == _python_pose(monkeypatch, args)
    assert msgpack.unpackb(encode_pose(*args))["p"] == [1.0, 2.0, 3.0]
    with pytest.raises(OverflowError):  # an int beyond 64 bits: the Packer's error, as before
        encode_pose(1, 2, 2**64, 4, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3, 3, 0)
