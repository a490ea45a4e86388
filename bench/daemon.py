#!/usr/bin/env python3
"""Live daemon benchmark on loopback: tick latency, CPU, memory, lost ticks, accuracy.

Starts the real daemon (``fusiond run``, shipped models unless ``--model``) as a
subprocess on ephemeral loopback ports, streams a simulated session at real-time
pace from this process, subscribes as a client, and measures

- ``lat`` of the received poses (IMU datagram arrival -> pose send, us): p50 / p99 / max;
- lost ticks: IMU datagrams sent after the stylus's first pose that got no pose;
- kernel drops on the daemon's ingest socket (``/proc/net/udp``);
- daemon CPU (% of one core, from ``/proc/PID/stat`` over the streaming span) and peak RSS;
- position / orientation error of the received poses against the simulator's truth
  (orientation after removing the constant DMP frame offset; see fusiond.metrics).

Each configuration runs ``--runs`` times; the script prints every run and the
median, and checks the issue's targets:

    1 stylus,  200 Hz: p99 <= 1 ms, CPU <= 10 %, RSS <= 150 MB, 0 lost ticks over 60 s
    4 styluses, 1 kHz: 0 lost ticks over 30 s, p99 <= 2 ms

Usage::

    python bench/daemon.py                      # both configurations, 3 runs each
    python bench/daemon.py --only 1x200 --duration 20 --runs 1
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusiond import protocol  # noqa: E402
from fusiond.metrics import orientation_error_deg  # noqa: E402
from fusiond.service.status_cli import StatusUnavailable, query  # noqa: E402
from fusiond.sim import SimConfig, simulate  # noqa: E402

CONFIGS = {
    "1x200": dict(styluses=1, imu_rate=200, duration=60.0, p99_us=1000, cpu_pct=10.0, rss_mb=150.0),
    "4x1000": dict(styluses=4, imu_rate=1000, duration=30.0, p99_us=2000, cpu_pct=None, rss_mb=None),
}
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_ticks(pid: int) -> int:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _udp_drops(port: int) -> int:
    """Kernel drop counter of the UDP socket bound to ``port`` (0 if not found)."""
    total = 0
    for name in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if int(parts[1].split(":")[1], 16) == port:
                total += int(parts[-1])
    return total


def _status(path: str) -> dict | None:
    """The daemon's status document (fusiond.service.status_cli.query), None while it does not answer."""
    try:
        return query(path, timeout_s=0.5)
    except StatusUnavailable:
        return None


