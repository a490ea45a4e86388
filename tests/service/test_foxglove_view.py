"""The live view (``fusiond run --foxglove``): a WebSocket client speaking the Foxglove protocol
(the foxglove.sdk.v1 subprotocol of the Foxglove SDK, formerly foxglove.websocket.v1) subscribes to every advertised channel and receives the poses, fixes, scene and status,
each decoding with the schema its channel advertised."""

from __future__ import annotations

import base64
import json
import socket
import struct
import subprocess
import threading
import time

import pytest

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

from helpers.live import addr_of, start_daemon, stop_all  # noqa: E402

pytestmark = pytest.mark.integration


def _decoder(ch: dict):
    """A function bytes -> message for an advertised channel (protobuf from its FileDescriptorSet, or JSON)."""
    if ch["encoding"] == "json":
        json.loads(ch["schema"]) if ch["schema"] else None
        return lambda b: json.loads(b)
    assert ch["encoding"] == "protobuf"
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(ch["schemaName"]))
    return cls.FromString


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
    from websockets.sync.client import connect

    from fusiond.sim import simulate

    items = acc.session_items(simulate(seed=2, duration_s=12.0, styluses=1))
    items = [it for it in items if it.stream != "truth"]
    err = open(tmp_path / "daemon.err", "w")
    proc, before = start_daemon(["--foxglove", "127.0.0.1:0"], str(tmp_path / "s.sock"), tmp_path,
                                stdout=subprocess.DEVNULL, stderr=err)
    stop = threading.Event()
    got: dict[str, list] = {}
    try:
        url = before["foxglove"]
        assert url and url.startswith("ws://127.0.0.1:")
        sender = threading.Thread(target=_stream, args=(items, addr_of(before["ingest"]), stop), daemon=True)
        sender.start()
        channels: dict[int, dict] = {}
        subs: dict[int, tuple] = {}
        want = {"/stylus/0/pose", "/stylus/0/stereo", "/stylus/0/dmp", "/stylus/0/sigma", "/scene", "/status"}
        with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            end = time.monotonic() + 30
            retry = time.monotonic() + 2.0
            while time.monotonic() < end and not all(len(got.get(t, ())) >= 3 for t in want):
                if time.monotonic() > retry:
                    # The SDK (0.30) sometimes answers a subscription to a channel created a moment before with
                    # "unknown channel" (a race between its advertise and its channel table); subscribe again
                    # to every advertised channel that has sent nothing yet.
                    retry = time.monotonic() + 2.0
                    again = []
                    for cid, ch in channels.items():
                        if not got.get(ch["topic"]):
                            sid = len(subs) + 1
                            subs[sid] = (ch["topic"], ch["schemaName"], _decoder(ch))
                            again.append({"id": sid, "channelId": cid})
                    if again:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": again}))
                try:
                    frame = ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        new = []
                        for ch in op["channels"]:
                            channels[ch["id"]] = ch
                            sid = len(subs) + 1
                            subs[sid] = (ch["topic"], ch["schemaName"], _decoder(ch))
                            new.append({"id": sid, "channelId": ch["id"]})
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    continue
                assert frame[0] == 0x01  # message data
                sid, _ts = struct.unpack_from("<IQ", frame, 1)
                topic, schema_name, decode = subs[sid]
                got.setdefault(topic, []).append((schema_name, decode(frame[13:])))
    finally:
        stop.set()
        stop_all(proc)
    err.close()
    assert want <= set(got), (sorted(want - set(got)), sorted(c["topic"] for c in channels.values()),
                              (tmp_path / "daemon.err").read_text()[-1500:])
    assert {n for n, _ in got["/stylus/0/pose"]} == {"foxglove.PoseInFrame"}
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
