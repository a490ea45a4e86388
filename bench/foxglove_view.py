"""What the live view (``fusiond run --foxglove``) costs the daemon, in process: medians of repeats.

- the tick path: the wrappers around ``publish`` (per pose) and ``_admit`` (per datagram), ns over the
  unwrapped calls;
- the view timer on the event loop: one ``flush`` (every 20 ms at 50 Hz) with a stylus at 200 / 100 / 20 Hz
  (4 poses, 2 DMP, 1 stereo fix per flush, the scene every 5th, the status once a second), us, with one
  Foxglove client subscribed to every channel; and its share of one core.

    python bench/foxglove_view.py [--repeats 7]

The live comparison (whole daemon, view off / on, CPU and lat p99) is ``bench/daemon.py --foxglove``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusiond.core.poses import PoseEstimate  # noqa: E402
from fusiond.protocol import DEFAULT_LIMITS, Dmp, Imu, Pos  # noqa: E402
from fusiond.service.config import FoxgloveConfig  # noqa: E402


def _client(url: str, stop: threading.Event, got: list) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
        sid = 0
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            except ConnectionClosed:
                return
            if isinstance(frame, str):
                op = json.loads(frame)
                if op.get("op") == "advertise":
                    subs = []
                    for ch in op["channels"]:
                        sid += 1
                        subs.append({"id": sid, "channelId": ch["id"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                got.append(len(frame))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    from fusiond.service.foxglove_view import LiveView

    pos = Pos(0, 1, 1_700_000_000_000_000, (10.0, 20.0, 30.0))
    dmp = Dmp(0, 1, 1_700_000_000_000_000, (1.0, 0.0, 0.0, 0.0))

    def publish(poses):
        return None

    imu = Imu(0, 1, 1_700_000_000_000_000, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0))

    def admit(data, addr, now):  # the bulk of the ingest: IMU datagrams (a fix costs one list append more)
        return imu

    daemon = types.SimpleNamespace(limits=DEFAULT_LIMITS, publish=publish, _admit=admit,
                                   status_document=lambda: {"state": "tracking", "ticks": 1, "published": 1},
                                   cfg=types.SimpleNamespace(foxglove=FoxgloveConfig(listen="127.0.0.1:0")))
    view = LiveView(daemon, daemon.cfg.foxglove)
    loop = types.SimpleNamespace(call_later=lambda *a: None)
    view.attach(loop)
    pe = PoseEstimate(0, 1, 1_700_000_000_000_000, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0,
                      1_700_000_000_000_000, 0.3, 0.1)
    poses = [pe]
    n = 200_000

    def per_call_ns(fn, *a) -> float:
        t = time.perf_counter()
        for _ in range(n):
            fn(*a)
        return (time.perf_counter() - t) / n * 1e9

    pub = [per_call_ns(daemon.publish, poses) - per_call_ns(publish, poses) for _ in range(args.repeats)]
    adm = [per_call_ns(daemon._admit, b"", None, 0) - per_call_ns(admit, b"", None, 0) for _ in range(args.repeats)]
    t = time.perf_counter()
    for k in range(50):
        view.fixes += [(dmp, 0), (dmp, 0), (pos, 0)]
        for _ in range(4):
            daemon.publish(poses)
        view.flush()
    idle_us = (time.perf_counter() - t) / 50 * 1e6  # no client: channels without sinks build nothing
    stop, got = threading.Event(), []
    th = threading.Thread(target=_client, args=(view.url, stop, got), daemon=True)
    th.start()
    for k in range(60):  # let every channel be advertised and subscribed
        daemon.publish(poses)
        view.fixes += [(pos, 0), (dmp, 0)]
        view.flush()
        time.sleep(0.02)
    flush_us = []
    for r in range(args.repeats):
        ts = []
        for k in range(50):
            for _ in range(4):
                daemon.publish(poses)
            view.fixes += [(dmp, 0), (dmp, 0), (pos, 0)]
            t = time.perf_counter()
            view.flush()
            ts.append((time.perf_counter() - t) * 1e6)
            time.sleep(0.02)
        flush_us.append(statistics.median(ts))
    stop.set()
    th.join(2)
    view.close()
    med_flush = statistics.median(flush_us)
    print(f"tick path: publish wrapper +{statistics.median(pub):.0f} ns per call (one pose), "
          f"_admit wrapper +{statistics.median(adm):.0f} ns per datagram (medians of {args.repeats} x {n})")
    print(f"view timer, no client connected: flush {idle_us:.0f} us per 20 ms")
    print(f"view timer, one client: flush median {med_flush:.0f} us (repeats {min(flush_us):.0f}-{max(flush_us):.0f}) per 20 ms, "
          f"{med_flush * 50 / 1e4:.2f} % of one core at 50 Hz; the client received {len(got)} messages")
    return 0


if __name__ == "__main__":
    sys.exit(main())
