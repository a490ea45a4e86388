"""Protocol v1 codec: round trips, total decoding (ProtocolError or a message), every rejection reason.

Hypothesis runs derandomized (fixed seed) with about 10,900 examples in all (7 x 600 + 800 + 2 x 2800 + 300).
"""

from __future__ import annotations

import dataclasses
import math
import random

import msgpack
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from fusiond.protocol.codec import decode, encode, to_dict
from fusiond.protocol.limits import DEFAULT_LIMITS, MAX_DATAGRAM, REASONS, UINT32_MAX, UINT64_MAX, Limits, ProtocolError
from fusiond.protocol.messages import Ack, Dmp, Imu, Pos, Pose, Sub, Unsub, quat_to_ypr_deg

MESSAGE_TYPES = (Imu, Dmp, Pos, Pose, Sub, Unsub, Ack)


def _settings(n: int) -> settings:
    return settings(
        max_examples=n,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


# ----------------------------------------------------------------------------
# strategies of valid messages

devs = st.integers(0, 255)
seqs = st.integers(0, UINT32_MAX)
times = st.integers(0, UINT64_MAX)
opt_times = st.none() | times
L = DEFAULT_LIMITS


def _bounded(limit: float):
    return st.floats(-limit, limit, allow_nan=False) | st.integers(-int(limit), int(limit))


def _vec3(limit: float):
    return st.tuples(_bounded(limit), _bounded(limit), _bounded(limit))


@st.composite
def unit_quats(draw):
    """Unit quaternions (w, x, y, z), normalised from a non-degenerate draw."""
    c = draw(st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4))
    norm = math.sqrt(sum(x * x for x in c))
    if norm < 1e-3:
        return (1.0, 0.0, 0.0, 0.0)
    return tuple(x / norm for x in c)


workspace_points = st.tuples(
    *(st.floats(lo, hi, allow_nan=False) for lo, hi in zip(L.workspace_min, L.workspace_max))
)
finite = st.floats(allow_nan=False, allow_infinity=False)

imus = st.builds(Imu, devs, seqs, times, _vec3(L.accel_max), _vec3(L.gyro_max), opt_times)
dmps = st.builds(Dmp, devs, seqs, times, unit_quats(), opt_times)
poss = st.builds(
    Pos,
    devs,
    seqs,
    times,
    st.none() | workspace_points,
    opt_times,
    st.none() | st.floats(0.0, 1e6, allow_nan=False),
    st.none() | st.integers(0, 255),
)
poses = st.builds(
    Pose,
    devs,
    seqs,
    times,
    seqs,
    st.tuples(finite, finite, finite),
    unit_quats(),
    st.tuples(finite, finite, finite),
    st.integers(0, 3),
    st.integers(-(2**63), 2**63 - 1),
    opt_times,
)
subs = st.builds(Sub, st.none() | devs, st.none() | seqs, opt_times, opt_times)
unsubs = st.builds(Unsub, st.none() | devs, st.none() | seqs, opt_times, opt_times)
acks = st.builds(Ack, st.integers(0, 3600), st.none() | devs, st.none() | seqs, opt_times, opt_times)
messages = st.one_of(imus, dmps, poss, poses, subs, unsubs, acks)

# Any value MessagePack can carry (for mutation fuzzing).
scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), UINT64_MAX)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=8)
)
any_values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=4) | st.integers(-5, 5), inner, max_size=4),
    max_leaves=12,
)


# ----------------------------------------------------------------------------
# round trips

KNOWN_KEYS = {"v", "t", "dev", "seq", "ts", "tx", "a", "g", "q", "p", "e", "n", "imu_seq", "ypr", "m", "lat", "lease_s",
              "ps", "qs", "ov", "ck"}


