"""The live view (``fusiond run --foxglove``): a WebSocket client speaking the Foxglove protocol
(the foxglove.sdk.v1 subprotocol of the Foxglove SDK, formerly foxglove.websocket.v1) subscribes to every advertised channel and receives the poses, fixes, scene and status,
each decoding with the schema its channel advertised; the view lives in a process of its own, fed by the daemon
at the view rate (a full feed drops, a dead view leaves the daemon tracking, a dead daemon ends the view)."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import threading
import time
import types

import pytest

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

from helpers.live import addr_of, start_daemon, status_or_none, stop_all, wait_for  # noqa: E402

pytestmark = pytest.mark.integration


def _stream(items, ingest, stop: threading.Event) -> None:
    sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0, start = items[0].log_time_us, time.time_ns() // 1000
    for it in items:
        if stop.is_set():
            break
        lag = (it.log_time_us - t0 + start - time.time_ns() // 1000) / 1e6
        if lag > 0:
            time.sleep(lag)
        sensor.sendto(it.data, ingest)
    sensor.close()


def test_foxglove_client_receives_poses_scene_and_status_decoding_with_their_schemas(tmp_path, acc):
    from fusiond.foxglove_ws import decoder, messages
    from fusiond.sim import simulate

    items = acc.session_items(simulate(seed=2, duration_s=12.0, styluses=1))
    items = [it for it in items if it.stream != "truth"]
    err = open(tmp_path / "daemon.err", "w")
    proc, before = start_daemon(["--foxglove", "127.0.0.1:0"], str(tmp_path / "s.sock"), tmp_path,
                                stdout=subprocess.DEVNULL, stderr=err)
    stop = threading.Event()
    got: dict[str, list] = {}
    topics: set[str] = set()
    try:
        # the view's process starts once the daemon answers; the status gives its URL once it serves
        url = wait_for(lambda: (status_or_none(str(tmp_path / "s.sock")) or {}).get("foxglove"), 30, "the view's URL")
        assert url.startswith("ws://127.0.0.1:") and before["foxglove_view"]["state"] in ("starting", "serving")
        sender = threading.Thread(target=_stream, args=(items, addr_of(before["ingest"]), stop), daemon=True)
        sender.start()
        want = {"/stylus/0/pose", "/stylus/0/stereo", "/stylus/0/dmp", "/stylus/0/sigma", "/scene", "/status"}
        decoders: dict[int, object] = {}
        end = time.monotonic() + 30

        def done() -> bool:
            return time.monotonic() > end or all(len(got.get(t, ())) >= 3 for t in want)

        for ch, _log_ns, payload in messages(url, until=done, recv_timeout_s=1.0):
            topics.add(ch["topic"])
            decode = decoders.get(ch["id"]) or decoders.setdefault(ch["id"], decoder(ch))
            got.setdefault(ch["topic"], []).append((ch["schemaName"], decode(payload)))
    finally:
        stop.set()
        stop_all(proc)
    err.close()
    assert want <= set(got), (sorted(want - set(got)), sorted(topics), (tmp_path / "daemon.err").read_text()[-1500:])
    assert {n for n, _ in got["/stylus/0/pose"]} == {"foxglove.PoseInFrame"}
    assert {n for n, _ in got["/stylus/0/stereo"]} == {"foxglove.Point3InFrame"}
    assert {n for n, _ in got["/scene"]} == {"foxglove.SceneUpdate"}
    pose = got["/stylus/0/pose"][-1][1]
    assert pose.frame_id == "fusion" and abs(pose.pose.orientation.w) <= 1.0
    scene = got["/scene"][-1][1]
    ids = {e.id for e in scene.entities}
    assert {"workspace", "stylus/0"} <= ids
    cyl = next(e for e in scene.entities if e.id == "stylus/0").cylinders[0]
    assert cyl.size.z == pytest.approx(0.14)
    status = got["/status"][-1][1]
    assert status["state"] in ("initializing", "tracking", "degraded") and "ticks" in status
    assert got["/stylus/0/sigma"][-1][1]["ps_mm"] is not None


def test_camera_positions_come_from_the_stereo_registration(tmp_path):
    import numpy as np

    from fusiond.foxglove_log import cameras_from_registration

    # right camera 150 mm to the right of the left one (X_r = X_l + T with T = (-150, 0, 0)); the rig 500 mm up
    calib = {"R": np.eye(3).tolist(), "T_mm": [-150.0, 0.0, 0.0],
             "rig_to_enu": {"R": np.eye(3).tolist(), "t_mm": [0.0, 0.0, 500.0]}}
    path = tmp_path / "stereo.json"
    path.write_text(json.dumps(calib))
    left, right = cameras_from_registration(path)
    assert left == pytest.approx((0.0, 0.0, 500.0)) and right == pytest.approx((150.0, 0.0, 500.0))


class _Recorder:
    """Stands for FoxgloveLog: what the view's process hands over, call by call."""

    workspace_mm = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))

    def __init__(self) -> None:
        self.calls: list = []
        self.last: dict = {}

    def __getattr__(self, name):
        def record(*a):
            self.calls.append((name, a))
            if name == "pose":
                self.last[a[0]] = a
        return record

    def close(self) -> None:
        pass


