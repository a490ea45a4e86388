#!/usr/bin/env python3
"""Generation speed of the simulator: ``python bench/simulator.py [--repeat N]``.

Prints the median wall time of :func:`fusiond.sim.simulate` for 60 s of one stylus at
200 Hz and for 4 styluses x 1 kHz x 30 s (real time is 60 s and 30 s respectively).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusiond.sim import SimConfig, simulate  # noqa: E402

CASES = (("1 stylus x 200 Hz x 60 s", 1, 200.0, 60.0), ("4 styluses x 1 kHz x 30 s", 4, 1000.0, 30.0))


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print one line per case."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=3, help="runs per case (default 3)")
    args = ap.parse_args(argv)
    for name, styluses, rate, duration in CASES:
        cfg = SimConfig(imu_rate_hz=rate)
        times, n = [], 0
        for r in range(args.repeat):
            t = time.perf_counter()
            s = simulate(r, duration, styluses, cfg)
            times.append(time.perf_counter() - t)
            n = len(s.datagrams) + len(s.truth)
        med = statistics.median(times)
        print(f"{name}: median {med:.2f} s over {args.repeat} runs ({n} datagrams incl. truth, "
              f"{n / med / 1e3:.0f} k/s, {duration / med:.0f}x real time)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
