#!/usr/bin/env python3
"""What the live view (``fusiond run --foxglove``) costs: the daemon's side (the tick path's hooks, the feed) and the
view's own process (the Foxglove SDK, the messages), and both processes' CPU with the view off and on, side by side.

The view runs in a process of its own (``fusiond.service.foxglove_view`` feeds ``fusiond.service.view_process``):

1. The tick path: ``Daemon.publish`` (one pose) and ``Daemon._admit`` (one DMP datagram) with the view's hooks
   (a store, a comparison) over the same calls with the view off, ns (medians of repeats); and one frame as the
   daemon forwards it once a view period (a pose, the newest fixes, one ``send``), us of this thread's CPU: with the
   pose encoded in the frame (nobody subscribed) and with the bytes published to a subscriber reused.
2. The view's process: one frame logged to the Foxglove SDK (decode, the SDK's message classes, one client
   subscribed in another process), us of this thread's CPU (medians).
3. The processes' CPU, % of one core: a child process stands for the daemon (a real ``Daemon``, not started: its own
   ``_admit`` and ``publish``, no subscriber) fed at the simulator's rates (one stylus: a pose every 5 ms, a DMP
   orientation every 10 ms, a stereo fix every 50 ms) for ``--seconds``, with the view off, or on (its process
   started as the daemon starts it, at ``--view-hz``, one Foxglove client in another process subscribed to every
   channel).  Off and on run at the same time, over the same span (the machine's other load falls on both),
   ``--repeats`` times; the figures are medians: the daemon's process (its main thread apart) and, beside it,
   the view's process, which the lab PC pays too.  The whole daemon spends about 13-17 % of a core at 1 x 200 Hz
   (``bench/daemon.py``), so 5 % of it is ~0.8 points.

    python bench/foxglove_view.py [--repeats 5] [--seconds 10] [--view-hz 30] [--fixes all] [--skip-micro]

The live comparison (the whole daemon, view off / on, CPU and lat p99) is ``bench/daemon.py --foxglove``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusiond.core.poses import PoseEstimate  # noqa: E402
from fusiond.protocol.codec import encode  # noqa: E402
from fusiond.protocol.messages import Dmp, Imu, Pos  # noqa: E402
from fusiond.service.config import DaemonConfig, FoxgloveConfig  # noqa: E402

T0_US = 1_700_000_000_000_000
ADDR = ("127.0.0.1", 40000)
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _pose(k: int, now: int) -> PoseEstimate:
    return PoseEstimate(0, k, now, (1.0 + k * 1e-3, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, now, 0.3, 0.1)


def _daemon(view_hz: float, fixes: str = "newest"):
    """A real Daemon, not started (no socket: no subscriber, nothing recorded), and the view's config."""
    from fusiond.service.daemon import Daemon

    cfg = DaemonConfig()
    d = Daemon(cfg, engine_factory=lambda c: (None, {}), env={})
    return d, FoxgloveConfig(listen="127.0.0.1:0", view_hz=view_hz, fixes=fixes)