T0 = 1_700_000_000_000_000


def _daemon_with_view(tmp_path, svc, fixes: str = "newest", view_hz: float = 20.0, sndbuf: int | None = None):
    """A daemon (not started) whose live view feeds one end of a socket pair; the other end for the test."""
    from fusiond.service.config import FoxgloveConfig
    from fusiond.service.daemon import Daemon
    from fusiond.service.foxglove_view import LiveView

    d = Daemon(svc.loopback_config(tmp_path), engine_factory=lambda c: (svc.FakeFusion(), svc.MODEL), env={})
    view = LiveView(d, FoxgloveConfig(listen="127.0.0.1:0", view_hz=view_hz, fixes=fixes))
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    if sndbuf:
        ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, sndbuf)
    view.feed(ours)
    d.view = view
    return d, view, theirs


def _tick(d, i: int, svc) -> None:
    """Tick ``i`` of one stylus at 200 Hz through the daemon's own ``_admit`` and ``publish``: an IMU datagram and its
    pose, a DMP orientation every 2nd, a stereo fix every 10th (a nil one between)."""
    from fusiond.protocol.codec import encode
    from fusiond.protocol.messages import Dmp, Imu, Pos

    now, addr = T0 + 5000 * i, ("127.0.0.1", 40000)
    d._admit(encode(Imu(0, i, now, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0))), addr, now)
    if i % 2 == 0:
        d._admit(encode(Dmp(0, i, now, (1.0, 0.0, 0.0, 0.0))), addr, now)
    if i % 10 == 0:
        d._admit(encode(Pos(0, i, now, (10.0, 20.0, 30.0))), addr, now)
    if i % 10 == 1:
        d._admit(encode(Pos(0, i, now, None)), addr, now)  # the cameras lost it
    d.publish([svc.PoseEstimate(0, i, now, (1.0, 2.0, float(i)), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, now,
                                0.3, 0.1)])


def _frames(sock) -> list:
    """Every frame waiting at the test's end of the feed, each as its records."""
    from fusiond.service.view_process import FRAME_MAX, records

    sock.setblocking(False)
    out = []
    while True:
        try:
            out.append(list(records(sock.recv(FRAME_MAX + 1))))
        except BlockingIOError:
            return out


def test_the_tick_path_forwards_only_at_the_view_rate(tmp_path, svc):
    from fusiond.protocol.codec import decode
    from fusiond.service.view_process import DMP, POS, POSE, TICK

    d, view, theirs = _daemon_with_view(tmp_path, svc)
    for i in range(1, 201):  # 1 s at 200 Hz, on the daemon clock of the arrivals
        _tick(d, i, svc)
    frames = _frames(theirs)
    assert d.ticks == 200  # every pose still published (counted) first
    assert len(frames) == 20 == view.counts["frames"]  # 20 Hz: one frame every 10 poses (the first pose starts one)
    assert all(f[0][0] == TICK for f in frames)
    poses = [decode(p) for f in frames for k, _, p in f if k == POSE]
    assert [p.p[2] for p in poses] == [float(i) for i in range(1, 200, 10)]  # the newest pose at each frame
    assert poses[-1].p_sigma == pytest.approx(0.3) and poses[-1].q_sigma == pytest.approx(0.1)
    dmps = [(t, decode(p)) for f in frames for k, t, p in f if k == DMP]
    assert [t for t, _ in dmps] == [T0 + 5000 * i for i in range(10, 200, 10)]  # the newest of each period's 5, as it arrived
    stereo = [decode(p) for f in frames for k, _, p in f if k == POS]
    assert len(stereo) == 19 and all(m.p == (10.0, 20.0, 30.0) for m in stereo)  # a nil fix after it hides none
    theirs.close()


