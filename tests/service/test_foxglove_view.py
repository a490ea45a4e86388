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