@pytest.mark.parametrize(
    "strategy",
    [imus, dmps, poss, poses, subs, unsubs, acks],
    ids=["imu", "dmp", "pos", "pose", "sub", "unsub", "ack"],
)
def test_valid_message_of_every_type_survives_encode_decode(strategy):
    @_settings(600)
    @given(strategy)
    def check(msg):
        data = encode(msg)
        assert len(data) <= MAX_DATAGRAM
        out = decode(data)
        assert type(out) is type(msg)
        assert out == msg
        # decoding is a fixed point: re-encoding the decoded message decodes to it again
        assert decode(encode(out)) == out

    check()


@_settings(800)
@given(messages, st.dictionaries(st.text(min_size=1, max_size=6), any_values, min_size=1, max_size=4))
def test_unknown_extra_keys_are_ignored(msg, extra):
    d = to_dict(msg)
    for k, v in extra.items():
        if k not in KNOWN_KEYS:
            d[k] = v
    data = msgpack.packb(d, use_bin_type=True)
    if len(data) > MAX_DATAGRAM:
        return
    assert decode(data) == msg


# ----------------------------------------------------------------------------
# total decoding: a message or a ProtocolError with a known reason, nothing else


def _decode_or_reason(data: bytes, in_hypothesis: bool = False):
    """decode(data), or the reason of its ProtocolError; any other exception fails the test."""
    try:
        msg = decode(data)
    except ProtocolError as exc:
        assert exc.reason in REASONS, exc.reason
        if in_hypothesis:
            event(exc.reason)  # shown by --hypothesis-show-statistics
        return exc.reason
    assert isinstance(msg, MESSAGE_TYPES)
    # whatever decodes is a valid message: it encodes and decodes back to itself
    assert decode(encode(msg)) == msg
    return msg


@_settings(2800)
@given(st.binary(max_size=MAX_DATAGRAM + 40))
def test_random_bytes_decode_or_raise_protocol_error(data):
    _decode_or_reason(data, in_hypothesis=True)


@st.composite
def mutated_datagrams(draw):
    """A valid message's map with keys deleted, retyped, renamed or added; sometimes packed oddly."""
    d = to_dict(draw(messages))
    keys = sorted(d)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["delete", "replace", "replace", "rename", "add", "near"]))
        key = draw(st.sampled_from(keys))
        if op == "delete":
            d.pop(key, None)
        elif op == "replace":
            d[key] = draw(any_values)
        elif op == "rename":
            if key in d:
                d[key + draw(st.sampled_from(["_", "X", ""]))] = d.pop(key)
        elif op == "add":
            d[draw(st.text(max_size=5))] = draw(any_values)
        else:  # a value near the edge of the valid range
            d[key] = draw(
                st.sampled_from([-1, 256, UINT32_MAX + 1, 2**63, UINT64_MAX, 1e308, -1e308, math.nan, math.inf])
            )
    form = draw(st.sampled_from(["map", "map", "map", "array", "padded", "trailing"]))
    if form == "array":
        return msgpack.packb(list(d.values()), use_bin_type=True)
    data = msgpack.packb(d, use_bin_type=True)
    if form == "padded":
        d["pad"] = b"\x00" * draw(st.integers(0, MAX_DATAGRAM))
        data = msgpack.packb(d, use_bin_type=True)
    elif form == "trailing":
        data += draw(st.binary(min_size=1, max_size=3))
    return data


@_settings(2800)
@given(mutated_datagrams())
def test_mutated_maps_decode_or_raise_protocol_error(data):
    _decode_or_reason(data, in_hypothesis=True)


