"""The live view (``fusiond run --foxglove``): a WebSocket client speaking the Foxglove protocol
(the foxglove.sdk.v1 subprotocol of the Foxglove SDK, formerly foxglove.websocket.v1) subscribes to every advertised channel and receives the poses, fixes, scene and status,
each decoding with the schema its channel advertised."""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time

import pytest

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

from helpers.live import addr_of, start_daemon, stop_all  # noqa: E402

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
        url = before["foxglove"]
        assert url and url.startswith("ws://127.0.0.1:")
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
    """Stands for FoxgloveLog: what the view hands over, call by call."""

    workspace_mm = None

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


def _view(fixes: str, view_hz: float = 20.0):
    import types

    from fusiond.protocol.limits import DEFAULT_LIMITS
    from fusiond.service.config import FoxgloveConfig
    from fusiond.service.foxglove_view import LiveView

    published: list = []
    d = types.SimpleNamespace(limits=DEFAULT_LIMITS, publish=published.extend, _admit=lambda data, addr, now: data,
                              status_document=lambda: {"state": "tracking"})
    view = LiveView(d, FoxgloveConfig(listen="127.0.0.1:0", view_hz=view_hz, fixes=fixes))
    view.log.close()
    view.log = _Recorder()
    view.attach(types.SimpleNamespace(call_later=lambda *a: None))
    return view, d, published


def _feed(d, n: int) -> None:
    """``n`` ticks of one stylus at 200 Hz: an IMU sample and a pose each, a DMP orientation every 2nd, a stereo
    fix every 10th (a nil one between)."""
    from fusiond.core.poses import PoseEstimate
    from fusiond.protocol.messages import Dmp, Imu, Pos

    t0 = 1_700_000_000_000_000
    for i in range(1, n + 1):
        now = t0 + 5000 * i
        d._admit(Imu(0, i, now, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)), None, now)
        if i % 2 == 0:
            d._admit(Dmp(0, i, now, (1.0, 0.0, 0.0, 0.0)), None, now)
        if i % 10 == 0:
            d._admit(Pos(0, i, now, (10.0, 20.0, 30.0)), None, now)
        if i % 10 == 1:
            d._admit(Pos(0, i, now, None), None, now)  # the cameras lost it
        d.publish([PoseEstimate(0, i, now, (1.0, 2.0, float(i)), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, now,
                                0.3, 0.1)])


def test_view_hands_over_the_newest_pose_and_newest_fixes_once_per_view_period():
    view, d, published = _view("newest", view_hz=20.0)
    try:
        _feed(d, 200)  # 1 s at 200 Hz
    finally:
        view.close()
    assert len(published) == 200  # every pose still published, first
    calls = view.log.calls
    poses = [a for name, a in calls if name == "pose"]
    assert len(poses) == 20  # 20 Hz: one flush every 10 poses (the first pose starts one)
    assert [p[2][2] for p in poses] == [float(i) for i in range(1, 200, 10)]  # the newest pose at each flush
    assert [name for name, _ in calls].count("begin") == [name for name, _ in calls].count("commit") == 20
    dmps = [a for name, a in calls if name == "dmp"]
    stereo = [a for name, a in calls if name == "stereo"]
    assert len(dmps) == 19 and [a[1] for a in dmps] == [1_700_000_000_000_000 + 5000 * i for i in range(10, 200, 10)]  # the newest of each period's 5
    assert len(stereo) == 19 and all(a[2] == (10.0, 20.0, 30.0) for a in stereo)  # a nil fix after it hides none
    scenes = [a for name, a in calls if name == "scene"]
    assert len(scenes) == 10  # at most 10 Hz


def test_view_with_all_fixes_hands_over_every_fix_as_it_arrived():
    view, d, _ = _view("all", view_hz=20.0)
    try:
        _feed(d, 200)
    finally:
        view.close()
    calls = view.log.calls
    assert len([a for name, a in calls if name == "dmp"]) == 95  # all but the 5 waiting since the last flush
    assert len([a for name, a in calls if name == "stereo"]) == 19  # every real fix (nil ones are not logged)
