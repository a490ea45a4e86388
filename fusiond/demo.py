"""``fusiond demo`` (and ``make demo``): the whole chain on one machine, on loopback.

simulated controllers  --UDP-->  fusiond run (a real subprocess)  --UDP-->  a subscribing client (this process)

The simulator runs in a thread at real-time pace, in the README's "lab timing"
(:func:`fusiond.sim.config.lab_timing`: stereo 35 ms late, 3 occlusions a
minute), and keeps its ground truth; the client subscribes with ``sub``
(renewing the lease every second), receives the ``pose`` datagrams, and prints
a live line every second: the ingest rate of each stream (from the daemon's
packet counters), the pose rate, latency (``lat``), position and orientation
error against the simulator's truth.  At the end it prints a summary, the
daemon's status document, and writes one figure (``out/demo.png``): the whole
track, a zoom on an occlusion (else the fastest move) with the stereo fixes and
the hold-newest-fix baseline, the position error and the orientation error over
time, each beside holding the newest fix.

Orientation errors are shown after removing the two constant rotations
between the DMP's frame and the truth (its heading reference on the world
side, its mounting misalignment on the body side: no fusion of these sensors
can observe them; see :func:`fusiond.metrics.two_sided_offsets`).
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
from types import SimpleNamespace

import msgpack
import numpy as np

from fusiond.client import sub_datagram
from fusiond.protocol.codec import decode, encode
from fusiond.protocol.limits import ProtocolError
from fusiond.protocol.messages import Ack, Pose, Unsub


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
    """Sends a simulated session to the daemon at real-time pace and keeps the truth.

    The simulator is imported here, before the thread starts, and the session starts
    ``lead_s`` after the thread does, so its first chunk (tens of ms) is generated
    before its datagrams are due and they are not sent in a late burst;
    :attr:`started` is set once the first datagram is sent.
    """

    def __init__(self, seed: int, duration_s: float, styluses: int, ingest: tuple[str, int], config=None,
                 lead_s: float = 0.5):
        super().__init__(daemon=True, name="simulator")
        from fusiond.sim import iter_datagrams, lab_timing

        self.seed, self.duration_s, self.styluses, self.ingest = seed, duration_s, styluses, ingest
        self.config = lab_timing() if config is None else config
        self.lead_s = lead_s
        self._iter = iter_datagrams
        self.truth: dict[tuple[int, int], tuple] = {}  # (dev, imu_seq) -> (ts, p, q)
        self.fixes: list[tuple[int, int, tuple]] = []  # (dev, arrival_us, p) stereo fixes
        self.gaps: list[tuple[int, int]] = []  # (dev, arrival_us) stereo frames without a fix (occlusions)
        self.dmp: list[tuple[int, int, tuple]] = []  # (dev, arrival_us, q) DMP fixes
        self.sent = {"imu": 0, "dmp": 0, "pos": 0}
        self.stop_event = threading.Event()
        self.started = threading.Event()
        self.t0_us = 0

    def run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.t0_us = time.time_ns() // 1000 + int(self.lead_s * 1e6)
        for d in self._iter(self.seed, styluses=self.styluses, config=self.config, t0_us=self.t0_us,
                            duration_s=self.duration_s):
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
            self.started.set()
            self.sent[d.stream] += 1
            if d.stream == "pos":
                msg = decode(d.data)
                if msg.p is not None:
                    self.fixes.append((msg.dev, d.arrival_us, msg.p))
                else:
                    self.gaps.append((msg.dev, d.arrival_us))
            elif d.stream == "dmp":
                msg = decode(d.data)
                self.dmp.append((msg.dev, d.arrival_us, msg.q))
        self.started.set()
        sock.close()


class _Client:
    """A subscribing pose client: ``sub`` every second, collects ``pose`` datagrams."""

    def __init__(self, publish: tuple[str, int]):
        self.publish = publish
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.poses: list[Pose] = []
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
                msg = decode(data)
            except ProtocolError:
                continue
            if isinstance(msg, Pose):
                self.poses.append(msg)
            elif isinstance(msg, Ack):
                self.acked = msg.lease_s > 0
                if msg.ck is not None:
                    self.ck = msg.ck
                    if not self.acked:
                        self.last_sub = 0.0  # a cookie challenge: echo it at once

    def close(self) -> None:
        try:
            self.sock.sendto(encode(Unsub()), self.publish)
        finally:
            self.sock.close()


class _Scorer:
    """Errors of received poses against the simulator's truth, matched by (dev, imu_seq).

    The DMP reports its own frame: offset from the truth by a constant heading
    (world side) and its mounting (body side).  Both are fitted per stylus
    (:func:`fusiond.metrics.two_sided_offsets`) on the poses matched so far, once
    :data:`ALIGN_POSES` are in and again each time their number has doubled, and held
    between fits, so the live line cannot hide a slowly growing error for long.  (One
    world-side offset alone leaves the mounting tilt in the error: about 1 deg.)
    """

    ALIGN_POSES = 400  # 2 s at 200 Hz
    FIT_SAMPLES = 600  # poses one fit uses (evenly spaced): ~0.1 s of CPU

    def __init__(self, truth: dict):
        self.truth = truth
        self.offset: dict = {}  # dev -> (C_w, C_b, poses fitted on)

    def errors(self, poses: list[Pose]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position error norms (mm), orientation error angles (deg, offsets removed) and ts of matched poses."""
        from fusiond.metrics import rotations, two_sided_offsets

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
            n = int(sel.sum())
            fitted = self.offset.get(d, (None, None, 0))[2]
            if n >= self.ALIGN_POSES and n >= 2 * max(fitted, self.ALIGN_POSES // 2):
                cw, cb = two_sided_offsets(est_q[sel], ref_q[sel], max_samples=self.FIT_SAMPLES)
                self.offset[d] = (cw, cb, n)
            if d not in self.offset:
                continue
            cw, cb, _ = self.offset[d]
            rel = (cw * rotations(ref_q[sel]) * cb).inv() * rotations(est_q[sel])  # (C_w R_ref C_b)^T R_est
            oe[sel] = np.degrees(rel.magnitude())
        return pe, oe, np.array([r[0].ts for r in rows])


STREAMS = ("imu", "dmp", "pos")


class _IngestRates:
    """Per-stream ingest rates, packets/s, from the daemon's packet counters between two status reads.

    The status document's ``rate_hz`` is the rate over the last complete 1 s window
    and reads 0 until a stream's first window closes (up to a second after its first
    packet, while poses already flow); the counters' difference over the table's own
    interval has no such window.
    """

    def __init__(self) -> None:
        self.prev: tuple[float, dict] | None = None

    def update(self, status: dict, now_s: float) -> dict[str, float]:
        """Rates since the previous call (NaN on the first call, or when a counter is missing).

        Parameters
        ----------
        status : dict
            The daemon's status document (``sources.<stream>.packets``).
        now_s : float
            When it was read, s (any monotonic clock).
        """
        src = status.get("sources", {}) if status else {}
        packets = {k: src.get(k, {}).get("packets") for k in STREAMS}
        prev, self.prev = self.prev, (now_s, packets)
        if prev is None or now_s <= prev[0]:
            return {k: float("nan") for k in STREAMS}
        dt = now_s - prev[0]
        return {k: float("nan") if packets[k] is None or prev[1][k] is None else (packets[k] - prev[1][k]) / dt
                for k in STREAMS}


LIVE_HEADER = (f"{'t':>6} {'imu':>7} {'dmp':>7} {'pos':>7} {'poses':>7} {'lat p50':>8} {'lat p99':>8} "
               f"{'|dp|':>7} {'dq':>8} {'state':>12}\n"
               f"{'s':>6} {'pkt/s':>7} {'pkt/s':>7} {'pkt/s':>7} {'/s':>7} {'us':>8} {'us':>8} "
               f"{'mm':>7} {'deg':>8} {'':>12}")


def _live_line(t_s: float, rates: dict, poses_per_s: float, lat: np.ndarray, pe: np.ndarray, oe: np.ndarray,
               state: str) -> str:
    """One row of the live table (units in :data:`LIVE_HEADER`; ``dq`` reads ``align`` until the offsets are fitted)."""
    r = " ".join(f"{rates[k]:7.1f}" if np.isfinite(rates[k]) else f"{'-':>7}" for k in STREAMS)  # -: no status
    lat = lat if len(lat) else np.zeros(1)
    dp = f"{np.mean(pe):7.3f}" if len(pe) else f"{'-':>7}"
    dq = f"{np.nanmean(oe):8.4f}" if np.isfinite(oe).any() else f"{'align' if len(pe) else '-':>8}"
    return (f"{t_s:6.1f} {r} {poses_per_s:7.0f} {np.percentile(lat, 50):8.0f} {np.percentile(lat, 99):8.0f} "
            f"{dp} {dq} {state:>12}")


def _gap_spans(arrivals_s: np.ndarray, period_s: float = 0.05) -> list[tuple[float, float]]:
    """Occlusion spans (start, end) in s from the arrival times of fixless stereo frames."""
    spans: list[list[float]] = []
    for t in np.sort(arrivals_s):
        if spans and t - spans[-1][1] <= 1.5 * period_s:
            spans[-1][1] = t
        else:
            spans.append([t, t])
    return [(a, b + period_s) for a, b in spans]


def _zoom_window(t: np.ndarray, truth_p: np.ndarray, spans: list, width_s: float = 1.5) -> tuple[float, float, str]:
    """The zoom panel's window: around the longest occlusion, else around the fastest move."""
    if spans:
        a, b = max(spans, key=lambda ab: ab[1] - ab[0])
        lo = max(t[0], a - 0.4)
        return lo, max(b + 0.4, lo + width_s), "occlusion"
    ok = np.isfinite(truth_p).all(axis=1)
    if ok.sum() < 3:
        return t[0], min(t[-1], t[0] + width_s), "start"
    tt, pp = t[ok], truth_p[ok]
    speed = np.linalg.norm(np.gradient(pp, tt, axis=0), axis=1)  # |v| = |dp/dt|, mm/s
    c = tt[int(np.argmax(speed))]
    lo = min(max(tt[0], c - width_s / 2), max(tt[0], tt[-1] - width_s))
    return lo, lo + width_s, "fastest move"


def tracks(client_poses: list, sim: _Simulator, dev: int = 0) -> SimpleNamespace | None:
    """The received track of stylus ``dev`` beside the truth and the hold-newest-fix baseline.

    Parameters
    ----------
    client_poses : list of Pose
        The poses the client received.
    sim : _Simulator
        Its truth, stereo fixes, fixless frames and DMP fixes (arrival on the daemon clock).
    dev : int
        The stylus.

    Returns
    -------
    SimpleNamespace or None
        ``t`` s since the first pose; ``fused``, ``tr`` (truth), ``hold_p`` positions, mm; ``pe``, ``he``
        position error norms of fusiond and of hold, mm; ``pe_axes``, ``he_axes`` mean |e| over x, y, z per
        pose, mm (the README's metric); ``oe``, ``hoe`` orientation errors, deg; ``fix_t`` (us), ``fix_p``
        the stereo fixes at arrival; ``t0`` (us); ``spans`` occlusions (s).  None when fewer than two poses
        of ``dev`` matched the truth.  The hold baseline holds, at each pose's sample instant, the newest
        stereo fix / DMP orientation that had arrived by then; orientation errors have each track's two
        constant rotations to the truth (world-side heading, body-side mounting, fitted over the session:
        :func:`fusiond.metrics.two_sided_offsets`) removed, as the README's orientation figure does.
    """
    from fusiond.metrics import hold_newest, orientation_error_deg

    poses = [p for p in client_poses if p.dev == dev and (p.dev, p.imu_seq) in sim.truth]
    if len(poses) < 2:
        return None
    ts_us = np.array([p.ts for p in poses], dtype=np.int64)
    t0 = int(ts_us[0])
    t = (ts_us - t0) / 1e6
    fused = np.array([p.p for p in poses], dtype=float)
    fq = np.array([p.q for p in poses], dtype=float)
    tr = np.array([sim.truth[(dev, p.imu_seq)][1] for p in poses], dtype=float)
    tq = np.array([sim.truth[(dev, p.imu_seq)][2] for p in poses], dtype=float)
    fixes = [(a, p) for d, a, p in sim.fixes if d == dev]
    fix_t = np.array([a for a, _ in fixes], dtype=np.int64)
    fix_p = np.array([p for _, p in fixes], dtype=float).reshape(-1, 3)
    dmp = [(a, q) for d, a, q in sim.dmp if d == dev]
    hold_p, ok_p = hold_newest(ts_us, fix_t, fix_p) if fixes else (np.full_like(fused, np.nan), np.zeros(len(t), bool))
    if dmp:
        hold_q, ok_q = hold_newest(ts_us, np.array([a for a, _ in dmp], dtype=np.int64),
                                   np.array([q for _, q in dmp], dtype=float))
    else:
        hold_q, ok_q = np.full_like(fq, np.nan), np.zeros(len(t), bool)
    spans = _gap_spans(np.array([(a - t0) / 1e6 for d, a in sim.gaps if d == dev]))

    def ori_err(q: np.ndarray, ok: np.ndarray) -> np.ndarray:
        out = np.full(len(q), np.nan)
        if ok.sum() >= 10:  # both constant rotations (heading, mounting) fitted out over the session
            out[ok] = orientation_error_deg(q[ok], tq[ok], align="both")
        return out

    pe = np.linalg.norm(fused - tr, axis=1)
    he = np.where(ok_p, np.linalg.norm(hold_p - tr, axis=1), np.nan)
    oe, hoe = ori_err(fq, np.ones(len(t), bool)), ori_err(hold_q, ok_q)
    pe_axes = np.abs(fused - tr).mean(axis=1)  # mean |e| over x, y, z, mm
    he_axes = np.where(ok_p, np.abs(hold_p - tr).mean(axis=1), np.nan)
    return SimpleNamespace(t=t, t0=t0, fused=fused, tr=tr, hold_p=hold_p, pe=pe, he=he, pe_axes=pe_axes,
                           he_axes=he_axes, oe=oe, hoe=hoe, fix_t=fix_t, fix_p=fix_p, spans=spans)


def build_figure(client_poses: list, sim: _Simulator, dev: int = 0):
    """The demo's figure: whole track, zoom, position error, orientation error (one Figure, 4 panels).

    Returns
    -------
    matplotlib.figure.Figure or None
        None when :func:`tracks` has nothing to draw.  Panel titles name what each shows.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fusiond.sim import timing_summary

    k = tracks(client_poses, sim, dev)
    if k is None:
        return None
    t, t0, fused, tr, hold_p, pe, he, oe, hoe = k.t, k.t0, k.fused, k.tr, k.hold_p, k.pe, k.he, k.oe, k.hoe
    fix_t, fix_p, spans = k.fix_t, k.fix_p, k.spans
    lo, hi, why = _zoom_window(t, tr, spans)

    fig, axes = plt.subplots(4, 1, figsize=(11, 13), gridspec_kw={"height_ratios": [1.2, 1.4, 1, 1]})
    ax = axes[0]
    for i, name in enumerate("xyz"):
        ax.plot(t, tr[:, i], color="0.75", lw=3)
        ax.plot(t, fused[:, i], color=f"C{i}", lw=1, label=f"{name} fused")
    ax.axvspan(lo, hi, color="gold", alpha=0.3, label=f"zoom ({why})")
    for a, b in spans:
        ax.axvspan(a, b, color="0.5", alpha=0.25)
    ax.set_title("whole session: tip position, fusiond 200 Hz (thin) over the truth (thick grey); "
                 "grey bands: occlusions")
    ax.set_ylabel("position (mm)")
    ax.legend(loc="upper right", fontsize=8, ncol=4)

    ax = axes[1]
    sel = (t >= lo) & (t <= hi)
    i = int(np.argmax(np.ptp(tr[sel], axis=0))) if sel.sum() > 1 else 0
    name = "xyz"[i]
    ax.plot(t[sel], tr[sel, i], color="0.6", lw=4, label="truth")
    ax.plot(t[sel], fused[sel, i], color="C0", lw=1.5, label="fusiond 200 Hz")
    ax.plot(t[sel], hold_p[sel, i], color="C1", lw=1, drawstyle="steps-post", label="hold newest stereo fix")
    if len(fix_t):
        ft = (fix_t - t0) / 1e6
        fs = (ft >= lo) & (ft <= hi)
        ax.plot(ft[fs], fix_p[fs, i], "o", color="C3", ms=4, label="stereo fixes (at arrival)")
    for a, b in spans:
        if b >= lo and a <= hi:
            ax.axvspan(max(a, lo), min(b, hi), color="0.5", alpha=0.25, label="occlusion")
    ax.set_xlim(lo, hi)
    ax.set_title(f"zoom on {why}, {hi - lo:.1f} s: {name} axis")
    ax.set_ylabel(f"{name} (mm)")
    ax.legend(loc="best", fontsize=8)

    ax = axes[2]
    ax.plot(t, he, color="C1", lw=0.8, label=f"hold newest stereo fix (mean {np.nanmean(he):.2f} mm)")
    ax.plot(t, pe, color="C0", lw=0.9, label=f"fusiond (mean {np.mean(pe):.2f} mm)")
    for a, b in spans:
        ax.axvspan(a, b, color="0.5", alpha=0.25)
    ax.set_yscale("log")
    ax.set_title("position error |p - truth| (norm), log scale")
    ax.set_ylabel("mm")
    ax.legend(loc="upper right", fontsize=8)

    ax = axes[3]
    ax.plot(t, hoe, color="C1", lw=0.8, label=f"hold newest DMP fix (mean {np.nanmean(hoe):.3f} deg)")
    ax.plot(t, oe, color="C2", lw=0.9, label=f"fusiond (mean {np.nanmean(oe):.3f} deg)")
    ax.set_title("orientation error: rotation angle to the truth, each track's constant heading and mounting "
                 "rotations fitted out")
    ax.set_ylabel("deg")
    ax.set_xlabel("time since the first pose (s)")
    ax.legend(loc="upper right", fontsize=8)
    for a in (axes[0], axes[2], axes[3]):
        a.set_xlim(t[0], t[-1])
    fig.suptitle(f"fusiond demo: simulated stylus {dev} against its ground truth "
                 f"(seed {sim.seed}, {timing_summary(sim.config)})")
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    return fig


def _figure(path: str, client: _Client, sim: _Simulator) -> bool:
    """Write :func:`build_figure` as a PNG; False when there was nothing to draw."""
    import matplotlib.pyplot as plt

    fig = build_figure(client.poses, sim)
    if fig is None:
        return False
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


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
        client = _Client(publish)
        sim = _Simulator(args.seed, args.duration, args.styluses, ingest)
        from fusiond.sim import timing_summary

        print(f"demo: daemon ready; simulating {args.styluses} stylus(es) for {args.duration:g} s "
              f"(seed {args.seed}, {timing_summary(sim.config)}) -> udp {ingest[1]}; "
              f"client subscribed on udp {publish[1]}")
        print("live figures, every second: ingest packets/s per stream (daemon counters), poses/s received, "
              "pose latency lat, mean |position error| and orientation error against the truth")
        rates = _IngestRates()
        sim.start()
        client.pump(time.monotonic() + sim.lead_s)  # subscribe before the first datagram is due
        sim.started.wait(timeout=10.0)
        print(LIVE_HEADER)
        t_start = time.monotonic()
        rates.update(_read_status(status_sock) or {}, t_start)
        t_prev = t_start
        shown = 0
        scorer = _Scorer(sim.truth)
        while sim.is_alive() or time.monotonic() - t_start < 1.0:
            client.pump(time.monotonic() + 1.0)
            new = client.poses[shown:]
            shown = len(client.poses)
            lat = np.array([p.lat for p in new]) if new else np.zeros(0)
            pe, oe, _ = scorer.errors(client.poses[:shown])
            pe, oe = pe[-len(new):] if new else pe[:0], oe[-len(new):] if new else oe[:0]
            st = _read_status(status_sock) or {}
            now = time.monotonic()
            r = rates.update(st, now)
            print(_live_line(now - t_start, r, len(new) / (now - t_prev), lat, pe, oe, st.get("state", "?")),
                  flush=True)
            t_prev = now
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
        print(f"  against truth (the live table's metrics): |position error| {np.mean(pe):.3f} mm, "
              f"orientation {np.nanmean(oe):.4f} deg")
    trk = tracks(client.poses, sim)
    if trk is not None:
        print(f"  stylus 0, the README's metrics: position MAE (mean |e| over x, y, z) fusiond "
              f"{np.mean(trk.pe_axes):.3f} mm vs hold newest stereo fix {np.nanmean(trk.he_axes):.3f} mm; "
              f"orientation MAE (heading and mounting fitted out) fusiond {np.nanmean(trk.oe):.3f} deg vs hold "
              f"newest DMP fix {np.nanmean(trk.hoe):.3f} deg; {len(trk.spans)} occlusion(s)")
    if status:
        src = status.get("sources", {})
        print("  ingest per stream: " + ", ".join(
            f"{k} {src.get(k, {}).get('packets', 0)} packets" for k in ("imu", "dmp", "pos")))
        reason = status.get("state_reason")
        if reason and (reason.startswith("no sensor data") or "no IMU sample for" in reason):
            reason += "; expected: the demo's senders stop at its end"  # data that stopped, not a fault
        print(f"  daemon (read after the simulator stopped): state {status.get('state')}"
              + (f" ({reason})" if reason else "")
              + f", ticks {status.get('ticks')}, published {status.get('published')}, "
              f"rejected {sum(status.get('rejected', {}).values())}")
    print(f"  daemon exit status after SIGTERM: {rc}")
    if not args.no_figure:
        if _figure(args.figure, client, sim):
            print(f"  figure: {args.figure} (whole track, zoom, position and orientation error beside hold)")
        else:
            print("  figure: not written (no pose matched the truth)")
    return 0 if client.poses and rc == 0 else 1