def test_a_published_pose_reaches_the_view_as_the_bytes_published_without_encoding_it_again(tmp_path, svc,
                                                                                            monkeypatch):
    from fusiond.protocol.codec import decode
    from fusiond.service import foxglove_view
    from fusiond.service.view_process import POSE

    d, view, theirs = _daemon_with_view(tmp_path, svc)
    published: list = []
    d.recorder = types.SimpleNamespace(add=published.append)  # someone takes the poses: each is encoded once
    monkeypatch.setattr(foxglove_view, "pose_datagram", lambda *a: pytest.fail("the view encoded a published pose"))
    for i in range(1, 21):
        _tick(d, i, svc)
    sent = {decode(data).imu_seq: data for topic, data, _, _ in published if topic == "pose"}
    poses = [p for f in _frames(theirs) for k, _, p in f if k == POSE]
    assert len(sent) == 20 and len(poses) == 2
    assert [decode(p).imu_seq for p in poses] == [1, 11] and all(p == sent[decode(p).imu_seq] for p in poses)
    theirs.close()


def test_the_view_process_logs_the_frames_newest_pose_fixes_and_the_scene_at_most_at_10_hz(tmp_path, svc):
    from fusiond.service.view_process import FRAME_MAX, ViewSink

    d, view, theirs = _daemon_with_view(tmp_path, svc)
    for i in range(1, 201):
        _tick(d, i, svc)
    sink = ViewSink(_Recorder(), view.view_hz)

    theirs.setblocking(False)
    while True:
        try:
            sink.frame(theirs.recv(FRAME_MAX + 1))
        except BlockingIOError:
            break
    calls = sink.log.calls
    names = [n for n, _ in calls]
    assert names.count("pose") == 20 and names.count("begin") == names.count("commit") == 20
    assert [a[2][2] for n, a in calls if n == "pose"] == [float(i) for i in range(1, 200, 10)]
    assert names.count("dmp") == 19 and names.count("stereo") == 19
    assert names.count("scene") == 10  # at most 10 Hz
    assert sink.counts["bad"] == 0
    theirs.close()


def test_the_view_process_takes_every_waiting_frame_without_waiting_and_sees_the_feed_end():
    from fusiond.service.view_process import TICK, ViewSink, drain, record

    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    sink = ViewSink(_Recorder(), 20.0)
    assert drain(theirs, sink) is True and sink.counts["frames"] == 0  # nothing waiting: back at once
    for t in range(3):
        ours.send(record(TICK, T0 + t))
    ours.send(b"\x01 cut")  # a broken frame is counted, never the end of the view
    assert drain(theirs, sink) is True and sink.counts["frames"] == 4 and sink.counts["bad"] == 1
    ours.close()  # the daemon stopped or died
    assert drain(theirs, sink) is False
    theirs.close()


def test_view_with_all_fixes_forwards_every_fix_as_it_arrived(tmp_path, svc):
    from fusiond.service.view_process import DMP, POS

    d, view, theirs = _daemon_with_view(tmp_path, svc, fixes="all")
    for i in range(1, 201):
        _tick(d, i, svc)
    frames = _frames(theirs)
    kinds = [k for f in frames for k, _, _ in f]
    assert kinds.count(DMP) == 95  # all but the 5 waiting since the last frame
    assert kinds.count(POS) == 19 + 20  # every fix but the last, nil ones too (the view's process skips those)
    theirs.close()


def test_the_status_document_goes_once_a_second_from_the_views_own_timer(tmp_path, svc):
    from fusiond.service.view_process import STATUS

    d, view, theirs = _daemon_with_view(tmp_path, svc)
    timers: list = []
    view._loop = types.SimpleNamespace(call_later=lambda s, fn: timers.append(s))
    view._tick()
    view._tick()  # within the second: no second status
    (frame,) = _frames(theirs)
    (kind, _, payload), = frame
    assert kind == STATUS and json.loads(payload)["foxglove_view"]["state"] == "serving"
    assert timers == [1.0, 1.0]
    theirs.close()