def test_seeded_structured_fuzz_reaches_every_rejection_reason():
    """A plain seeded fuzzer over mutated valid maps: every reason of REASONS shows up."""
    rng = random.Random(20240611)
    bases = [
        to_dict(Imu(1, 2, 3, (0.0, 0.0, 9.8), (0.1, 0.0, 0.0), 4)),
        to_dict(Dmp(1, 2, 3, (1.0, 0.0, 0.0, 0.0))),
        to_dict(Pos(0, 5, 6, (1.0, 2.0, 3.0), e=0.2, n=2)),
        to_dict(Pose(0, 1, 2, 3, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 3, 120)),
        to_dict(Sub(None, 1)),
        to_dict(Ack()),
    ]
    values = [None, True, -1, 0, 1, 2, 256, 2**40, UINT64_MAX, -(2**63), 0.5, 1e9, math.nan, -math.inf,
              "imu", "x", b"\x01", [], [1.0, 2.0], [1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0], [math.nan] * 3,
              ["a", 1, 2], {"a": 1}]
    seen: dict[str, int] = {}
    for _ in range(4000):
        d = dict(rng.choice(bases))
        for _ in range(rng.randint(1, 2)):
            key = rng.choice(sorted(d))
            op = rng.random()
            if op < 0.2:
                del d[key]
            else:
                d[key] = rng.choice(values)
        r = rng.random()
        if r < 0.05:
            data = msgpack.packb(list(d.values()))
        elif r < 0.10:
            data = msgpack.packb(d)[: rng.randint(0, 5)] + b"\xc1"
        elif r < 0.13:
            data = msgpack.packb(d) + b"\x00" * (MAX_DATAGRAM + 1)
        else:
            data = msgpack.packb(d)
        out = _decode_or_reason(data)
        if isinstance(out, str):
            seen[out] = seen.get(out, 0) + 1
    assert set(seen) == set(REASONS), f"reasons never reached: {set(REASONS) - set(seen)}"


# ----------------------------------------------------------------------------
# one concrete datagram per reason


def _pack(d) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


IMU_OK = {"v": 1, "t": "imu", "dev": 0, "seq": 1, "ts": 10, "a": [0.0, 0.0, 9.81], "g": [0.0, 0.0, 0.0]}

REASON_EXAMPLES = {
    "bad_msgpack": b"\xc1",  # 0xc1 is never used in MessagePack
    "not_a_map": _pack([1, "imu", 0]),
    "bad_version": _pack({**IMU_OK, "v": 2}),
    "unknown_type": _pack({**IMU_OK, "t": "gps"}),
    "missing_key": _pack({k: v for k, v in IMU_OK.items() if k != "g"}),
    "bad_type": _pack({**IMU_OK, "seq": "1"}),
    "non_finite": _pack({**IMU_OK, "a": [0.0, math.nan, 9.81]}),
    "out_of_range": _pack({**IMU_OK, "a": [0.0, 0.0, 200.0]}),  # > 16 g
    "too_large": _pack({**IMU_OK, "pad": "x" * MAX_DATAGRAM}),
}


def test_every_reason_has_an_example():
    assert set(REASON_EXAMPLES) == set(REASONS)


@pytest.mark.parametrize("reason", sorted(REASON_EXAMPLES))
def test_concrete_datagram_is_rejected_with_its_reason(reason):
    with pytest.raises(ProtocolError) as info:
        decode(REASON_EXAMPLES[reason])
    assert info.value.reason == reason
    assert str(info.value).startswith(reason)