def _cpu_s(pid: int) -> float:
    """utime + stime of ``pid``, s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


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
    from fusiond.service.foxglove_view import LiveView

    d, vcfg = _daemon(view_hz, fixes)
    loop = asyncio.new_event_loop()
    view = client = None
    if side == "on":
        view = LiveView(d, vcfg)
        view.start(loop)
        d.view = view
        end = time.monotonic() + 20
        while view.url is None and time.monotonic() < end:
            loop.run_until_complete(asyncio.sleep(0.01))
        if view.url is None:
            raise SystemExit(f"the view did not start: {view.status()}")
        client = subprocess.Popen([sys.executable, __file__, "--client", view.url, "--seconds", str(seconds + 4)],
                                  stdout=subprocess.PIPE, text=True)
    k = [0]
    imu, dmp, pos = ([encode(m(i)) for i in range(1, 4001)] for m in (
        lambda i: Imu(0, i, T0_US, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)), lambda i: Dmp(0, i, T0_US, (1.0, 0.0, 0.0, 0.0)),
        lambda i: Pos(0, i, T0_US, (10.0, 20.0, 30.0))))

    def feed() -> None:  # 200 Hz: a pose per tick, a DMP every 2nd, a stereo fix every 10th
        i = k[0] = k[0] + 1
        now = time.time_ns() // 1000
        j = i % 4000
        d._admit(imu[j], ADDR, now)
        if i % 2 == 0:
            d._admit(dmp[j], ADDR, now)
        if i % 10 == 0:
            d._admit(pos[j], ADDR, now)
        d.publish([_pose(i, now)])
        loop.call_at(t_next[0] + 0.005 * i, feed)

    t_next = [loop.time()]
    loop.call_soon(feed)
    loop.run_until_complete(asyncio.sleep(3.0))  # the client connects and subscribes
    pid = None if view is None else view.proc.pid
    c0, m0, w0 = time.process_time(), time.thread_time(), time.monotonic()  # the process; this (main) thread
    v0 = _cpu_s(pid) if pid else 0.0
    loop.run_until_complete(asyncio.sleep(seconds))
    c1, m1, w1 = time.process_time(), time.thread_time(), time.monotonic()
    v1 = _cpu_s(pid) if pid else 0.0
    received = counts = None
    if view is not None:
        counts = dict(view.counts)
        loop.run_until_complete(view.stop())
        received = int(client.communicate(timeout=30)[0].strip() or 0)
    span = w1 - w0
    print(json.dumps({"cpu": 100 * (c1 - c0) / span, "main": 100 * (m1 - m0) / span, "ticks": k[0],
                      "view": 100 * (v1 - v0) / span, "received": received, "counts": counts}))


# ----------------------------------------------------------------------------
# 1 and 2: in this process


def _per_call_ns(fn, n, *a) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn(*a)
    return (time.perf_counter() - t) / n * 1e9


def _tick_path(repeats: int) -> None:
    from fusiond.core.poses import pose_datagram
    from fusiond.service.foxglove_view import LiveView

    n = 100_000
    d, vcfg = _daemon(20.0)
    view = LiveView(d, vcfg)
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    view.feed(ours)
    view.period_us, view.due_us = 1 << 62, 1 << 61  # never due here: the per-call hooks alone
    poses = [_pose(1, T0_US)]
    dmp = encode(Dmp(0, 1, T0_US, (1.0, 0.0, 0.0, 0.0)))
    pub, adm = [], []
    for _ in range(repeats):
        d.view = None
        p_off, a_off = _per_call_ns(d.publish, n, poses), _per_call_ns(d._admit, n, dmp, ADDR, T0_US)
        d.view = view
        p_on, a_on = _per_call_ns(d.publish, n, poses), _per_call_ns(d._admit, n, dmp, ADDR, T0_US)
        pub.append(p_on - p_off)
        adm.append(a_on - a_off)
    msg = d._decode(dmp)
    published = pose_datagram(poses[0], 1, 100)
    fwd: dict = {None: [], published: []}
    for _ in range(repeats):
        for data, us in fwd.items():  # the pose encoded in the frame (nobody subscribed), or its published bytes
            t = time.thread_time()
            for i in range(2000):
                view.latest[0] = (poses[0], data)
                view.fix("dmp", msg, dmp, T0_US)
                view.forward(T0_US)
                if i % 100 == 99:
                    while True:  # keep the feed from filling (the view's process reads it)
                        try:
                            theirs.recv(1 << 17, socket.MSG_DONTWAIT)
                        except BlockingIOError:
                            break
            us.append((time.thread_time() - t) / 2000 * 1e6)
    ours.close()
    theirs.close()
    enc, reused = (statistics.median(v) for v in fwd.values())
    print(f"1. tick path, the view's hooks: publish +{statistics.median(pub):.0f} ns per call (one pose), _admit "
          f"+{statistics.median(adm):.0f} ns per DMP datagram (medians of {repeats} x {n}); one frame forwarded (a pose, "
          f"a fix, one send) {enc:.1f} us of this thread's CPU with the pose encoded in it (nobody subscribed), "
          f"{reused:.1f} us with its published bytes reused (a subscriber), once a view period")


def _view_process_frames(repeats: int) -> None:
    """The view's process's work per frame, here in this process (the same code): decode, the SDK's messages."""
    import foxglove

    from fusiond.core.poses import pose_datagram
    from fusiond.foxglove_log import _NOBODY, FoxgloveLog
    from fusiond.service.view_process import DMP, POS, POSE, TICK, ViewSink, record

    ctx = foxglove.Context()
    fl = FoxgloveLog(ctx, ((-100.0, -100.0, 0.0), (100.0, 100.0, 200.0)))
    server = foxglove.start_server(name="bench", host="127.0.0.1", port=0, context=ctx)
    client = subprocess.Popen([sys.executable, __file__, "--client", f"ws://127.0.0.1:{server.port}", "--seconds", "60"],
                              stdout=subprocess.DEVNULL)  # another process: no GIL shared with this one
    sink = ViewSink(fl, 20.0)

    def frame(fixes: bool) -> bytes:
        now = time.time_ns() // 1000
        parts = [record(TICK, now), record(POSE, now, pose_datagram(_pose(1, now), 1, 100))]
        if fixes:
            parts += [record(DMP, now, encode(Dmp(0, 1, now, (1.0, 0.0, 0.0, 0.0)))),
                      record(POS, now, encode(Pos(0, 1, now, (10.0, 20.0, 30.0))))]
        return b"".join(parts)

    for _ in range(100):  # every channel advertised and subscribed
        sink.frame(frame(True))
        time.sleep(0.03)
    with_sinks = fl._channel("/stylus/0/pose", "PoseInFrameChannel") is not _NOBODY
    out = []
    for name, fixes in (("a pose (+ sigma)", False), ("a pose, a DMP orientation, a stereo fix", True)):
        us = []
        for _ in range(repeats):
            t = time.thread_time()
            for _ in range(200):
                sink.frame(frame(fixes))
            us.append((time.thread_time() - t) / 200 * 1e6)
            time.sleep(0.05)  # let the server drain
        out.append(f"{name} {statistics.median(us):.0f}")
    client.kill()
    client.wait()
    server.stop()
    fl.close()
    print(f"2. the view's process, one frame logged (scene every 2nd), this thread's CPU, "
          f"{'one client subscribed' if with_sinks else 'NO client subscribed'}, us (medians of {repeats} x 200): "
          + ", ".join(out))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=10.0, help="measured span of each side's run, s")
    ap.add_argument("--view-hz", type=float, default=FoxgloveConfig().view_hz)
    ap.add_argument("--fixes", choices=("newest", "all"), default=FoxgloveConfig().fixes)
    ap.add_argument("--skip-micro", action="store_true", help="only the processes' CPU, view off / on (3.)")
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
        _tick_path(args.repeats)
        _view_process_frames(args.repeats)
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
            print(f"   run {r + 1} view {side:<3} the daemon's process {x['cpu']:5.2f} % (main thread {x['main']:5.2f}, "
                  f"other threads {x['cpu'] - x['main']:5.2f})" + (
                      f"; the view's process {x['view']:5.2f} %, frames {x['counts']['frames']} (dropped "
                      f"{x['counts']['dropped']}), the client received {x['received']}" if side == "on" else ""),
                  flush=True)
    med = {s: {k: statistics.median(x[k] for x in v) for k in ("cpu", "main", "view")} for s, v in rows.items()}
    off, on = med["off"], med["on"]
    diff = statistics.median(a["cpu"] - b["cpu"] for a, b in zip(rows["on"], rows["off"]))
    print(f"3. CPU, % of one core, medians of {args.repeats} x {args.seconds:.0f} s, one stylus at 200 Hz, view at "
          f"{args.view_hz:g} Hz, fixes {args.fixes}: the daemon's process off {off['cpu']:.2f} (main {off['main']:.2f}), "
          f"on {on['cpu']:.2f} (main {on['main']:.2f}): the view costs it {on['cpu'] - off['cpu']:+.2f} points (main "
          f"thread {on['main'] - off['main']:+.2f}; median of the runs' differences {diff:+.2f}); the view's own "
          f"process beside it {on['view']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
