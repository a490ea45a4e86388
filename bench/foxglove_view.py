#!/usr/bin/env python3
"""What the live view (``fusiond run --foxglove``) costs, in process: the tick-path hooks, the encoding, and the
whole process's CPU with the view off and on, side by side.

1. The tick path: the hooks around ``publish`` (per pose) and ``_admit`` (per datagram), ns over the unwrapped
   calls (medians of repeats).
2. One message of each kind as the view logs it (the Foxglove SDK's classes), with one client subscribed, us
   (medians).
3. The process's CPU, % of one core: a child process runs an event loop fed at the simulator's rates (one
   stylus: a pose every 5 ms, a DMP orientation every 10 ms, a stereo fix every 50 ms) through stand-ins for
   ``publish`` and ``_admit``, for ``--seconds``, with the view off (no view) or on (the view attached, its
   rate ``--view-hz``, one Foxglove client in another process subscribed to every channel).  Off and on run
   at the same time, over the same span (the machine's other load falls on both), ``--repeats`` times; the figures are medians, the main thread (event loop, the view's
   encoding) and the other threads (the SDK's server) apart.  The difference is the view's cost; the whole
   daemon spends about 13-15 % of a core at 1 x 200 Hz (``bench/daemon.py``), so 5 % of it is ~0.7 points.

    python bench/foxglove_view.py [--repeats 5] [--seconds 10] [--view-hz 30] [--fixes all] [--skip-micro]

The live comparison (the whole daemon, view off / on, CPU and lat p99) is ``bench/daemon.py --foxglove``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusiond.core.poses import PoseEstimate  # noqa: E402
from fusiond.protocol.limits import DEFAULT_LIMITS  # noqa: E402
from fusiond.protocol.messages import Dmp, Imu, Pos  # noqa: E402
from fusiond.service.config import FoxgloveConfig  # noqa: E402

T0_US = 1_700_000_000_000_000


def _pose(k: int) -> PoseEstimate:
    ts = T0_US + 5000 * k
    return PoseEstimate(0, k, ts, (1.0 + k * 1e-3, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, ts, 0.3, 0.1)


def _fake_daemon(view_hz: float, fixes: str = "newest"):
    def publish(poses):
        return None

    def admit(data, addr, now):  # the stand-in decodes nothing: the "datagram" is the message
        return data

    return types.SimpleNamespace(limits=DEFAULT_LIMITS, publish=publish, _admit=admit,
                                 status_document=lambda: {"state": "tracking", "ticks": 1, "published": 1},
                                 cfg=types.SimpleNamespace(foxglove=FoxgloveConfig(listen="127.0.0.1:0",
                                                                                   view_hz=view_hz, fixes=fixes)))


# ----------------------------------------------------------------------------
# 3: one side in a child process


def _client_main(url: str, seconds: float) -> None:
    from fusiond.foxglove_ws import messages

    end = time.monotonic() + seconds
    n = 0
    for _ in messages(url, until=lambda: time.monotonic() > end):
        n += 1
    print(n, flush=True)


def _side_main(side: str, seconds: float, view_hz: float, fixes: str) -> None:
    d = _fake_daemon(view_hz, fixes)
    loop = asyncio.new_event_loop()
    view = client = None
    if side == "on":
        from fusiond.service.foxglove_view import LiveView

        view = LiveView(d, d.cfg.foxglove)
        view.attach(loop)
        flush = view.flush

        def timed_flush(now_us=None) -> None:  # the view's own work, this thread's CPU
            t = time.thread_time()
            flush(now_us)
            flush_s[0] += time.thread_time() - t
            flush_s[1] += 1

        view.flush = timed_flush
        client = subprocess.Popen([sys.executable, __file__, "--client", view.url, "--seconds", str(seconds + 4)],
                                  stdout=subprocess.PIPE, text=True)
    flush_s = [0.0, 0]
    k = [0]

    def feed() -> None:  # 200 Hz: a pose per tick, a DMP every 2nd, a stereo fix every 10th
        i = k[0] = k[0] + 1
        now = T0_US + 5000 * i
        d._admit(Imu(0, i, now, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)), None, now)
        if i % 2 == 0:
            d._admit(Dmp(0, i, now, (1.0, 0.0, 0.0, 0.0)), None, now)
        if i % 10 == 0:
            d._admit(Pos(0, i, now, (10.0, 20.0, 30.0)), None, now)
        d.publish([_pose(i)])
        loop.call_at(t_next[0] + 0.005 * i, feed)

    t_next = [loop.time()]
    loop.call_soon(feed)
    loop.run_until_complete(asyncio.sleep(3.0))  # the client connects and subscribes
    flush_s[:] = [0.0, 0]
    c0, m0, w0 = time.process_time(), time.thread_time(), time.monotonic()  # the process; this (main) thread
    loop.run_until_complete(asyncio.sleep(seconds))
    c1, m1, w1 = time.process_time(), time.thread_time(), time.monotonic()
    received = None
    if view is not None:
        view.close()
        received = int(client.communicate(timeout=30)[0].strip() or 0)
    span = w1 - w0
    print(json.dumps({"cpu": 100 * (c1 - c0) / span, "main": 100 * (m1 - m0) / span, "ticks": k[0],
                      "flush": 100 * flush_s[0] / span, "flushes": flush_s[1],
                      "received": received, "logged": None if view is None else view.log.counts}))


# ----------------------------------------------------------------------------
# 1 and 2: in this process


def _per_call_ns(fn, n, *a) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn(*a)
    return (time.perf_counter() - t) / n * 1e9


def _hooks_and_encoding(repeats: int) -> None:
    from fusiond.service.foxglove_view import LiveView

    d = _fake_daemon(50.0)
    publish, admit = d.publish, d._admit
    view = LiveView(d, d.cfg.foxglove)
    view.attach(types.SimpleNamespace(call_later=lambda *a: None))
    poses, n = [_pose(1)], 200_000
    imu = Imu(0, 1, T0_US, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0))
    pub = [_per_call_ns(d.publish, n, poses) - _per_call_ns(publish, n, poses) for _ in range(repeats)]
    adm = [_per_call_ns(d._admit, n, imu, None, 0) - _per_call_ns(admit, n, imu, None, 0) for _ in range(repeats)]
    print(f"1. tick path: publish hook +{statistics.median(pub):.0f} ns per call (one pose), _admit hook "
          f"+{statistics.median(adm):.0f} ns per datagram (medians of {repeats} x {n})")
    client = subprocess.Popen([sys.executable, __file__, "--client", view.url, "--seconds", "60"],
                              stdout=subprocess.DEVNULL)  # another process: no GIL shared with this one
    fl = view.log
    for k in range(100):  # every channel advertised and subscribed
        fl.pose(0, T0_US, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), 0.3, 0.1, 0, None, T0_US)
        fl.stereo(0, T0_US, (1.0, 2.0, 3.0), T0_US)
        fl.dmp(0, T0_US, (1.0, 0.0, 0.0, 0.0), T0_US)
        fl.scene(T0_US, T0_US)
        time.sleep(0.03)
    ch = fl._channel("/stylus/0/pose", "PoseInFrameChannel")
    with_sinks = ch.has_sinks()

    cases = [("pose + sigma", lambda: fl.pose(0, T0_US, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), 0.3, 0.1, 0, None,
                                              T0_US)),
             ("stereo", lambda: fl.stereo(0, T0_US, (1.0, 2.0, 3.0), T0_US)),
             ("dmp", lambda: fl.dmp(0, T0_US, (1.0, 0.0, 0.0, 0.0), T0_US)),
             ("scene", lambda: fl.scene(T0_US, T0_US))]
    out = []
    for name, fn in cases:
        us = []
        for _ in range(repeats):
            t = time.thread_time()  # this thread's CPU (the SDK's own threads apart)
            for _ in range(200):
                fn()
            us.append((time.thread_time() - t) / 200 * 1e6)
            time.sleep(0.05)  # let the server drain
        out.append(f"{name} {statistics.median(us):.1f}")
    client.kill()
    client.wait()
    view.close()
    print(f"2. one message, this thread's CPU, logged with {'one client subscribed' if with_sinks else 'NO client subscribed'}, us "
          f"(medians of {repeats} x 200): " + ", ".join(out))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=10.0, help="measured span of each side's run, s")
    ap.add_argument("--view-hz", type=float, default=FoxgloveConfig().view_hz)
    ap.add_argument("--fixes", choices=("newest", "all"), default=FoxgloveConfig().fixes)
    ap.add_argument("--skip-micro", action="store_true", help="only the process CPU, view off / on (3.)")
    ap.add_argument("--side", choices=("off", "on"), help=argparse.SUPPRESS)
    ap.add_argument("--client", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.client:
        _client_main(args.client, args.seconds)
        return 0
    if args.side:
        _side_main(args.side, args.seconds, args.view_hz, args.fixes)
        return 0
    if not args.skip_micro:
        _hooks_and_encoding(args.repeats)
    rows: dict[str, list] = {"off": [], "on": []}
    for r in range(args.repeats):
        # both sides at once, over the same span: the machine's other load falls on both alike
        procs = {side: subprocess.Popen([sys.executable, __file__, "--side", side, "--seconds", str(args.seconds),
                                         "--view-hz", str(args.view_hz), "--fixes", args.fixes],
                                        stdout=subprocess.PIPE, text=True) for side in ("off", "on")}
        for side, proc in procs.items():
            out, _ = proc.communicate()
            if proc.returncode:
                raise SystemExit(f"the {side} side failed ({proc.returncode})")
            rows[side].append(json.loads(out.strip().splitlines()[-1]))
        for side in ("off", "on"):
            x = rows[side][-1]
            print(f"   run {r + 1} view {side:<3} cpu {x['cpu']:5.2f} % (main thread {x['main']:5.2f}, other threads "
                  f"{x['cpu'] - x['main']:5.2f})" + (f"; the view's flushes {x['flush']:.2f} ({x['flushes']} of them), the "
                                                    f"client received {x['received']}" if side == "on" else ""),
                  flush=True)
    med = {s: {k: statistics.median(x[k] for x in v) for k in ("cpu", "main")} for s, v in rows.items()}
    off, on = med["off"], med["on"]
    diff = statistics.median(a["cpu"] - b["cpu"] for a, b in zip(rows["on"], rows["off"]))
    print(f"3. process CPU, % of one core, medians of {args.repeats} x {args.seconds:.0f} s, one stylus at 200 Hz, "
          f"view at {args.view_hz:g} Hz, fixes {args.fixes}: off {off['cpu']:.2f} (main {off['main']:.2f}), on {on['cpu']:.2f} "
          f"(main {on['main']:.2f}, other threads {on['cpu'] - on['main']:.2f}): the view costs "
          f"{on['cpu'] - off['cpu']:+.2f} points (main thread {on['main'] - off['main']:+.2f}; median of the runs' "
          f"differences {diff:+.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