def test_while_poses_flow_the_status_rides_in_a_frame_after_a_publish_and_the_timer_sends_nothing(tmp_path, svc):
    import time

    from fusiond.service.view_process import POSE, STATUS

    d, view, theirs = _daemon_with_view(tmp_path, svc)
    for i in range(1, 41):  # 4 frames within the same second
        _tick(d, i, svc)
    frames = _frames(theirs)
    assert len(frames) == 4
    assert [[k for k, _, _ in f].count(STATUS) for f in frames] == [1, 0, 0, 0]
    assert view.counts["feed_cpu_us"] > 0  # the frames' building (the status inside) counted on the main thread
    (status,) = [json.loads(p) for k, _, p in frames[0] if k == STATUS]
    assert status["foxglove_view"]["state"] == "serving" and POSE in [k for k, _, _ in frames[0]]
    timers: list = []
    view._loop = types.SimpleNamespace(call_later=lambda s, fn: timers.append(s))
    view._last_status = 0.0  # a status is due, but the next frame (due soon) carries it
    view.due_us = time.time_ns() // 1000 + 10_000
    view._tick()
    assert _frames(theirs) == [] and timers == [1.0]
    theirs.close()


def test_a_full_view_feed_drops_and_counts_rather_than_blocking(tmp_path, svc):
    d, view, theirs = _daemon_with_view(tmp_path, svc, sndbuf=4096)  # nobody reads the other end
    n = 2000
    for i in range(1, 10 * n + 1):  # n view periods
        _tick(d, i, svc)
    c = view.counts
    assert c["frames"] + c["dropped"] == n and c["dropped"] > 0 and c["frames"] > 0
    assert d.ticks == 10 * n and view.state == "serving"  # the daemon went on; a full feed is not a dead view
    theirs.close()


def test_a_view_whose_feed_closed_is_failed_once_and_the_tick_path_goes_on(tmp_path, svc, caplog):
    d, view, theirs = _daemon_with_view(tmp_path, svc)
    theirs.close()  # the view's process died
    with caplog.at_level("ERROR", logger="fusiond"):
        for i in range(1, 101):
            _tick(d, i, svc)
    assert view.state == "failed" and d.ticks == 100
    assert [r for r in caplog.records if "live view" in r.getMessage()].__len__() == 1
    assert "goes on tracking" in d.warnings["foxglove"]
    assert view.url is None and view.status()["state"] == "failed"


def test_a_missing_sdk_is_found_without_importing_it(monkeypatch):
    import importlib.util

    from fusiond.service.foxglove_view import sdk_missing

    assert sdk_missing() is None
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    assert sdk_missing() == "No module named 'foxglove'"