@pytest.mark.parametrize(
    "datagram, reason",
    [
        (b"", "bad_msgpack"),
        (_pack(IMU_OK) + b"\x00", "bad_msgpack"),  # trailing bytes
        (_pack({**IMU_OK, "dev": 256}), "out_of_range"),
        (_pack({**IMU_OK, "dev": None}), "bad_type"),
        (_pack({**IMU_OK, "seq": True}), "bad_type"),  # booleans are not integers
        (_pack({**IMU_OK, "seq": UINT32_MAX + 1}), "out_of_range"),
        (_pack({**IMU_OK, "ts": -1}), "out_of_range"),
        (_pack({**IMU_OK, "tx": 1.5}), "bad_type"),
        (_pack({**IMU_OK, "a": [0.0, 0.0]}), "bad_type"),
        (_pack({**IMU_OK, "g": [0.0, 0.0, 40.0]}), "out_of_range"),  # > 2000 deg/s
        (_pack({**IMU_OK, "g": [0.0, 0.0, math.inf]}), "non_finite"),
        (_pack({**IMU_OK, "v": "1"}), "bad_type"),
        (_pack({k: v for k, v in IMU_OK.items() if k != "v"}), "missing_key"),
        (_pack({**IMU_OK, "t": 3}), "bad_type"),
        (_pack({"v": 1, "t": "dmp", "dev": 0, "seq": 0, "ts": 0, "q": [1.0, 0.1, 0.0, 0.0]}), "out_of_range"),
        (_pack({"v": 1, "t": "pos", "dev": 0, "seq": 0, "ts": 0}), "missing_key"),
        (_pack({"v": 1, "t": "pos", "dev": 0, "seq": 0, "ts": 0, "p": [0.0, 0.0, 5000.0]}), "out_of_range"),
        (_pack({"v": 1, "t": "pos", "dev": 0, "seq": 0, "ts": 0, "p": None, "e": -0.5}), "out_of_range"),
        (_pack({"v": 1, "t": "pose", "dev": 0, "seq": 0, "ts": 0, "imu_seq": 0, "p": [0, 0, 0],
                "q": [1, 0, 0, 0], "ypr": [0, 0, 0], "m": 4, "lat": 0}), "out_of_range"),
        (_pack({"v": 1, "t": "sub"}), "missing_key"),
        (_pack({"v": 1, "t": "sub", "dev": "all"}), "bad_type"),
        (_pack({"v": 1, "t": "ack"}), "missing_key"),
        (b"\x00" * (MAX_DATAGRAM + 1), "too_large"),
    ],
)
def test_edge_datagram_is_rejected_with_the_expected_reason(datagram, reason):
    with pytest.raises(ProtocolError) as info:
        decode(datagram)
    assert info.value.reason == reason


def test_nil_position_and_minimal_client_messages_decode():
    assert decode(_pack({"v": 1, "t": "pos", "dev": 3, "seq": 9, "ts": 5, "p": None})) == Pos(3, 9, 5, None)
    assert decode(_pack({"v": 1, "t": "ack", "lease_s": 5})) == Ack(5)  # the reference ack has no seq/ts
    assert decode(_pack({"v": 1, "t": "sub", "dev": None})) == Sub(None)
    assert decode(_pack({"v": 1, "t": "unsub"})) == Unsub()


def test_integer_components_decode_as_floats():
    m = decode(_pack({**IMU_OK, "a": [0, 0, 10], "g": [1, 0, 0]}))
    assert m.a == (0.0, 0.0, 10.0) and all(type(c) is float for c in m.a + m.g)


def test_custom_limits_narrow_the_workspace():
    data = encode(Pos(0, 0, 0, (50.0, 0.0, 0.0)))
    assert decode(data).p == (50.0, 0.0, 0.0)
    narrow = Limits(workspace_min=(-20.0, -20.0, -20.0), workspace_max=(20.0, 20.0, 20.0))
    with pytest.raises(ProtocolError) as info:
        decode(data, narrow)
    assert info.value.reason == "out_of_range"


def test_largest_possible_message_fits_one_datagram():
    # every field at its widest MessagePack encoding (uint64/int64 ints, float64 numbers)
    widest = Pose(255, UINT32_MAX, UINT64_MAX, UINT32_MAX, (1e300,) * 3, (0.5, 0.5, 0.5, 0.5), (-1e300,) * 3, 3,
                  -(2**63), UINT64_MAX)
    data = encode(widest)
    assert len(data) < MAX_DATAGRAM
    assert decode(data) == widest


def test_encode_rejects_what_is_not_a_message():
    with pytest.raises(TypeError, match="not a protocol message"):
        encode({"v": 1, "t": "imu"})


# ----------------------------------------------------------------------------
# Euler angles


