"""``fusiond simulate``: stream simulated controllers over UDP, or write an MCAP session.

``--to HOST:PORT`` sends the imu / dmp / pos datagrams at real-time pace: the
session starts on the wall clock now, and each datagram is sent when the wall clock
reaches its simulated arrival time.  ``--out FILE.mcap`` writes a whole session,
with its ground truth, through :func:`fusiond.recording.write_session`.

By default a session has the README's "lab timing" (:func:`fusiond.sim.config.lab_timing`):
stereo fixes 35 ms late, 3 occlusions a minute; ``--stereo-latency`` and ``--occlusions``
change them, ``--drawn-timing`` draws both per stylus from their ranges (20-60 ms, 0-8 a
minute), as ``SimConfig()`` does.
"""

from __future__ import annotations

import argparse
import queue
import socket
import sys
import threading
import time
from dataclasses import replace

from fusiond.sim.config import (FAMILIES, LAB_OCCLUSIONS_PER_MIN, LAB_STEREO_LATENCY_MS, ConfigError, SimConfig,
                                family_config, lab_timing, timing_summary)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``fusiond simulate``."""
    dest = parser.add_mutually_exclusive_group(required=True)
    dest.add_argument("--to", metavar="HOST:PORT", help="send over UDP at real-time pace to the daemon's ingest port")
    dest.add_argument("--out", metavar="FILE.mcap", help="write a session with its ground truth to an MCAP file")
    parser.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="session length in s (default: endless with --to, 60 with --out)")
    parser.add_argument("--styluses", type=int, default=1, metavar="K", help="number of styluses (default 1)")
    parser.add_argument("--imu-rate", type=float, default=200.0, metavar="HZ",
                        help="raw IMU rate, 1000/(1+div) Hz (default 200)")
    parser.add_argument("--warmup", type=float, default=None, metavar="S",
                        help="DMP running time before the session (default 20; 0 = cold start with yaw wander)")
    parser.add_argument("--family", default="general", metavar="NAME",
                        help=f"motion family, one of: {', '.join(FAMILIES)} (default general; docs/SIMULATOR.md)")
    parser.add_argument("--still", action="store_true", help="hold the stylus still and level")
    parser.add_argument("--noise-free", action="store_true", help="switch every sensor imperfection off")
    parser.add_argument("--nominal", action="store_true", help="use nominal parameters instead of random draws")
    timing = parser.add_argument_group("timing (default: the README's lab timing)")
    timing.add_argument("--stereo-latency", type=float, default=LAB_STEREO_LATENCY_MS, metavar="MS",
                        help=f"stereo exposure -> send latency, ms (default {LAB_STEREO_LATENCY_MS:g})")
    timing.add_argument("--occlusions", type=float, default=LAB_OCCLUSIONS_PER_MIN, metavar="PER_MIN",
                        help=f"occlusions a minute, each 0.1-2 s (default {LAB_OCCLUSIONS_PER_MIN:g}; 0: none)")
    timing.add_argument("--drawn-timing", action="store_true",
                        help="draw the stereo latency (20-60 ms) and occlusion rate (0-8 a minute) per stylus "
                             "instead (SimConfig's own default)")


def _config(args: argparse.Namespace) -> SimConfig:
    base = SimConfig(imu_rate_hz=args.imu_rate, randomize=not args.nominal)
    if not args.drawn_timing:
        base = lab_timing(base, args.stereo_latency, args.occlusions)
    cfg = family_config(args.family, base)
    if args.warmup is not None:
        cfg = replace(cfg, dmp=replace(cfg.dmp, warmup_s=args.warmup))
    if args.still:
        cfg = cfg.at_rest()
    if args.noise_free:
        cfg = cfg.noise_free()
    return cfg


def _parse_addr(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--to wants HOST:PORT (e.g. 127.0.0.1:47800), got {text!r}")
    return host.strip("[]"), int(port)


def _stream(args: argparse.Namespace, cfg: SimConfig) -> int:
    from fusiond.sim.session import iter_datagrams

    host, port = _parse_addr(args.to)
    info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
    sock = socket.socket(info[0], socket.SOCK_DGRAM)
    t0_us = time.time_ns() // 1000 + 500_000  # 0.5 s lead: the first chunk is generated before it is due
    counts = {"imu": 0, "dmp": 0, "pos": 0}
    late = 0
    print(f"simulate: {args.styluses} stylus(es), {cfg.motion.family} motion, seed {args.seed}, "
          f"IMU {cfg.imu_rate_hz:g} Hz, {timing_summary(cfg)} -> udp://{host}:{port}"
          + ("" if args.duration is None else f" for {args.duration:g} s") + " (Ctrl-C stops)", file=sys.stderr)
    # A producer thread generates ahead (a chunk takes milliseconds), so sending never waits for it.
    sys.setswitchinterval(0.0005)
    q: queue.Queue = queue.Queue(maxsize=50_000)
    stop = threading.Event()

    def produce() -> None:
        try:
            for d in iter_datagrams(args.seed, args.styluses, cfg, t0_us, args.duration):
                if d.stream == "truth":
                    continue
                while not stop.is_set():
                    try:
                        q.put(d, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
        finally:
            q.put(None)

    producer = threading.Thread(target=produce, name="sim-producer", daemon=True)
    producer.start()
    try:
        while True:
            d = q.get()
            if d is None:
                break
            wait = d.arrival_us * 1e-6 - time.time()
            if wait > 0:
                time.sleep(wait)
            elif wait < -0.005:
                late += 1
            sock.sendto(d.data, info[4])
            counts[d.stream] += 1
    except KeyboardInterrupt:
        print("simulate: interrupted", file=sys.stderr)
    finally:
        stop.set()
        sock.close()
    elapsed = time.time() - t0_us * 1e-6
    print(f"simulate: sent imu={counts['imu']} dmp={counts['dmp']} pos={counts['pos']} in {max(elapsed, 0):.1f} s"
          f" ({late} sent more than 5 ms late)")
    return 0


def _write(args: argparse.Namespace, cfg: SimConfig) -> int:
    from fusiond.recording import write_session
    from fusiond.sim.session import simulate

    duration = 60.0 if args.duration is None else args.duration
    t = time.perf_counter()
    session = simulate(args.seed, duration, args.styluses, cfg, progress=duration >= 10.0)
    n = write_session(args.out, session)
    c = session.counts
    print(f"simulate: wrote {args.out}: {n} messages (imu={c['imu']} dmp={c['dmp']} pos={c['pos']} "
          f"truth={c['truth']}), {duration:g} s x {args.styluses} stylus(es), {cfg.motion.family} motion, "
          f"{timing_summary(cfg)}, "
          f"{time.perf_counter() - t:.1f} s")
    return 0


def main(args: argparse.Namespace) -> int:
    """Run ``fusiond simulate``; returns the exit status."""
    try:
        cfg = _config(args)
        if args.duration is not None and not args.duration > 0:
            raise ValueError(f"--duration must be > 0, got {args.duration}")
        if not 1 <= args.styluses <= 256:
            raise ValueError(f"--styluses must be in 1..256, got {args.styluses}")
        if args.to:
            return _stream(args, cfg)
        return _write(args, cfg)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"fusiond simulate: {exc}", file=sys.stderr)
        return 2
