"""The C client's pose decoder (clients/c/fusiond_client.h): nanoseconds per decode, medians of repeats.

Builds clients/c/fuzz_decode.c with -O2 and times ``fdc_decode_pose`` on a typical pose datagram (with
``ps``/``qs``) in a loop of N decodes, R times; prints the median and the spread, and the ratio to the
target (2 us) and to the Python codec's decode of the same bytes.

    python bench/c_client.py [--n 200000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import struct
import subprocess
import sys
import tempfile
import timeit
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusiond.protocol.codec import decode, encode_pose  # noqa: E402

TARGET_NS = 2000.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200_000, help="decodes per repeat")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    data = encode_pose(1, 123456, 1_700_000_000_123_456, 654321, (12.5, -40.25, 101.0),
                       (0.9990482, 0.0436194, 0.0, 0.0), (0.0, 0.0, 5.0), 3, 412, ps=0.21, qs=0.12)
    with tempfile.TemporaryDirectory() as tmp:
        exe = Path(tmp) / "fuzz_decode"
        subprocess.run(["gcc", "-std=c99", "-O2", "-o", str(exe), str(ROOT / "clients/c/fuzz_decode.c"), "-lm"],
                       check=True)
        frame = struct.pack("<I", len(data)) + data
        ns = [float(subprocess.run([str(exe), "--bench", str(args.n)], input=frame, capture_output=True,
                                   check=True).stdout) for _ in range(args.repeats)]
    py_ns = [t / 20_000 * 1e9 for t in timeit.repeat(lambda: decode(data), number=20_000, repeat=args.repeats)]
    med, py_med = statistics.median(ns), statistics.median(py_ns)
    print(f"pose datagram: {len(data)} bytes")
    print(f"C fdc_decode_pose: median {med:.0f} ns (min {min(ns):.0f}, max {max(ns):.0f}) over {args.repeats} x "
          f"{args.n}; target {TARGET_NS:.0f} ns: {med / TARGET_NS:.3f} of it")
    print(f"Python fusiond.protocol.codec.decode: median {py_med:.0f} ns; C is {py_med / med:.0f}x faster")
    return 0 if med <= TARGET_NS else 1


if __name__ == "__main__":
    sys.exit(main())
