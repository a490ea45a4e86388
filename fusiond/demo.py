"""``fusiond demo`` (and ``make demo``): the whole chain on one machine, on loopback.

simulated controllers  --UDP-->  fusiond run (a real subprocess)  --UDP-->  a subscribing client (this process)

The simulator runs in a thread at real-time pace and keeps its ground truth;
the client subscribes with ``sub`` (renewing the lease every second), receives
the ``pose`` datagrams, and prints a live line every second: pose rate,
latency (``lat``), position and orientation error against the simulator's
truth.  At the end it prints a summary, the daemon's status document, and
writes a figure (``out/demo.png``: fused track, stereo fixes and truth).

Orientation errors are shown after removing the constant rotation offset
between the DMP's frame and the truth (mounting misalignment and yaw
reference: no fusion of these sensors can observe them; see
:mod:`fusiond.metrics`).
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from fusiond import protocol
from fusiond.client import sub_datagram


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of simulated session (default 20)")
    parser.add_argument("--seed", type=int, default=7, help="simulator seed (default 7; models never saw it)")
    parser.add_argument("--styluses", type=int, default=1, help="number of simulated styluses (default 1)")
    parser.add_argument("--model", default=None, help="model directory (default: shipped models/)")
    parser.add_argument("--figure", default="out/demo.png", help="where to write the summary figure")
    parser.add_argument("--no-figure", action="store_true", help="do not write the figure")
    parser.add_argument("--foxglove", default="127.0.0.1:8765", metavar="[HOST:]PORT",
                        help="serve the live view (Foxglove WebSocket) here when the SDK is installed; 'off': not")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _read_status(path: str) -> dict | None:
    """The daemon's status document, or None while it does not answer (one client: fusiond status)."""
    from fusiond.service.status_cli import StatusUnavailable, query

    try:
        return query(path, timeout_s=0.5)
    except StatusUnavailable:
        return None


class _Simulator(threading.Thread):
    """Sends a simulated session to the daemon at real-time pace and keeps the truth."""

    def __init__(self, seed: int, duration_s: float, styluses: int, ingest: tuple[str, int]):
        super().__init__(daemon=True, name="simulator")
        self.seed, self.duration_s, self.styluses, self.ingest = seed, duration_s, styluses, ingest
        self.truth: dict[tuple[int, int], tuple] = {}  # (dev, imu_seq) -> (ts, p, q)
        self.fixes: list[tuple[int, int, tuple]] = []  # (dev, ts_local, p) stereo fixes, for the figure
        self.sent = {"imu": 0, "dmp": 0, "pos": 0}
        self.stop_event = threading.Event()
        self.t0_us = 0

    def run(self) -> None:
        from fusiond.sim import iter_datagrams

        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.t0_us = time.time_ns() // 1000 + 200_000
        for d in iter_datagrams(self.seed, styluses=self.styluses, t0_us=self.t0_us, duration_s=self.duration_s):
            if self.stop_event.is_set():
                break
            if d.stream == "truth":
                r = msgpack.unpackb(d.data)
                self.truth[(r["dev"], r["imu_seq"])] = (r["ts"], tuple(r["p"]), tuple(r["q"]))
                continue
            lag = d.arrival_us / 1e6 - time.time()
            if lag > 0:
                time.sleep(lag)
            sock.sendto(d.data, self.ingest)
            self.sent[d.stream] += 1
            if d.stream == "pos":
                msg = protocol.decode(d.data)
                if msg.p is not None:
                    self.fixes.append((msg.dev, d.arrival_us, msg.p))
        sock.close()


class _Client:
    """A subscribing pose client: ``sub`` every second, collects ``pose`` datagrams."""

    def __init__(self, publish: tuple[str, int]):
        self.publish = publish
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.poses: list[protocol.Pose] = []
        self.acked = False
        self.ck = None  # the daemon's return-address cookie, echoed in every sub
        self.last_sub = 0.0

    def pump(self, until: float) -> None:
        while time.monotonic() < until:
            now = time.monotonic()
            if now - self.last_sub >= 1.0:
                self.sock.sendto(sub_datagram(None, self.ck), self.publish)
                self.last_sub = now
            try:
                data, _ = self.sock.recvfrom(2048)
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                continue
            try:
                msg = protocol.decode(data)
            except protocol.ProtocolError:
                continue
            if isinstance(msg, protocol.Pose):
                self.poses.append(msg)
            elif isinstance(msg, protocol.Ack):
                self.acked = msg.lease_s > 0
                if msg.ck is not None:
                    self.ck = msg.ck
                    if not self.acked:
                        self.last_sub = 0.0  # a cookie challenge: echo it at once

    def close(self) -> None:
        try:
            self.sock.sendto(protocol.encode(protocol.Unsub()), self.publish)
        finally:
            self.sock.close()


