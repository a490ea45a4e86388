"""The hand-written protobuf encoding (fusiond.foxglove_pb, used by fusiond.foxglove_log) decodes, with the
schemas the Foxglove SDK advertises, to the same messages the SDK's own classes encode."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("foxglove")

from test_foxglove_convert import decode_all  # noqa: E402


def _sdk_class(name: str):
    """The protobuf class of ``foxglove.<name>`` built from the SDK's schema (what a client does)."""
    from foxglove import messages
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    schema = getattr(messages, name).get_schema()
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def _fields(msg) -> dict:
    """A decoded message as a dict (messages from different descriptor pools never compare equal)."""
    from google.protobuf.json_format import MessageToDict

    return MessageToDict(msg, preserving_proto_field_name=True)


def _log(tmp_path, fn, workspace=None, cameras=()):
    """Run ``fn(log)`` on a FoxgloveLog writing an MCAP; the decoded topics."""
    import foxglove

    from fusiond.foxglove_log import FoxgloveLog

    ctx = foxglove.Context()
    path = tmp_path / "out.mcap"
    writer = foxglove.open_mcap(str(path), allow_overwrite=True, context=ctx)
    log = FoxgloveLog(ctx, workspace, cameras)
    fn(log)
    log.close()
    writer.close()
    return decode_all(path)


TS = 1_700_000_123_456_789  # us
P = (12.5, -40.25, 133.0)  # mm
Q = (0.9238795325112867, 0.0, 0.3826834323650898, 0.0)  # w, x, y, z


def test_pose_stereo_dmp_and_truth_decode_to_what_the_sdk_encodes(tmp_path):
    from foxglove import messages as M

    def fill(log):
        log.pose(3, TS, P, Q, 0.25, 1.5, 3, 420, TS + 10)
        log.stereo(3, TS - 5, (1.0, 0.0, -2.0), TS + 20)
        log.dmp(3, TS - 7, (1.0, 0.0, 0.0, 0.0), TS + 30)
        log.truth(3, 0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), TS + 40)  # all zeros: explicit defaults decode

    got = _log(tmp_path, fill)
    pif, p3 = _sdk_class("PoseInFrame"), _sdk_class("Point3InFrame")

    def sdk_pose(us, p, q):
        return _fields(pif.FromString(M.PoseInFrame(
            timestamp=M.Timestamp(us // 1_000_000, us % 1_000_000 * 1000), frame_id="fusion",
            pose=M.Pose(position=M.Vector3(x=p[0] * 1e-3, y=p[1] * 1e-3, z=p[2] * 1e-3),
                        orientation=M.Quaternion(w=q[0], x=q[1], y=q[2], z=q[3]))).encode()))

    assert _fields(got["/stylus/3/pose"][0][1]) == sdk_pose(TS, P, Q)
    assert _fields(got["/stylus/3/dmp"][0][1]) == sdk_pose(TS - 7, P, (1.0, 0.0, 0.0, 0.0))  # at the newest fused tip
    assert _fields(got["/stylus/3/truth"][0][1]) == sdk_pose(0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    us = TS - 5
    assert _fields(got["/stylus/3/stereo"][0][1]) == _fields(p3.FromString(M.Point3InFrame(
        timestamp=M.Timestamp(us // 1_000_000, us % 1_000_000 * 1000), frame_id="fusion",
        point=M.Point3(x=1e-3, y=0.0, z=-2e-3)).encode()))
    sigma = got["/stylus/3/sigma"][0][1]
    assert sigma == {"ts_us": TS, "p_mm": list(P), "ps_mm": 0.25, "qs_deg": 1.5, "m": 3, "lat_us": 420}


def test_sigma_record_writes_null_for_a_missing_or_non_finite_sigma(tmp_path):
    got = _log(tmp_path, lambda log: log.pose(0, TS, P, Q, float("nan"), None, 0, None))
    sigma = got["/stylus/0/sigma"][0][1]
    assert sigma["ps_mm"] is None and sigma["qs_deg"] is None and sigma["lat_us"] is None
    json.dumps(sigma, allow_nan=False)


def test_scene_decodes_to_what_the_sdk_encodes(tmp_path):
    from foxglove import messages as M

    from fusiond.foxglove_log import _rotate_z

    ws = ((-100.0, -80.0, 0.0), (100.0, 80.0, 200.0))
    cams = [(0.0, 0.0, 500.0), (150.0, 0.0, 500.0)]

    def fill(log):
        log.pose(0, TS, P, Q)
        log.pose(1, TS, (0.0, 1.0, 2.0), (1.0, 0.0, 0.0, 0.0))
        log.scene(TS, TS + 1)

    scene = _log(tmp_path, fill, ws, cams)["/scene"][0][1]
    # the same scene with the SDK's classes
    stamp = M.Timestamp(TS // 1_000_000, TS % 1_000_000 * 1000)
    ident = M.Quaternion(w=1.0, x=0.0, y=0.0, z=0.0)

    def v(p, k=1e-3):
        return M.Vector3(x=p[0] * k, y=p[1] * k, z=p[2] * k)

    ents = [M.SceneEntity(timestamp=stamp, frame_id="fusion", id="workspace", cubes=[M.CubePrimitive(
        pose=M.Pose(position=v([0.0, 0.0, 100.0]), orientation=ident), size=v([200.0, 160.0, 200.0]),
        color=M.Color(r=0.3, g=0.6, b=1.0, a=0.08))])]
    for dev, p, q in ((0, P, Q), (1, (0.0, 1.0, 2.0), (1.0, 0.0, 0.0, 0.0))):
        half = _rotate_z(q, 70.0)
        ents.append(M.SceneEntity(
            timestamp=stamp, frame_id="fusion", id=f"stylus/{dev}",
            cylinders=[M.CylinderPrimitive(
                pose=M.Pose(position=v([p[i] + half[i] for i in range(3)]),
                            orientation=M.Quaternion(w=q[0], x=q[1], y=q[2], z=q[3])),
                size=M.Vector3(x=0.01, y=0.01, z=0.14), bottom_scale=0.3, top_scale=1.0,
                color=M.Color(r=0.95, g=0.35, b=0.2, a=0.9))],
            spheres=[M.SpherePrimitive(pose=M.Pose(position=v(p), orientation=ident),
                                       size=M.Vector3(x=0.004, y=0.004, z=0.004),
                                       color=M.Color(r=1.0, g=1.0, b=0.2, a=1.0))]))
    for i, c in enumerate(cams):
        ents.append(M.SceneEntity(timestamp=stamp, frame_id="fusion", id=f"camera/{i}", spheres=[M.SpherePrimitive(
            pose=M.Pose(position=v(c), orientation=ident), size=M.Vector3(x=0.03, y=0.03, z=0.03),
            color=M.Color(r=0.2, g=0.9, b=0.3, a=1.0))]))
    want = _sdk_class("SceneUpdate").FromString(M.SceneUpdate(entities=ents).encode())
    assert _fields(scene) == _fields(want)