@pytest.mark.filterwarnings("ignore:Gimbal lock")
@_settings(300)
@given(unit_quats())
def test_quat_to_ypr_matches_scipy_intrinsic_zyx(q):
    from scipy.spatial.transform import Rotation

    w, x, y, z = q
    yaw, pitch, roll = quat_to_ypr_deg(q)
    ref = Rotation.from_quat([x, y, z, w]).as_euler("ZYX", degrees=True)
    if abs(abs(ref[1]) - 90.0) < 1.0:  # gimbal lock: yaw and roll are not unique
        assert pitch == pytest.approx(ref[1], abs=1e-3)
        return
    r1 = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True)
    r2 = Rotation.from_quat([x, y, z, w])
    assert (r1.inv() * r2).magnitude() < 1e-6


def test_pose_sigma_keys_are_optional_and_round_trip():
    from fusiond.protocol.codec import decode, encode
    from fusiond.protocol.limits import ProtocolError
    from fusiond.protocol.messages import Pose

    p = Pose(1, 7, 1_700_000_000_000_000, 42, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1, 250,
             None, 0.21, 0.012)
    back = decode(encode(p))
    assert back.p_sigma == pytest.approx(0.21) and back.q_sigma == pytest.approx(0.012)
    bare = decode(encode(dataclasses.replace(p, p_sigma=None, q_sigma=None)))
    assert bare.p_sigma is None and bare.q_sigma is None  # a v1 pose without them is still a pose
    import msgpack

    d = msgpack.unpackb(encode(p))
    d["ps"] = -0.1
    with pytest.raises(ProtocolError) as exc:
        decode(msgpack.packb(d))
    assert exc.value.reason == "out_of_range"


@pytest.mark.parametrize("value, reason", [(0, "out_of_range"), (65536, "out_of_range"), (2.5, "bad_type"),
                                           ("3", "bad_type")])
def test_merged_sample_keys_round_trip_and_a_bad_one_is_rejected_by_name(value, reason):
    """``n`` on imu (samples a merged one stands for) and ``ov`` on pose (the overload flag) are optional keys."""
    from fusiond.protocol.codec import decode, encode
    from fusiond.protocol.limits import ProtocolError
    from fusiond.protocol.messages import Imu, Pose

    imu = Imu(1, 9, 1_000_000, (0.0, 0.0, 9.8), (0.0, 0.1, 0.0), None, 7)
    pose = Pose(1, 7, 1_700_000_000_000_000, 9, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, 250,
                None, None, None, 7)
    assert decode(encode(imu)).n == 7 and decode(encode(pose)).ov == 7
    assert decode(encode(dataclasses.replace(imu, n=None))).n is None  # absent: one sample
    for msg, key in ((imu, "n"), (pose, "ov")):
        d = msgpack.unpackb(encode(msg))
        d[key] = value
        with pytest.raises(ProtocolError) as exc:
            decode(msgpack.packb(d))
        assert exc.value.reason == reason


# -- the hot-path shortcuts give what the general path gives ---------------------------------------


@pytest.mark.parametrize("extra", [{}, {"tx": 99}, {"n": 3}, {"tx": 5, "n": 1}])
def test_imu_fast_path_decodes_what_the_checked_path_decodes(extra):
    from fusiond.protocol.codec import _imu_checked
    d = {"v": 1, "t": "imu", "dev": 2, "seq": 7, "ts": 123456, "a": (0.1, -0.2, 9.8), "g": (0.01, 0.0, -3.0), **extra}
    data = msgpack.packb(d)
    assert decode(data) == _imu_checked(msgpack.unpackb(data, use_list=False), DEFAULT_LIMITS)


