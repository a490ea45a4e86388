"""Replay reproduces the live stream even when the daemon batches core calls across styluses.

At 4 styluses x 1 kHz several datagrams wait in the socket at once and the daemon runs them
through ``Fusion.ingest_many``; duplicates (the simulator sends a few) land in those batches
too.  The recorded pose channel is the publish order; a replay must give it back exactly.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest

from fusiond.protocol.codec import decode
from fusiond.recording import read_datagrams
from fusiond.replay import replay
from fusiond.sim import SimConfig, simulate

pytestmark = pytest.mark.integration


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _status_ok(path: str) -> bool:
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(0.5)
            s.connect(path)
            return bool(s.recv(10))
    except OSError:
        return False


def test_replay_of_a_batched_four_stylus_run_gives_the_published_stream_in_order(tmp_path, shipped_model_dir):
    sock_path, rec = str(tmp_path / "status.sock"), str(tmp_path / "rec.mcap")
    ingest, publish = _port(), _port()
    daemon = subprocess.Popen([sys.executable, "-m", "fusiond", "run", "--ingest", f"127.0.0.1:{ingest}",
                               "--publish", f"127.0.0.1:{publish}", "--status-socket", sock_path, "--record", rec,
                               "--model", str(shipped_model_dir), "--log-level", "warning"])
    try:
        deadline = time.monotonic() + 10
        while not _status_ok(sock_path):
            assert daemon.poll() is None and time.monotonic() < deadline, "daemon did not start"
            time.sleep(0.05)
        t0 = time.time_ns() // 1000 + 300_000
        session = simulate(33, 2.5, 4, SimConfig(imu_rate_hz=1000), t0_us=t0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for d in session.datagrams:
                lag = d.arrival_us / 1e6 - time.time()
                if lag > 0:
                    time.sleep(lag)
                tx.sendto(d.data, ("127.0.0.1", ingest))
        time.sleep(0.3)
    finally:
        daemon.terminate()
        assert daemon.wait(timeout=5) == 0
    published = [decode(d.data) for d in read_datagrams(rec, streams=["pose"])]
    res = replay(rec, shipped_model_dir)
    # How much of the session a loaded machine keeps up with is not the point (no test may depend on the
    # machine's speed): every stylus published, and the replay gives back exactly what was published.
    assert {p.dev for p in published} == {0, 1, 2, 3}
    assert [(p.dev, p.imu_seq, p.p, p.q, p.m) for p in published] == \
        [(p.dev, p.imu_seq, tuple(p.p), tuple(p.q), p.m) for p in res.poses]