class _Scorer:
    """Errors of received poses against the simulator's truth, matched by (dev, imu_seq).

    The constant rotation between the DMP's frame and the truth is estimated
    once per stylus, from its first :data:`ALIGN_POSES` matched poses, and then
    held fixed, so the live line cannot hide a slowly growing error.
    """

    ALIGN_POSES = 400  # 2 s at 200 Hz

    def __init__(self, truth: dict):
        self.truth = truth
        self.offset: dict = {}

    def errors(self, poses: list[protocol.Pose]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position error norms (mm), orientation error angles (deg, offset removed) and ts of matched poses."""
        from fusiond.metrics import rotation_offset, rotations

        rows = [(p, self.truth[(p.dev, p.imu_seq)]) for p in poses if (p.dev, p.imu_seq) in self.truth]
        if not rows:
            return np.zeros(0), np.zeros(0), np.zeros(0)
        dev = np.array([r[0].dev for r in rows])
        est_p = np.array([r[0].p for r in rows])
        est_q = np.array([r[0].q for r in rows])
        ref_p = np.array([r[1][1] for r in rows])
        ref_q = np.array([r[1][2] for r in rows])
        pe = np.linalg.norm(est_p - ref_p, axis=1)
        oe = np.full(len(rows), np.nan)
        for d in np.unique(dev):
            sel = dev == d
            if d not in self.offset:
                if sel.sum() < self.ALIGN_POSES:
                    continue
                self.offset[d] = rotation_offset(est_q[sel][: self.ALIGN_POSES], ref_q[sel][: self.ALIGN_POSES])
            rel = (self.offset[d] * rotations(ref_q[sel])).inv() * rotations(est_q[sel])
            oe[sel] = np.degrees(rel.magnitude())
        return pe, oe, np.array([r[0].ts for r in rows])


def _figure(path: str, client: _Client, sim: _Simulator) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    poses = [p for p in client.poses if p.dev == 0]
    if not poses:
        return
    t0 = poses[0].ts
    t = np.array([(p.ts - t0) / 1e6 for p in poses])
    fused = np.array([p.p for p in poses])
    keys = [(0, p.imu_seq) for p in poses]
    tr = np.array([sim.truth[k][1] if k in sim.truth else (np.nan,) * 3 for k in keys])
    fixes = [(ts, p) for dev, ts, p in sim.fixes if dev == 0]
    fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    for i, name in enumerate("xyz"):
        ax = axes[i]
        ax.plot(t, tr[:, i], color="0.6", lw=3, label="truth")
        ax.plot(t, fused[:, i], color="C0", lw=1, label="fusiond 200 Hz")
        if fixes:
            ft = np.array([(ts - t0) / 1e6 for ts, _ in fixes])
            fp = np.array([p[i] for _, p in fixes])
            ax.plot(ft, fp, ".", color="C3", ms=4, label="stereo fixes (at arrival)")
        ax.set_ylabel(f"{name} (mm)")
    axes[0].legend(loc="upper right", fontsize=8)
    pe, oe, ts = _Scorer(sim.truth).errors(poses)
    axes[3].plot((ts - t0) / 1e6, pe, color="C0", lw=0.8, label="|position error| (mm)")
    ax2 = axes[3].twinx()
    ax2.plot((ts - t0) / 1e6, oe, color="C2", lw=0.8, label="orientation error (deg)")
    axes[3].set_ylabel("mm")
    ax2.set_ylabel("deg")
    axes[3].set_xlabel("time (s)")
    axes[3].legend(loc="upper left", fontsize=8)
    ax2.legend(loc="upper right", fontsize=8)
    fig.suptitle("fusiond demo: simulated stylus 0 against its ground truth")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _view_listen(arg: str) -> str | None:
    """The ``--foxglove`` value for the daemon: ``arg`` (or an ephemeral port when its port is taken), None when
    ``off`` or the SDK is missing."""
    if arg == "off":
        return None
    try:
        import foxglove  # noqa: F401
    except ImportError:
        return None
    host, _, port = arg.rpartition(":")
    host = host or "127.0.0.1"
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, int(port)))
        except OSError:
            return f"{host}:0"
    return f"{host}:{port}"


def main(args: argparse.Namespace) -> int:
    ingest = ("127.0.0.1", _free_udp_port())
    publish = ("127.0.0.1", _free_udp_port())
    tmp = tempfile.mkdtemp(prefix="fusiond-demo-")
    status_sock = os.path.join(tmp, "status.sock")
    cmd = [sys.executable, "-m", "fusiond", "run", "--ingest", f"{ingest[0]}:{ingest[1]}",
           "--publish", f"{publish[0]}:{publish[1]}", "--status-socket", status_sock, "--log-level", "warning"]
    if args.model:
        cmd += ["--model", args.model]
    view = _view_listen(getattr(args, "foxglove", "off"))
    if view:
        cmd += ["--foxglove", view]
    print(f"demo: starting the daemon: {' '.join(cmd[1:])}")
    daemon = subprocess.Popen(cmd)
    try:
        deadline = time.monotonic() + 10.0
        while _read_status(status_sock) is None:
            if daemon.poll() is not None:
                print(f"demo: the daemon exited with status {daemon.returncode}", file=sys.stderr)
                return 1
            if time.monotonic() > deadline:
                print("demo: the daemon did not answer on its status socket within 10 s", file=sys.stderr)
                return 1
            time.sleep(0.05)
        url = (_read_status(status_sock) or {}).get("foxglove")
        if url:
            print(f"demo: live view: open Foxglove (the desktop app, or https://app.foxglove.dev in a browser) > "
                  f"Open connection > Foxglove WebSocket > {url}; then Layouts > Import "
                  f"deploy/foxglove/fusiond-layout.json")
        elif view is None and getattr(args, "foxglove", "off") != "off":
            print("demo: no live view: the Foxglove SDK is not installed (pip install -e '.[foxglove]')")
        print(f"demo: daemon ready; simulating {args.styluses} stylus(es) for {args.duration:.0f} s "
              f"(seed {args.seed}) -> udp {ingest[1]}; client subscribed on udp {publish[1]}")
        client = _Client(publish)
        sim = _Simulator(args.seed, args.duration, args.styluses, ingest)
        sim.start()
        print(f"{'t (s)':>6} {'imu Hz':>7} {'dmp Hz':>7} {'pos Hz':>7} {'poses/s':>8} {'lat p50':>8} {'lat p99':>8} "
              f"{'|dp| mm':>8} {'dq deg':>8} {'state':>12}")
        t_start = time.monotonic()
        shown = 0
        scorer = _Scorer(sim.truth)
        while sim.is_alive() or time.monotonic() - t_start < 1.0:
            tick_end = time.monotonic() + 1.0
            client.pump(tick_end)
            new = client.poses[shown:]
            shown = len(client.poses)
            lat = np.array([p.lat for p in new]) if new else np.zeros(1)
            pe, oe, _ = scorer.errors(client.poses[:shown])
            pe, oe = pe[-len(new):] if new else pe[:0], oe[-len(new):] if new else oe[:0]
            st = _read_status(status_sock) or {}
            src = st.get("sources", {})
            rates = " ".join(f"{src.get(k, {}).get('rate_hz', 0.0):7.1f}" for k in ("imu", "dmp", "pos"))
            print(f"{time.monotonic() - t_start:6.1f} {rates} {len(new):8d} {np.percentile(lat, 50):6.0f}us "
                  f"{np.percentile(lat, 99):6.0f}us {np.mean(pe) if len(pe) else float('nan'):8.3f} "
                  f"{np.nanmean(oe) if np.isfinite(oe).any() else float('nan'):8.4f} {st.get('state', '?'):>12}", flush=True)
        client.pump(time.monotonic() + 0.3)
        status = _read_status(status_sock) or {}
        client.close()
    finally:
        daemon.terminate()
        try:
            rc = daemon.wait(timeout=3)
        except subprocess.TimeoutExpired:
            daemon.kill()
            rc = daemon.wait()
    pe, oe, _ = _Scorer(sim.truth).errors(client.poses)
    n_imu = sim.sent["imu"]
    lat = np.array([p.lat for p in client.poses]) if client.poses else np.zeros(1)
    print("\nsummary")
    print(f"  sent: imu {sim.sent['imu']}, dmp {sim.sent['dmp']}, pos {sim.sent['pos']}; "
          f"poses received {len(client.poses)} ({100.0 * len(client.poses) / max(n_imu, 1):.1f} % of IMU samples)")
    print(f"  latency lat: p50 {np.percentile(lat, 50):.0f} us, p99 {np.percentile(lat, 99):.0f} us, "
          f"max {lat.max():.0f} us")
    if len(pe):
        print(f"  against truth: position MAE {np.mean(pe):.3f} mm (|e|), orientation MAE {np.nanmean(oe):.4f} deg "
              f"(constant DMP frame offset removed, estimated on the first 2 s)")
    if status:
        src = status.get("sources", {})
        print("  ingest per stream: " + ", ".join(
            f"{k} {src.get(k, {}).get('packets', 0)} packets" for k in ("imu", "dmp", "pos")))
        print(f"  daemon: state {status.get('state')}, ticks {status.get('ticks')}, published {status.get('published')}, "
              f"rejected {sum(status.get('rejected', {}).values())}")
    print(f"  daemon exit status after SIGTERM: {rc}")
    if not args.no_figure:
        _figure(args.figure, client, sim)
        print(f"  figure: {args.figure}")
    return 0 if client.poses and rc == 0 else 1