@pytest.mark.parametrize("bad, reason", [
    ({"a": (float("nan"), 0.0, 9.8)}, "non_finite"),
    ({"a": (float("inf"), 0.0, 9.8)}, "non_finite"),
    ({"a": (1e6, 0.0, 9.8)}, "out_of_range"),
    ({"g": (0.0, 0.0)}, "bad_type"),
    ({"a": (1, 0, 9)}, None),  # integers are numbers: accepted by the checked path
    ({"seq": -1}, "out_of_range"),
    ({"dev": 256}, "out_of_range"),
    ({"n": 0}, "out_of_range"),
    ({"tx": "x"}, "bad_type"),
])
def test_imu_outside_the_fast_path_gets_the_checked_paths_answer(bad, reason):
    d = {"v": 1, "t": "imu", "dev": 2, "seq": 7, "ts": 123456, "a": (0.1, -0.2, 9.8), "g": (0.01, 0.0, -3.0)}
    d.update(bad)
    data = msgpack.packb(d)
    if reason is None:
        m = decode(data)
        assert m.a == (1.0, 0.0, 9.0) and all(type(c) is float for c in m.a)
    else:
        with pytest.raises(ProtocolError) as ei:
            decode(data)
        assert ei.value.reason == reason


@pytest.mark.parametrize("ps, qs, ov", [(None, None, None), (0.25, 0.1, None), (0.3, None, 4)])
def test_pose_datagram_is_the_bytes_of_the_pose_message(ps, qs, ov):
    import numpy as np

    from fusiond.core.poses import PoseEstimate, pose_datagram, pose_message
    pe = PoseEstimate(3, 41, 987654, (1.0, np.float64(2.5), 3), (1.0, 0.0, 0.0, 0.0), (10.0, -5.0, 0.5), 3, 900000,
                      ps, qs, ov)
    assert pose_datagram(pe, 12, 321) == encode(pose_message(pe, 12, 321))


_POSE = {"v": 1, "t": "pose", "dev": 2, "seq": 7, "ts": 1_700_000_000_000_000, "imu_seq": 9, "p": (1.0, -2.0, 30.5),
         "q": (1.0, 0.0, 0.0, 0.0), "ypr": (10.0, -5.0, 0.25), "m": 3, "lat": 412}


@pytest.mark.parametrize("extra", [{}, {"tx": 99}, {"ps": 0.3, "qs": 0.05}, {"ov": 3}, {"lat": -5, "ps": 0.0}])
def test_pose_fast_path_decodes_what_the_checked_path_decodes(extra):
    from fusiond.protocol.codec import _pose_checked
    data = msgpack.packb({**_POSE, **extra})
    got = decode(data)
    assert got == _pose_checked(msgpack.unpackb(data, use_list=False), DEFAULT_LIMITS)
    assert got.p == (1.0, -2.0, 30.5) and got.p_sigma == extra.get("ps")


@pytest.mark.parametrize("bad, reason", [
    ({"p": (float("nan"), 0.0, 1.0)}, "non_finite"),
    ({"ypr": (float("inf"), 0.0, 1.0)}, "non_finite"),
    ({"q": (0.9, 0.0, 0.0, 0.0)}, "out_of_range"),
    ({"q": (1.0, 0.0, 0.0)}, "bad_type"),
    ({"ps": -0.1}, "out_of_range"),
    ({"qs": float("nan")}, "non_finite"),
    ({"ps": 1}, None),  # an integer is a number: accepted by the checked path
    ({"p": (1, 2, 3)}, None),
    ({"m": 4}, "out_of_range"),
    ({"lat": 2**63}, "out_of_range"),
    ({"ov": 0}, "out_of_range"),
    ({"imu_seq": "x"}, "bad_type"),
])
def test_pose_outside_the_fast_path_gets_the_checked_paths_answer(bad, reason):
    from fusiond.protocol.codec import _pose_checked
    from fusiond.protocol.limits import ProtocolError
    data = msgpack.packb({**_POSE, **bad})
    if reason is None:
        assert decode(data) == _pose_checked(msgpack.unpackb(data, use_list=False), DEFAULT_LIMITS)
    else:
        with pytest.raises(ProtocolError) as exc:
            decode(data)
        assert exc.value.reason == reason
