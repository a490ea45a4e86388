"""Graceful overload, live: ``fusiond run`` with its core slowed on purpose to twice what the stream allows.

Two styluses at 1 kHz give the core 500 us per IMU tick; ``[core] slow_tick_us = 1000`` makes
every tick cost that plus the real work.  Queued one by one, the backlog would grow by half a
second per second.  Checked: the daemon merges the stale samples instead (every sample is
published or merged into a published pose, flagged ``ov``), the poses' age stays bounded
over the run instead of growing, the status document says why, and the recording replays to
the published poses field for field (the merged samples included).
"""

from __future__ import annotations

import signal
import socket
import subprocess
import time

import numpy as np
import pytest

from fusiond.protocol.codec import decode
from helpers.live import PoseReceiver, addr_of, start_daemon, status_or_none, stop_all
from helpers.live import wait_for as _wait

pytestmark = pytest.mark.integration

SEED = 2310
DURATION_S = 3.0
STYLUSES = 2


@pytest.fixture(scope="module")
def overloaded(tmp_path_factory):
    from fusiond.sim import SimConfig, simulate

    tmp = tmp_path_factory.mktemp("overload")
    sess = simulate(SEED, DURATION_S, STYLUSES, SimConfig(imu_rate_hz=1000))
    conf = tmp / "slow.toml"
    conf.write_text("[core]\nslow_tick_us = 1000\n")
    status_path = str(tmp / "status.sock")
    rec = tmp / "live.mcap"
    proc, before = start_daemon(["--config", str(conf), "--record", str(rec), "--log-level", "warning"],
                                status_path, tmp, stderr=subprocess.PIPE)
    receiver = None
    try:
        ingest = addr_of(before["ingest"])
        receiver = PoseReceiver(addr_of(before["publish"]))
        receiver.start()
        _wait(lambda: receiver.acks >= 1, 10, "the subscription's ack")
        sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t0 = sess.datagrams[0].arrival_us
        start = time.time_ns() // 1000
        for d in sess.datagrams:
            lag = (d.arrival_us - t0 + start - time.time_ns() // 1000) / 1e6
            if lag > 0:
                time.sleep(lag)
            sensor.sendto(d.data, ingest)
        sensor.close()
        n_imu = sum(1 for d in sess.datagrams if d.stream == "imu")
        doc = _wait(lambda: (lambda s: s if s and s["sources"]["imu"]["packets"] == n_imu else None)(
            status_or_none(status_path)), 30, "every IMU datagram handled")
        time.sleep(0.5)
        doc = status_or_none(status_path)
        receiver.stop.set()
        receiver.join(2)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=15)
    finally:
        stop_all(proc, receiver)
    sent = [(d.dev, decode(d.data).seq) for d in sess.datagrams if d.stream == "imu"]
    return dict(poses=list(receiver.poses), rx_us=list(receiver.rx_us), status=doc, rc=rc, record=rec, sent=sent,
                stderr=proc.stderr.read(), t_end_us=start + (sess.datagrams[-1].arrival_us - t0))


def test_overloaded_daemon_merges_stale_samples_and_says_why(overloaded):
    doc, poses = overloaded["status"], overloaded["poses"]
    assert overloaded["rc"] == 0
    ov = doc["overload"]
    assert ov["merged_imu"] > 0 and ov["events"] > 0 and ov["reason"]
    assert any("overloaded" in w for w in doc["warnings"])
    merged = [p for p in poses if p.ov]
    assert merged and all(p.ov >= 2 for p in merged)
    # the shell's count includes merges before a stylus's first pose (they publish nothing)
    assert 0.8 * ov["merged_imu"] <= sum(p.ov - 1 for p in merged) <= ov["merged_imu"]
    # nothing lost: every sample after a stylus's first pose was published or merged into a published pose
    first, covered = {}, set()
    for p in poses:
        first.setdefault(p.dev, p.imu_seq)
        covered.update((p.dev, (p.imu_seq - k) & 0xFFFFFFFF) for k in range(p.ov or 1))
    missing = [(d, s) for d, s in overloaded["sent"] if d in first and s >= first[d] and (d, s) not in covered]
    # (a sample that arrives after its successor was ticked is dropped as out of order, as without overload)
    late = sum(st["drops"]["imu_out_of_order"] + st["drops"]["imu_duplicate"] for st in doc["styluses"].values())
    assert len(first) == STYLUSES and len(missing) <= late


def test_overload_keeps_the_pose_age_bounded_instead_of_growing(overloaded):
    poses, rx = overloaded["poses"], np.array(overloaded["rx_us"])
    age_ms = (rx - np.array([p.ts for p in poses])) / 1000.0
    last_s = rx >= overloaded["t_end_us"] - 1_000_000
    # queued one by one, a core twice too slow would end the run ~1.5 s behind; merged, the age is
    # that of one wakeup's work (measured: median 3-5 ms, max of the last second 10-25 ms)
    assert np.median(age_ms) < 60.0
    assert last_s.sum() > 100 and np.max(age_ms[last_s]) < 250.0


def test_replay_of_an_overloaded_run_gives_its_poses_merged_samples_included(overloaded):
    from fusiond.replay import replay

    res = replay(overloaded["record"])

    def key(p):
        ts = p.ts_us if hasattr(p, "ts_us") else p.ts
        ov = p.merged if hasattr(p, "merged") else p.ov
        return (p.dev, p.imu_seq, ts, tuple(p.p), tuple(p.q), int(p.m), ov)

    assert [key(p) for p in res.poses] == [key(p) for p in overloaded["poses"]]
