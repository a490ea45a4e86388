"""``fusiond demo``'s command: start the daemon, run the session on loopback, print the live table, then the summary.

:func:`main` starts ``fusiond run`` as a subprocess on free loopback ports, waits
for its status socket, starts the simulated controllers and the subscribing
client (:mod:`fusiond.demo.session`), prints one row of the live table
(:mod:`fusiond.demo.live`) every second while the session runs, stops the daemon
with SIGTERM and prints the summary and writes the figure
(:mod:`fusiond.demo.summary`).  Times in the table and summary: s, latencies us,
errors mm and deg.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

from fusiond.demo.live import LIVE_HEADER, _IngestRates, _live_line, _Scorer
from fusiond.demo.session import _Client, _Simulator
from fusiond.demo.summary import print_summary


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
        url = None
        while view:  # the view's process starts once the daemon answers: its URL comes when it serves
            st = _read_status(status_sock) or {}
            url, state = st.get("foxglove"), (st.get("foxglove_view") or {}).get("state")
            if url or state not in ("starting", None) or time.monotonic() > deadline + 10.0:
                if not url:
                    print(f"demo: no live view: {(st.get('foxglove_view') or {}).get('error') or state}")
                break
            time.sleep(0.05)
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
    print_summary(client, sim, status, rc, None if args.no_figure else args.figure)
    return 0 if client.poses and rc == 0 else 1
