#!/usr/bin/env python3
"""Cost of the fusion core per datagram, back to back and paced as the live daemon sees it.

The live daemon sleeps between datagrams (5 ms between IMU samples at 200 Hz)
and wakes to cold caches; a replay loop runs the same code back to back.  This
script runs one simulated session (default ``FusionConfig``, or ``--set`` overrides; the
filter needs no models, the cascade the shipped ones) through the daemon's own path,
:class:`fusiond.core.driver.Driver` (the datagram's bytes decoded, classified and ingested, then
``settle``), twice: as fast as possible, and paced at the datagrams' arrival times (sleeping in
between, as the daemon does), and prints the median and p99 of decode + ingest per stream and of the
``settle`` calls that had deferred work to do; and the IMU datagram's p99 in this thread's CPU time (what
the tick costs without the machine's other load), with the filter's rewinds and the ticks they ran again.

Usage::

    .venv/bin/python bench/core_pacing.py                  # 20 s, seed 7
    .venv/bin/python bench/core_pacing.py --duration 10 --seed 3
    .venv/bin/python bench/core_pacing.py --rate 1000 --set rewind_dmp=false   # a 1 kHz IMU, a FusionConfig override
    # the core's instructions (deterministic, unlike its time on a shared VM): one pass minus none
    valgrind --tool=callgrind --callgrind-out-file=cg.1 .venv/bin/python bench/core_pacing.py --passes 1
    valgrind --tool=callgrind --callgrind-out-file=cg.0 .venv/bin/python bench/core_pacing.py --passes 0
    # the IMU tick's cost against the wait before it: paced at 0, 10 %, 30 % and 100 % of the real gaps,
    # busy-waiting (the thread never sleeps), the phases apart
    .venv/bin/python bench/core_pacing.py --gaps 0 0.1 0.3 1

``--gaps`` separates two things a paced run mixes: what the machine does to a thread that sleeps (the
virtual CPU idles, the host runs others) and what it does to the caches meanwhile.  The thread
busy-waits between datagrams, so it never sleeps; a tick that still costs more after a longer wait
pays for its working set being evicted meanwhile (on a shared VM, most likely by the host's other
tenants), and the three phases (decode, the tick's first stage ``Tracker.begin``, ``run_ticks``
with the pose) show whether that cost sits in one place or is spread over the whole path.  The scales run in the order given,
then again in reverse, and each is reported as the median over its two passes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusiond.core.cells import load_cells  # noqa: E402
from fusiond.core.driver import Driver  # noqa: E402
from fusiond.core.fusion import Fusion, FusionConfig  # noqa: E402
from fusiond.sim import simulate  # noqa: E402

STREAMS = ("imu", "dmp", "pos")
CONFIG = FusionConfig()  # main() applies --set


def run(items, cells, paced: bool) -> dict:
    """Per-stream decode + ingest times and settle-with-work times (us) of one pass.

    ``items`` are ``(stream, datagram bytes, arrival_us)`` in arrival order.
    """
    fusion = Fusion(CONFIG, cells)
    driver = Driver(fusion)
    times = {s: [] for s in STREAMS}
    times["settle (with work)"] = []
    cpu = []  # per IMU datagram: decode + ingest in this thread's CPU time, us (the machine's other load left out)
    clock, tclock = time.perf_counter_ns, time.thread_time_ns
    t_start = time.perf_counter()
    first = items[0][2]
    for stream, data, arrival in items:
        if paced:
            lag = (arrival - first) / 1e6 - (time.perf_counter() - t_start)
            if lag > 0:
                time.sleep(lag)
        c0, t0 = tclock(), clock()
        msg = driver.admit(data)
        if msg is not None:
            driver.ingest([(msg, arrival)])
        t1 = clock()
        if stream == "imu":
            cpu.append((tclock() - c0) / 1e3)
        work = any(tr.work for tr in (fusion.tracker(d) for d in fusion.devs))
        driver.settle()
        t2 = clock()
        times[stream].append((t1 - t0) / 1e3)
        if work:
            times["settle (with work)"].append((t2 - t1) / 1e3)
    refused = {k: v for k, v in driver.rejected.items() if v}
    if refused:  # a simulated session should decode whole; say so rather than time a shorter run
        print(f"  (the driver refused datagrams: {refused})")
    times["imu CPU"] = cpu
    # the filter's rewinds (the deferred fix work): how many, and the ticks they ran again
    tls = [tr.engine.tl.counts for tr in (fusion.tracker(d) for d in fusion.devs) if hasattr(tr.engine, "tl")]
    times["rewinds"] = (sum(c["rewinds"] for c in tls), sum(c["rewound_ticks"] for c in tls)) if tls else None
    return times


def gap_profile(items, scales) -> dict:
    """Per gap scale: median (us) of each phase of an IMU datagram, paced at ``scale`` x the real gaps, busy-waiting.

    Phases: ``decode`` (:meth:`Driver.admit`), ``begin`` (``Tracker.begin``), ``run_ticks`` (the tick's other
    stages and its pose), ``total``; ``Fusion.ingest`` does the last two for one IMU message.  Each scale runs
    twice (in the given order, then reversed: a drift of the machine over the run falls on both ends) and the
    two passes' medians are averaged.
    """
    from fusiond.core.tracker import TICK, run_ticks
    from fusiond.protocol.messages import Imu

    clock = time.perf_counter_ns
    first = items[0][2]
    out = {s: [] for s in scales}
    for scale in list(scales) + list(reversed(scales)):
        fusion = Fusion(CONFIG, None)
        driver = Driver(fusion)
        phases = {"decode": [], "begin": [], "run_ticks": [], "total": []}
        t_start = time.perf_counter()
        for _stream, data, arrival in items:
            due = t_start + (arrival - first) / 1e6 * scale
            while time.perf_counter() < due:  # busy: the thread never sleeps
                pass
            c0 = clock()
            msg = driver.admit(data)
            c1 = clock()
            if type(msg) is Imu:
                tr = fusion.tracker(msg.dev)
                started = tr.begin(msg, arrival, [])
                c2 = clock()
                if started == TICK:
                    run_ticks([tr])
                c3 = clock()
                for k, v in (("decode", c1 - c0), ("begin", c2 - c1), ("run_ticks", c3 - c2), ("total", c3 - c0)):
                    phases[k].append(v / 1e3)
            elif msg is not None:
                fusion.ingest(msg, arrival)
            driver.settle()
        out[scale].append({k: float(np.median(v)) for k, v in phases.items()})
    return {s: {k: float(np.mean([p[k] for p in passes])) for k in passes[0]} for s, passes in out.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="session length, s")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--model", default=None, help="model directory (default: the shipped models)")
    ap.add_argument("--rate", type=int, default=200, help="IMU rate, Hz")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="FusionConfig overrides (JSON values)")
    ap.add_argument("--passes", type=int, default=None, metavar="N",
                    help="only run N back-to-back passes, untimed and silent: for an instruction count, e.g. "
                         "valgrind --tool=callgrind with N = 1 and N = 0 (the difference is the core's N passes)")
    ap.add_argument("--gaps", type=float, nargs="+", default=None, metavar="SCALE",
                    help="only the gap profile: the IMU tick's phases paced at these fractions of the real gaps, "
                         "busy-waiting (the filter; see the module docstring)")
    args = ap.parse_args(argv)
    import dataclasses
    import json

    global CONFIG
    CONFIG = dataclasses.replace(FusionConfig(), **{k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.set)})
    from fusiond.sim import SimConfig

    sess = simulate(seed=args.seed, duration_s=args.duration, config=SimConfig(imu_rate_hz=args.rate))
    items = [(d.stream, d.data, d.arrival_us) for d in session_datagrams(sess)]
    cells = load_cells(args.model) if CONFIG.estimator != "filter" or CONFIG.residual_cells else None
    if args.gaps is not None:
        if cells is not None:
            raise SystemExit("--gaps times the filter's path (no cells): drop the estimator / residual overrides")
        if any(g < 0 for g in args.gaps):
            raise SystemExit("--gaps: scales must be >= 0 (0: back to back)")
        run(items[:2000], cells, paced=False)  # warm-up
        print(f"IMU datagram phases (median us) against the wait before it, {args.rate} Hz, busy-waiting:")
        print(f"  {'gap scale':>9} {'mean gap':>9} {'decode':>7} {'begin':>7} {'run_ticks':>9} {'total':>7}")
        gap_ms = (items[-1][2] - items[0][2]) / 1e3 / max(len(items) - 1, 1)
        for scale, ph in gap_profile(items, args.gaps).items():
            print(f"  {scale:>9g} {scale * gap_ms:>7.2f}ms {ph['decode']:>7.0f} {ph['begin']:>7.0f} "
                  f"{ph['run_ticks']:>9.0f} {ph['total']:>7.0f}")
        return 0
    if args.passes is not None:
        for _ in range(args.passes):
            run(items, cells, paced=False)
        return 0
    run(items[:2000], cells, paced=False)  # warm-up
    for paced in (False, True):
        times = run(items, cells, paced)
        print("paced at arrival times (sleeping between datagrams):" if paced else "back to back:")
        total = 0.0
        cpu, rewinds = times.pop("imu CPU"), times.pop("rewinds")
        for k, v in times.items():
            if v:
                v = np.asarray(v)
                total += v.sum()
                print(f"  {k:<20} {v.size:6d} calls  median {np.median(v):6.0f} us  p99 {np.percentile(v, 99):6.0f} us  "
                      f"mean {v.mean():6.0f} us")
        # the core's share of one core over the session: what it adds to the daemon's CPU
        print(f"  core total {total / 1e3:.0f} ms over a {args.duration:g} s session: {100 * total / 1e6 / args.duration:.1f} % "
              "of one core")
        c = np.asarray(cpu)
        print(f"  imu, this thread's CPU time: median {np.median(c):6.0f} us  p99 {np.percentile(c, 99):6.0f} us  "
              f"(total {c.sum() / 1e3:.0f} ms)")
        if rewinds:
            print(f"  rewinds {rewinds[0]}, ticks run again {rewinds[1]}")
    return 0


def session_datagrams(sess):
    """The sensor datagrams of a simulated session, in arrival order."""
    return sorted((d for d in sess.datagrams if d.stream in STREAMS), key=lambda d: d.arrival_us)


if __name__ == "__main__":
    raise SystemExit(main())