def run_once(styluses: int, imu_rate: int, duration: float, seed: int, model: str | None,
             config: str | None = None) -> dict:
    cfg = SimConfig(imu_rate_hz=imu_rate)
    t0_us = time.time_ns() // 1000 + 3_000_000  # generation and start-up happen before t0
    session = simulate(seed, duration, styluses, cfg, t0_us=t0_us)
    truth = {}
    for d in session.truth:
        r = msgpack.unpackb(d.data)
        truth[(r["dev"], r["imu_seq"])] = (r["p"], r["q"])
    ingest, publish = _free_port(), _free_port()
    tmp = tempfile.mkdtemp(prefix="fusiond-bench-")
    sock_path = os.path.join(tmp, "status.sock")
    cmd = [sys.executable, "-m", "fusiond", "run", "--ingest", f"127.0.0.1:{ingest}", "--publish",
           f"127.0.0.1:{publish}", "--status-socket", sock_path, "--log-level", "warning"]
    if model:
        cmd += ["--model", model]
    if config:
        cmd += ["--config", config]
    daemon = subprocess.Popen(cmd, cwd=ROOT)
    try:
        deadline = time.monotonic() + 15
        while _status(sock_path) is None:
            if daemon.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"daemon did not start (exit {daemon.poll()})")
            time.sleep(0.05)
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        client.bind(("127.0.0.1", 0))
        client.settimeout(0.2)
        client.sendto(protocol.encode(protocol.Sub(None)), ("127.0.0.1", publish))
        poses: list[bytes] = []
        stop = threading.Event()

        def receive() -> None:
            last_sub = time.monotonic()
            while not stop.is_set():
                if time.monotonic() - last_sub > 1.0:
                    client.sendto(protocol.encode(protocol.Sub(None)), ("127.0.0.1", publish))
                    last_sub = time.monotonic()
                try:
                    data = client.recv(2048)
                except OSError:
                    continue
                poses.append(data)

        rx = threading.Thread(target=receive, daemon=True)
        rx.start()
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sent_imu: list[tuple[int, int]] = []
        late = 0
        time.sleep(max(0.0, t0_us / 1e6 - time.time()))
        cpu0, wall0 = _cpu_ticks(daemon.pid), time.monotonic()
        rss_peak = _rss_mb(daemon.pid)
        next_rss = time.monotonic() + 1.0
        for d in session.datagrams:
            lag = d.arrival_us / 1e6 - time.time()
            if lag > 0.0005:
                time.sleep(lag)
            elif lag < -0.005:
                late += 1
            tx.sendto(d.data, ("127.0.0.1", ingest))
            if d.stream == "imu":
                sent_imu.append((d.dev, protocol.decode(d.data).seq))
            if time.monotonic() > next_rss:
                rss_peak = max(rss_peak, _rss_mb(daemon.pid))
                next_rss += 1.0
        time.sleep(0.3)
        cpu1, wall1 = _cpu_ticks(daemon.pid), time.monotonic()
        rss_peak = max(rss_peak, _rss_mb(daemon.pid))
        drops = _udp_drops(ingest)
        status = _status(sock_path) or {}
        stop.set()
        rx.join()
    finally:
        daemon.terminate()
        try:
            daemon.wait(timeout=5)
        except subprocess.TimeoutExpired:
            daemon.kill()
    decoded = []
    for b in poses:
        try:
            m = protocol.decode(b)
        except protocol.ProtocolError:
            continue
        if isinstance(m, protocol.Pose):
            decoded.append(m)
    got = {(p.dev, p.imu_seq) for p in decoded}
    first = {}
    for p in decoded:
        first.setdefault(p.dev, p.imu_seq)
    after_init = [(dev, s) for dev, s in sent_imu if dev in first and s >= first[dev]]
    lost = sum(1 for k in after_init if k not in got)
    lat = np.array([p.lat for p in decoded]) if decoded else np.zeros(1)
    flags = np.array([p.m for p in decoded]) if decoded else np.zeros(1, dtype=int)
    # lat by the tick's m flags, to see whether ticks that take a fix cost more than plain ones
    lat_by_m = {int(f): float(np.percentile(lat[flags == f], 50)) for f in np.unique(flags)}
    keyed = [(p, truth[(p.dev, p.imu_seq)]) for p in decoded if (p.dev, p.imu_seq) in truth]
    pe = np.linalg.norm(np.array([p.p for p, _ in keyed]) - np.array([t[0] for _, t in keyed]), axis=1)
    oe = orientation_error_deg(np.array([p.q for p, _ in keyed]), np.array([t[1] for _, t in keyed]))
    return {
        "poses": len(decoded),
        "imu_sent": len(sent_imu),
        "lost_ticks": lost,
        "uninitialised_styluses": styluses - len(first),
        "kernel_drops": drops,
        "sender_late": late,
        "lat_p50_us": float(np.percentile(lat, 50)),
        "lat_p99_us": float(np.percentile(lat, 99)),
        "lat_max_us": float(lat.max()),
        "cpu_pct": 100.0 * (cpu1 - cpu0) / CLK_TCK / (wall1 - wall0),
        "rss_peak_mb": rss_peak,
        "pos_mae_mm": float(np.mean(np.abs(np.array([p.p for p, _ in keyed]) - np.array([t[0] for _, t in keyed]))))
        if keyed else float("nan"),
        "pos_err_norm_mean_mm": float(np.mean(pe)) if len(pe) else float("nan"),
        "ori_mae_deg": float(np.mean(oe)) if len(oe) else float("nan"),
        "daemon_rejected": sum((status.get("rejected") or {}).values()),
        "daemon_published": status.get("published", -1),
        "warnings": status.get("warnings", []),
        "lat_p50_by_m": lat_by_m,
        "daemon_ticks": status.get("ticks", -1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=sorted(CONFIGS), help="run one configuration")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=None, help="override the session length (s)")
    ap.add_argument("--model", default=None, help="model directory (default: shipped models/)")
    ap.add_argument("--config", default=None,
                    help="daemon TOML config (e.g. [ingest] batch_max, [fusion] keys); the bench's flags override it")
    ap.add_argument("--seed", type=int, default=101, help="first simulator seed (run i uses seed + i)")
    args = ap.parse_args()
    all_ok = True
    for name, c in CONFIGS.items():
        if args.only and name != args.only:
            continue
        duration = args.duration or c["duration"]
        print(f"== {name}: {c['styluses']} stylus(es) x {c['imu_rate']} Hz IMU, {duration:.0f} s, {args.runs} run(s)")
        rows = []
        for i in range(args.runs):
            r = run_once(c["styluses"], c["imu_rate"], duration, args.seed + i, args.model, args.config)
            rows.append(r)
            print("  run {}: poses {poses}/{imu_sent} lost {lost_ticks} drops {kernel_drops} lat p50 {lat_p50_us:.0f} "
                  "p99 {lat_p99_us:.0f} max {lat_max_us:.0f} us  cpu {cpu_pct:.1f} %  rss {rss_peak_mb:.0f} MB  "
                  "|dp| {pos_err_norm_mean_mm:.3f} mm  dq {ori_mae_deg:.4f} deg  (sender late {sender_late}, "
                  "daemon published {daemon_published}, ticks {daemon_ticks})"
                  .format(i + 1, **r), flush=True)
        for i, r in enumerate(rows):
            print(f"  run {i + 1}: lat p50 by pose flags m: " + ", ".join(f"m={k} {v:.0f} us" for k, v in r["lat_p50_by_m"].items()))
        for w in dict.fromkeys(w for r in rows for w in r["warnings"]):
            print(f"  daemon warning: {w}  (so |dp| / dq above do not measure accuracy)")
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0] if k not in ("lat_p50_by_m", "warnings")}
        checks = [("lost ticks == 0", max(r["lost_ticks"] for r in rows) == 0),
                  (f"p99 <= {c['p99_us']} us (median {med['lat_p99_us']:.0f})", med["lat_p99_us"] <= c["p99_us"])]
        if c["cpu_pct"] is not None:
            checks.append((f"CPU <= {c['cpu_pct']} % (median {med['cpu_pct']:.1f})", med["cpu_pct"] <= c["cpu_pct"]))
        if c["rss_mb"] is not None:
            checks.append((f"RSS <= {c['rss_mb']} MB (median {med['rss_peak_mb']:.0f})", med["rss_peak_mb"] <= c["rss_mb"]))
        for label, ok in checks:
            print(f"  {'MET    ' if ok else 'NOT MET'} {label}")
            all_ok &= ok
    return 0 if all_ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