def test_the_view_process_never_imports_torch():
    code = ("import sys; from fusiond.service import view_process; view_process.import_sdk(); "
            "print(sorted(m for m in ('torch', 'numpy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "torch" not in out.stdout


_PRIORITY = ("import os, sys\n"
             "from fusiond.service import view_process\n"
             "if sys.argv[1] == 'refused':\n"
             "    real = os.sched_setscheduler\n"
             "    def refuse(pid, policy, param):\n"
             "        if policy == os.SCHED_IDLE:\n"
             "            raise PermissionError(1, 'not here')\n"
             "        return real(pid, policy, param)\n"
             "    os.sched_setscheduler = refuse\n"
             "print(view_process._lower_priority(), os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0))")


@pytest.mark.parametrize("sched_idle", ["allowed", "refused"])
def test_the_view_process_lowers_itself_to_sched_idle_or_else_to_nice_10_never_keeping_a_realtime_policy(sched_idle):
    import os

    # started as a real-time daemon's child would be (chrt --fifo): the view must not inherit that policy
    out = subprocess.run(["chrt", "--fifo", "1", sys.executable, "-c", _PRIORITY, sched_idle], capture_output=True,
                         text=True, timeout=60)
    if out.returncode and "chrt" in out.stderr:
        pytest.skip(f"chrt --fifo not permitted here: {out.stderr.strip()}")
    assert out.returncode == 0, out.stderr
    *said, policy, nice = out.stdout.split()
    if sched_idle == "allowed":
        assert said == ["SCHED_IDLE"] and int(policy) == os.SCHED_IDLE
    else:
        assert said == ["SCHED_OTHER", "nice", "10"] and int(policy) == os.SCHED_OTHER
    assert int(nice) >= 10  # raised either way


def _proc_gone(pid: int) -> bool:
    """``pid`` exited (gone, or a zombie nobody reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def _serving(path: str) -> dict:
    return wait_for(lambda: ((status_or_none(path) or {}).get("foxglove_view") or {}).get("state") == "serving"
                    and status_or_none(path), 30, "the view serving")


@contextlib.contextmanager
def _daemon_serving_its_view(tmp_path, stderr=subprocess.DEVNULL):
    """A live daemon with ``--foxglove`` on an ephemeral port, once its view serves: ``(proc, view pid)``; stopped
    after."""
    path = str(tmp_path / "s.sock")
    proc, _ = start_daemon(["--foxglove", "127.0.0.1:0"], path, tmp_path, stdout=subprocess.DEVNULL, stderr=stderr)
    try:
        yield proc, _serving(path)["foxglove_view"]["pid"]
    finally:
        stop_all(proc)


def test_view_process_exits_when_the_daemon_dies(tmp_path):
    with _daemon_serving_its_view(tmp_path) as (proc, pid):
        assert not _proc_gone(pid)
        proc.kill()  # SIGKILL: no shutdown, the kernel closes the daemon's end of the feed
        proc.wait()
        wait_for(lambda: _proc_gone(pid), 30, "the view process to exit")


def test_the_view_process_and_its_server_threads_run_at_sched_idle(tmp_path):
    import os

    with _daemon_serving_its_view(tmp_path) as (proc, pid):
        threads = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        assert len(threads) > 1  # the SDK's server threads, started after the process lowered itself
        assert {os.sched_getscheduler(t) for t in threads} == {os.SCHED_IDLE}
        assert os.sched_getscheduler(proc.pid) == os.SCHED_OTHER  # the daemon keeps its own


def test_the_daemon_stops_its_view_process_at_shutdown(tmp_path):
    with _daemon_serving_its_view(tmp_path, stderr=subprocess.PIPE) as (proc, pid):
        proc.terminate()
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert _proc_gone(pid)  # stopped (and reaped) before the daemon exited


def test_the_daemon_goes_on_tracking_when_its_view_process_dies(tmp_path, acc):
    import os
    import signal

    from fusiond.sim import simulate

    items = [it for it in acc.session_items(simulate(seed=3, duration_s=8.0, styluses=1)) if it.stream != "truth"]
    path = str(tmp_path / "s.sock")
    err = open(tmp_path / "daemon.err", "w")
    proc, before = start_daemon(["--foxglove", "127.0.0.1:0"], path, tmp_path, stdout=subprocess.DEVNULL, stderr=err)
    stop = threading.Event()
    try:
        pid = _serving(path)["foxglove_view"]["pid"]
        sender = threading.Thread(target=_stream, args=(items, addr_of(before["ingest"]), stop), daemon=True)
        sender.start()
        wait_for(lambda: (status_or_none(path) or {}).get("ticks", 0) > 50, 30, "ticks")
        os.kill(pid, signal.SIGKILL)
        doc = wait_for(lambda: (lambda s: s if s and s["foxglove_view"]["state"] == "failed" else None)(
            status_or_none(path)), 30, "the view failed")
        ticks = doc["ticks"]
        assert doc["foxglove"] is None and any("live view" in w for w in doc["warnings"])
        wait_for(lambda: (status_or_none(path) or {}).get("ticks", 0) > ticks + 50, 30, "ticks after the view died")
        assert proc.poll() is None
    finally:
        stop.set()
        stop_all(proc)
    err.close()
    log = (tmp_path / "daemon.err").read_text()
    assert log.count("live view (Foxglove) on 127.0.0.1:0 is off") == 1, log[-2000:]
    assert "with status -9" in log


def test_a_view_that_cannot_serve_is_reported_and_the_daemon_runs_on(tmp_path):
    taken = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = taken.getsockname()[1]
    path = str(tmp_path / "s.sock")
    proc, _ = start_daemon(["--foxglove", f"127.0.0.1:{port}"], path, tmp_path, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    try:
        doc = wait_for(lambda: (lambda s: s if s and s["foxglove_view"]["state"] == "failed" else None)(
            status_or_none(path)), 30, "the view failed")
        assert doc["foxglove_view"]["error"] and doc["foxglove"] is None
        assert any(f"127.0.0.1:{port} is off" in w for w in doc["warnings"])
        assert proc.poll() is None
    finally:
        stop_all(proc)
        taken.close()


def test_a_stop_signalled_to_the_daemon_and_its_view_together_is_no_failure(tmp_path):
    import os
    import signal

    with _daemon_serving_its_view(tmp_path, stderr=subprocess.PIPE) as (proc, pid):
        os.kill(pid, signal.SIGTERM)  # what systemd does at stop: every process of the service, the view first here
        proc.terminate()
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "is off" not in err and "ERROR" not in err, err[-2000:]
