"""The status tells the truth, live: ``fusiond run`` on loopback, fed a paced simulated session, then a second one.

One daemon, one stylus.  A subscriber receives every pose of the first session; checked:
the status's ``cases`` are the published poses counted by their ``m`` flags, the IMU fix age
while streaming is a few ms, and once the data stops the stylus row and the daemon agree
(``degraded``, with the reason).  Then a second simulated session is sent to the same daemon
(what ``fusiond simulate --to`` run twice does: both controllers restart, new clocks, new
seqs): the restart is logged, counted, and the fixes of the second run are used.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import time

import pytest

from fusiond.protocol.codec import decode
from fusiond.protocol.messages import M_ORI, M_POS
from helpers.live import PoseReceiver, addr_of, start_daemon, status_or_none, stop_all
from helpers.live import wait_for as _wait

pytestmark = pytest.mark.integration

SEEDS = (2430, 2431)
DURATION_S = (3.0, 3.0)


def _send(sess, ingest, status_path, mid_s=None):
    """Send a session paced as simulated; returns the status read ``mid_s`` into it (if given)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = sess.datagrams[0].arrival_us
    start = time.time_ns() // 1000
    mid = None
    for d in sess.datagrams:
        lag = (d.arrival_us - t0 + start - time.time_ns() // 1000) / 1e6
        if lag > 0:
            time.sleep(lag)
        sock.sendto(d.data, ingest)
        if mid_s is not None and mid is None and d.arrival_us - t0 > mid_s * 1e6:
            mid = status_or_none(status_path)
    sock.close()
    return mid


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    from fusiond.sim import simulate

    tmp = tmp_path_factory.mktemp("status_live")
    sessions = [simulate(seed, dur) for seed, dur in zip(SEEDS, DURATION_S)]
    status_path = str(tmp / "status.sock")
    proc, before = start_daemon(["--log-level", "warning"], status_path, tmp, stderr=subprocess.PIPE)
    receiver = None
    out = {}
    try:
        ingest = addr_of(before["ingest"])
        receiver = PoseReceiver(addr_of(before["publish"]))
        receiver.start()
        _wait(lambda: receiver.acks >= 1, 10, "the subscription's ack")
        out["mid"] = _send(sessions[0], ingest, status_path, mid_s=2.0)
        n_imu = sum(1 for d in sessions[0].datagrams if d.stream == "imu")
        out["end"] = _wait(lambda: (lambda s: s if s and s["sources"]["imu"]["packets"] == n_imu else None)(
            status_or_none(status_path)), 30, "every IMU datagram handled")
        _wait(lambda: len(receiver.poses) >= out["end"]["published"], 5, "every published pose")
        out["poses_first"] = list(receiver.poses)
        out["first"] = status_or_none(status_path)
        time.sleep(1.3)  # the data stopped: past the stale window
        out["quiet"] = status_or_none(status_path)
        _send(sessions[1], ingest, status_path)
        n_imu2 = n_imu + sum(1 for d in sessions[1].datagrams if d.stream == "imu")
        _wait(lambda: (lambda s: s if s and s["sources"]["imu"]["packets"] == n_imu2 else None)(
            status_or_none(status_path)), 30, "every IMU datagram of the second run handled")
        time.sleep(0.3)
        out["second"] = status_or_none(status_path)
        receiver.stop.set()
        receiver.join(2)
        proc.send_signal(signal.SIGTERM)
        out["rc"] = proc.wait(timeout=15)
    finally:
        stop_all(proc, receiver)
    out["stderr"] = proc.stderr.read()
    out["poses"] = list(receiver.poses)
    out["sessions"] = sessions
    return out


def test_status_cases_are_the_published_poses_counted_by_their_flags(live):
    st = live["first"]["styluses"]["0"]
    poses = [p for p in live["poses_first"] if p.dev == 0]
    assert live["first"]["published"] == len(poses) > 300
    flags = {"imu_only": 0, "pos_fix": 0, "ori_fix": 0, "both": 0}
    for p in poses:
        flags[("imu_only", "pos_fix", "ori_fix", "both")[p.m & (M_POS | M_ORI)]] += 1
    assert st["cases"] == flags
    assert flags["pos_fix"] + flags["both"] > 30  # stereo fixes (all late, by rewind) counted where they took effect


def test_imu_fix_age_while_streaming_is_a_few_ms(live):
    ages = live["mid"]["styluses"]["0"]["last_fix_age_ms"]
    assert live["mid"]["styluses"]["0"]["state"] == "tracking"
    assert 0 <= ages["imu"] < 50 and ages["dmp"] < 100 and ages["pos"] < 250, ages


def test_once_the_data_stops_the_stylus_and_the_daemon_agree_and_say_why(live):
    doc = live["quiet"]
    st = doc["styluses"]["0"]
    assert doc["state"] == "degraded" and st["state"] == "degraded"
    assert "imu" in st["degraded"]
    assert doc["state_reason"].startswith("no sensor data for") and "every stream stopped" in doc["state_reason"]
    from fusiond.service.status_cli import render

    text = render(doc)
    assert "state DEGRADED (no sensor data for" in text and "degraded(" in text


def test_a_second_simulator_run_is_logged_as_a_restart_and_its_fixes_are_used(live):
    assert live["rc"] == 0
    doc = live["second"]
    st = doc["styluses"]["0"]
    restarts = st["restarts"]
    assert restarts["imu"] + restarts["dmp"] + restarts["pos"] >= 1 or st["clock"]["imu"]["resets"] >= 1
    if restarts["imu"]:
        assert "inertial controller (imu stream) restarted" in live["stderr"], live["stderr"]
    assert st["drops"]["imu_missing"] < 50  # a restart is not counted as lost samples
    assert st["state"] == "tracking"
    # the second run's poses carry stereo fixes at about their rate once it is 1 s in
    sess = live["sessions"][1]
    n_fix = sum(1 for d in sess.datagrams if d.stream == "pos" and decode(d.data).p is not None)
    second = [p for p in live["poses"][len(live["poses_first"]):] if p.dev == 0]
    assert len(second) > 400
    t_end = second[-1].ts
    late = [p for p in second if p.ts > t_end - 1.8e6]  # the last 1.8 s of 3 s
    n_pos = sum(1 for p in late if p.m & M_POS)
    assert n_pos >= 0.8 * n_fix * 1.8 / DURATION_S[1], (n_pos, n_fix)
