"""The real daemon as a subprocess on loopback: real core, ONNX cells exported here, a paced session.

Checks: READY/WATCHDOG/STOPPING over a real notify socket, subscribe -> ack, a pose for
every IMU sample after initialization, the status document, the recording (every
datagram, every pose) and that a replay of it gives the poses the daemon published,
and a clean SIGTERM exit 0.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from fusiond.protocol.codec import decode
from helpers.live import PoseReceiver, addr_of, stop_all
from helpers.live import wait_for as _wait
from fusiond.service.status_cli import query, render

pytestmark = pytest.mark.integration

IMU_HZ = 200
DURATION_S = 2.5
STYLUSES = 2


@pytest.fixture(scope="module")
def model_dir(small_model_dir):
    """Small, untrained cells (the shared ``small_model_dir`` fixture of tests/conftest.py)."""
    return small_model_dir


def simulated_session():
    """Two styluses for DURATION_S from the simulator (default randomised imperfections:
    noise, clock offsets and drift, latency, loss, duplicates); the datagrams in arrival order.

    The test sends each one at ``arrival_us - t0`` after its own start: to the daemon the
    controllers' clocks then differ from the simulated ones by a constant, which is just
    another clock offset for it to find.
    """
    from fusiond.sim import simulate

    sess = simulate(seed=11, duration_s=DURATION_S, styluses=STYLUSES)
    return sess.datagrams, sess.t0_us


def test_daemon_streams_poses_reports_status_records_and_stops_cleanly(tmp_path, model_dir):
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify_path = str(tmp_path / "notify.sock")
    notify.bind(notify_path)
    notify.settimeout(0.05)
    notes: list[str] = []

    def drain_notes():
        while True:
            try:
                notes.extend(notify.recv(4096).decode().split("\n"))
            except (socket.timeout, BlockingIOError):
                return notes

    status_path = str(tmp_path / "status.sock")
    rec_path = tmp_path / "live.mcap"
    env = {k: v for k, v in os.environ.items() if k not in ("RUNTIME_DIRECTORY",)}
    env.update(NOTIFY_SOCKET=notify_path, WATCHDOG_USEC="1000000", PYTHONUNBUFFERED="1")
    conf = tmp_path / "fusiond.toml"
    conf.write_text('[publish]\nmax_subscribers = 4\n[log]\nlevel = "info"\n')
    cmd = [sys.executable, "-m", "fusiond", "run", "--config", str(conf), "--ingest", "127.0.0.1:0",
           "--publish", "127.0.0.1:0", "--status-socket", status_path, "--model", str(model_dir),
           "--record", str(rec_path)]
    t_start = time.monotonic()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=str(tmp_path))
    receiver = None
    try:
        _wait(lambda: "READY=1" in drain_notes() or proc.poll() is not None, 30, "READY=1")
        assert proc.poll() is None, proc.communicate()[1]
        doc = query(status_path)
        print(f"ready after {time.monotonic() - t_start:.2f} s (incl. interpreter start)")
        assert doc["state"] == "initializing" and doc["ticks"] == 0
        # the default engine, the filter, loads no cells: its model is named by its noise model's digest
        assert doc["model"]["name"] == "filter" and len(doc["model"]["sha256"]) == 64
        from fusiond.core.estimator import KERNEL  # the daemon runs the same build as this process

        assert doc["model"]["kernel"] == KERNEL
        assert ("fusiond/core/_ekf.c" in doc["model"]["not_compiled"]) == (KERNEL != "c")  # the one list's
        ingest, publish = addr_of(doc["ingest"]), addr_of(doc["publish"])
        receiver = PoseReceiver(publish)
        receiver.start()
        _wait(lambda: receiver.acks >= 1, 5, "ack")

        sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        session, sim_t0 = simulated_session()
        start_us = time.time_ns() // 1000
        for dg in session:  # paced at real time: sent at its simulated arrival instant
            lag = (dg.arrival_us - sim_t0 + start_us - time.time_ns() // 1000) / 1e6
            if lag > 0:
                time.sleep(lag)
            sensor.sendto(dg.data, ingest)
        sent = {k: sum(1 for d in session if d.stream == k) for k in ("imu", "dmp", "pos")}
        imu_seqs = {dev: sorted({decode(d.data).seq for d in session if d.stream == "imu" and d.dev == dev})
                    for dev in range(STYLUSES)}
        sensor.sendto(b"\x00not a message", ingest)  # one bad datagram: counted and recorded
        sensor.close()
        doc = _wait(lambda: (lambda d: d if d["sources"]["imu"]["packets"] == sent["imu"]
                             and d["rejected"]["bad_msgpack"] == 1 else None)(query(status_path)),
                    5, "all datagrams handled")
        _wait(lambda: len(receiver.poses) >= doc["published"], 5, "poses")
        receiver.stop.set()
        receiver.join(2)

        # per stylus: a pose for every IMU sample sent after initialization, in order
        for dev in range(STYLUSES):
            got = [p.imu_seq for p in receiver.poses if p.dev == dev]
            assert got, f"no pose for stylus {dev}"
            assert got == sorted(set(got)), "poses out of order or repeated"
            expected = [q for q in imu_seqs[dev] if q >= got[0]]
            # or merged into the next pose (ov) where the daemon fell behind (docs/PROTOCOL.md)
            covered = {p.imu_seq - k for p in receiver.poses if p.dev == dev for k in range(p.ov or 1)}
            missing = sorted(set(expected) - covered)
            assert not missing, (dev, missing[:10])
            assert [p.seq for p in receiver.poses if p.dev == dev] == list(range(len(got)))
        seqs = [p.imu_seq for p in receiver.poses]
        assert all(p.lat >= 0 for p in receiver.poses)
        assert all(abs(sum(c * c for c in p.q) - 1.0) < 1e-6 for p in receiver.poses)

        # the status document after the session
        assert doc["ticks"] == len(seqs) and doc["published"] == len(seqs)
        assert doc["state"] in ("tracking", "degraded")  # degraded once the streams have stopped
        assert doc["sources"]["dmp"]["packets"] == sent["dmp"] and doc["sources"]["pos"]["packets"] == sent["pos"]
        # rate over the last 1 s window: the test's pacing jitters on a loaded machine
        assert doc["sources"]["imu"]["rate_hz"] == pytest.approx(STYLUSES * IMU_HZ, rel=0.5)
        assert set(doc["styluses"]) == {str(d) for d in range(STYLUSES)}
        for dev in range(STYLUSES):
            st = doc["styluses"][str(dev)]
            assert st["poses"] == sum(1 for p in receiver.poses if p.dev == dev)
            assert set(st["cases"]) == {"imu_only", "pos_fix", "ori_fix", "both"}
        table = render(doc)  # the human form of `fusiond status` on a real document
        assert doc["state"].upper() in table and all(f"\n{d}    " in table for d in range(STYLUSES))
        print(table)
        print("batches:", doc["batches"])
        lat = doc["tick_latency_us"]
        assert lat["n"] == len(seqs) and 0 < lat["p50"] <= lat["p99"] <= lat["max"]
        print(f"tick latency over {lat['n']} poses: p50 {lat['p50']} us, p99 {lat['p99']} us, max {lat['max']} us")
        assert any(n == "WATCHDOG=1" for n in drain_notes())

        # SIGHUP: live settings applied, the rest reported; the daemon keeps answering
        conf.write_text('[publish]\nmax_subscribers = 2\n[ingest]\nrcvbuf_bytes = 1048576\n')
        proc.send_signal(signal.SIGHUP)
        time.sleep(0.2)
        assert query(status_path)["ticks"] == len(seqs)

        # SIGTERM: clean exit 0, recorder flushed, socket removed
        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
        print(f"SIGTERM -> exit {rc} in {time.monotonic() - t_term:.3f} s")
        err = proc.stderr.read()
        assert rc == 0, err
        assert "SIGHUP: reloaded" in err and "needs a restart: ingest.rcvbuf_bytes" in err, err
        assert "STOPPING=1" in drain_notes()
        assert not os.path.exists(status_path)
    finally:
        stop_all(proc, receiver)
        notify.close()

    from fusiond.recording import read_datagrams
    from fusiond.replay import replay

    recorded = list(read_datagrams(rec_path))
    topics = [d.stream for d in recorded]
    # every IMU datagram, + the rejected one; samples the daemon merged because it fell behind (a loaded
    # machine) are recorded as the one merged sample the core was given, which says how many it stands for
    from fusiond.protocol.limits import ProtocolError

    def n_of(d):
        try:
            return decode(d.data).n or 1
        except ProtocolError:
            return 1

    assert sum(n_of(d) for d in recorded if d.stream == "imu") == sent["imu"] + 1
    # (older DMP orientations of a stylus that was behind are left out, and counted)
    assert topics.count("dmp") + doc["overload"]["dropped_dmp"] == sent["dmp"] and topics.count("pos") == sent["pos"]
    assert topics.count("pose") == len(seqs)
    # replay of the recording with the same models reproduces the published poses exactly
    res = replay(rec_path, model_dir)
    key = lambda p: (p.dev, p.imu_seq)  # noqa: E731 (order across styluses may differ: batches)
    live = sorted(receiver.poses, key=key)
    again = sorted(res.poses, key=key)
    assert [key(p) for p in again] == [key(p) for p in live]
    np.testing.assert_array_equal(np.array([p.p for p in again], dtype=float), np.array([p.p for p in live]))
    np.testing.assert_array_equal(np.array([p.q for p in again], dtype=float), np.array([p.q for p in live]))


def test_missing_model_exits_3_saying_how_to_train_one(tmp_path):
    empty = tmp_path / "models"
    empty.mkdir()
    conf = tmp_path / "cascade.toml"  # an engine that runs learned cells (the filter needs none)
    conf.write_text('[fusion]\nestimator = "cascade"\n')
    r = subprocess.run([sys.executable, "-m", "fusiond", "run", "--ingest", "127.0.0.1:0", "--publish", "127.0.0.1:0",
                        "--status-socket", str(tmp_path / "s.sock"), "--model", str(empty), "--config", str(conf)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 3, r.stderr
    assert "fusiond train" in r.stderr and str(empty) in r.stderr
    assert not (tmp_path / "s.sock").exists()  # nothing was bound


def test_bad_config_file_exits_2_naming_file_key_and_reason(tmp_path):
    conf = tmp_path / "bad.toml"
    conf.write_text('[ingest]\nlisten = "nowhere"\n')
    r = subprocess.run([sys.executable, "-m", "fusiond", "run", "--config", str(conf)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert str(conf) in r.stderr and "ingest.listen" in r.stderr and "HOST:PORT" in r.stderr
