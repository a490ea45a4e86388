"""Benchmark of the protocol v1 codec: decode and encode cost per message, per type.

Run: ``.venv/bin/python bench/codec.py [--repeats R] [--batch N]``.

Each repeat times ``N`` back-to-back calls with ``time.perf_counter_ns`` and
divides by ``N``; the script prints, per message type, the datagram size and
the median and 90th percentile over the repeats of that per-call cost.  The
target is a median decode under 10 us for a datagram of about 200 bytes (the
daemon decodes up to ~4,000 datagrams/s per stylus set on a shared core).
The machine is shared, so the p90 shows how noisy the figures are.

Last, the daemon's two per-tick calls (an imu decode, a pose encode with ``encode_pose``) are
timed with the compiled codec (``fusiond/protocol/_codec.c``) and without it (the Python it
falls back to), in alternating repeats, with their ratio.
"""

from __future__ import annotations

import argparse
import gc
import platform
import statistics
import sys
import time

import msgpack

from fusiond.protocol import codec
from fusiond.protocol.codec import decode, encode, encode_pose, to_dict
from fusiond.protocol.messages import Ack, Dmp, Imu, Pos, Pose, Sub

TARGET_US = 10.0
TARGET_BYTES = 200  # the target is stated for a datagram of about this size

MESSAGES = {
    "imu": Imu(1, 123456, 1_700_000_000_123_456, (0.0312, -0.1187, 9.8043), (0.0012, -0.0213, 0.3141), 1_700_000_000_124_001),
    "dmp": Dmp(1, 61728, 1_700_000_000_120_000, (0.9238795, 0.0, 0.3826834, 0.0), 1_700_000_000_125_000),
    "pos": Pos(1, 12345, 1_700_000_000_100_000, (12.25, -3.5, 140.125), 1_700_000_000_140_000, 0.21, 3),
    "pos_nil": Pos(1, 12346, 1_700_000_000_150_000, None, 1_700_000_000_190_000),
    "pose": Pose(
        1, 123456, 1_700_000_000_123_456, 123456, (12.25, -3.5, 140.125), (0.9238795, 0.0, 0.3826834, 0.0),
        (0.0, 45.0, 0.0), 3, 180, 1_700_000_000_123_700,
    ),
    "sub": Sub(None, 7, 1_700_000_000_000_000),
    "ack": Ack(),
}


def _imu_200_bytes() -> bytes:
    """An imu datagram padded with an unknown optional key to about 200 bytes."""
    d = to_dict(MESSAGES["imu"])
    base = len(msgpack.packb(d))
    d["note"] = "x" * max(0, TARGET_BYTES - base - 8)
    return msgpack.packb(d, use_bin_type=True)


def _time_per_call(fn, arg, batch: int) -> float:
    """Mean cost of one call in us over ``batch`` calls."""
    t0 = time.perf_counter_ns()
    for _ in range(batch):
        fn(arg)
    return (time.perf_counter_ns() - t0) / batch / 1000.0


def _p90(xs: list[float]) -> float:
    return statistics.quantiles(xs, n=10, method="inclusive")[-1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15, help="timed repeats per case (default 15)")
    ap.add_argument("--batch", type=int, default=5000, help="calls per repeat (default 5000)")
    args = ap.parse_args(argv)

    cases: list[tuple[str, bytes, object]] = [(name, encode(m), m) for name, m in MESSAGES.items()]
    cases.append(("imu+pad", _imu_200_bytes(), None))

    print(f"fusiond codec benchmark  python {platform.python_version()}  msgpack {msgpack.version}")
    print(f"{args.repeats} repeats x {args.batch} calls; cost per call in us\n")
    print(f"{'message':<9} {'bytes':>5}  {'decode med':>10} {'p90':>7}  {'encode med':>10} {'p90':>7}")
    gc_was = gc.isenabled()
    gc.disable()
    results = {}
    try:
        for name, data, msg in cases:
            assert decode(data) is not None
            _time_per_call(decode, data, 200)  # warm up
            dec = [_time_per_call(decode, data, args.batch) for _ in range(args.repeats)]
            if msg is not None:
                enc = [_time_per_call(encode, msg, args.batch) for _ in range(args.repeats)]
                enc_s = f"{statistics.median(enc):>10.2f} {_p90(enc):>7.2f}"
            else:
                enc_s = f"{'-':>10} {'-':>7}"
            results[name] = (len(data), statistics.median(dec))
            print(f"{name:<9} {len(data):>5}  {statistics.median(dec):>10.2f} {_p90(dec):>7.2f}  {enc_s}")
    finally:
        if gc_was:
            gc.enable()

    _compiled_vs_python(args)

    # the target cases: every datagram of about TARGET_BYTES (150-250 bytes)
    near = {n: r for n, r in results.items() if 0.75 * TARGET_BYTES <= r[0] <= 1.25 * TARGET_BYTES}
    met = all(med < TARGET_US for _, med in near.values())
    detail = ", ".join(f"{n} ({size} B) {med:.2f} us" for n, (size, med) in near.items())
    worst = max(m for _, m in results.values())
    print(
        f"\ntarget: median decode of a ~{TARGET_BYTES}-byte datagram under {TARGET_US:g} us: "
        f"{'MET' if met else 'NOT MET'} ({detail}; slowest type {worst:.2f} us)"
    )
    return 0 if met else 1


def _compiled_vs_python(args) -> None:
    """The per-tick pair with the compiled fast paths and with the Python alone, alternating repeats."""
    if codec._fast_imu is None:
        print("\ncompiled codec: not built (fusiond/protocol/_codec.c): the Python alone")
        return
    imu = encode(MESSAGES["imu"])
    pose = (1, 123456, 1_700_000_000_123_456, 123456, (12.25, -3.5, 140.125), (0.9238795, 0.0, 0.3826834, 0.0),
            (0.0, 45.0, 0.0), 3, 180, 0.31, 0.12, None)
    fast = (codec._fast_imu, codec._fast_pose)
    cost = {"compiled": ([], []), "python": ([], [])}
    gc.disable()
    try:
        for _ in range(args.repeats):
            for side in ("compiled", "python"):
                codec._fast_imu, codec._fast_pose = fast if side == "compiled" else (None, None)
                cost[side][0].append(_time_per_call(decode, imu, args.batch))
                cost[side][1].append(_time_per_call(lambda a: encode_pose(*a), pose, args.batch))
    finally:
        codec._fast_imu, codec._fast_pose = fast
        gc.enable()
    print(f"\nthe daemon's per-tick pair (median us, {args.repeats} alternating repeats):")
    for k, what in enumerate(("imu decode", "pose encode")):
        c, p = statistics.median(cost["compiled"][k]), statistics.median(cost["python"][k])
        print(f"  {what:<12} compiled {c:6.2f}   python {p:6.2f}   python / compiled {p / c:5.1f}x")


if __name__ == "__main__":
    sys.exit(main())
