"""fusiond's data as Foxglove messages: one set of channels for the MCAP converter and the live view.

Topics (per stylus ``N``; frame ``"fusion"``, the ENU fusion frame; Foxglove's units, so positions in
**metres** here, mm everywhere else in fusiond):

| topic | schema | what |
|---|---|---|
| ``/stylus/N/pose`` | ``foxglove.PoseInFrame`` (protobuf) | the fused pose (tip, orientation), stamped with the IMU sample's ``ts`` |
| ``/stylus/N/stereo`` | ``foxglove.Point3InFrame`` (protobuf) | each stereo position fix as it arrived (nil fixes skipped) |
| ``/stylus/N/dmp`` | ``foxglove.PoseInFrame`` (protobuf) | each DMP orientation as it arrived, placed at the newest fused tip |
| ``/stylus/N/truth`` | ``foxglove.PoseInFrame`` (protobuf) | simulator ground truth, where the recording has it |
| ``/stylus/N/sigma`` | JSON schema ``fusiond.PoseSigma`` | ``ps_mm``, ``qs_deg`` (the pose's 1-sigma), ``m`` flags, ``lat_us``, position in mm |
| ``/scene`` | ``foxglove.SceneUpdate`` (protobuf) | the coil-array workspace box, each stylus as a cylinder from its tip along body +z, the cameras when known |
| ``/status`` | JSON schema ``fusiond.Status`` | the daemon's status document (live view only) |

The Foxglove SDK (``foxglove-sdk``, extra ``[foxglove]``) is imported when a :class:`FoxgloveLog` is
made: by the converter, and by the live view's own process (:mod:`fusiond.service.view_process`),
never by the daemon's.
"""

from __future__ import annotations

import json
import math

FRAME = "fusion"
M_PER_MM = 1e-3
STYLUS_LENGTH_MM = 140.0
STYLUS_DIAMETER_MM = 10.0

SIGMA_SCHEMA = {
    "title": "fusiond.PoseSigma",
    "type": "object",
    "properties": {
        "ts_us": {"type": "integer", "description": "IMU sample instant, daemon clock, us"},
        "p_mm": {"type": "array", "items": {"type": "number"}, "description": "tip, mm"},
        "ps_mm": {"type": ["number", "null"], "description": "position 1-sigma per axis, mm"},
        "qs_deg": {"type": ["number", "null"], "description": "orientation 1-sigma per axis, deg"},
        "m": {"type": "integer", "description": "flags: 1 stereo fix, 2 DMP fix"},
        "lat_us": {"type": ["integer", "null"], "description": "arrival -> send in the daemon, us"},
    },
}
STATUS_SCHEMA = {"title": "fusiond.Status", "type": "object",
                 "description": "the daemon's status document (docs/PROTOCOL.md)", "additionalProperties": True}


def cameras_from_registration(path) -> list[tuple[float, float, float]]:
    """The two camera centres in the fusion frame, mm, from a stereo calibration JSON (``fusiond stereo calibrate``).

    Left camera at the rig origin, right at ``-R^T T``; both mapped by ``rig_to_enu``
    (``p_enu = R_re p_rig + t_re``).  Read without OpenCV.

    Raises
    ------
    ValueError
        The file lacks ``R``, ``T_mm`` or ``rig_to_enu`` or they have the wrong shapes.
    """
    import numpy as np

    with open(path) as fh:
        d = json.load(fh)
    try:
        R, T = np.asarray(d["R"], float).reshape(3, 3), np.asarray(d["T_mm"], float).reshape(3)
        re = d["rig_to_enu"]
        R_re, t_re = np.asarray(re["R"], float).reshape(3, 3), np.asarray(re["t_mm"], float).reshape(3)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not a stereo calibration with rig_to_enu ({exc})") from None
    centres = [np.zeros(3), -R.T @ T]  # camera centres in the rig (left camera) frame, mm
    return [tuple(float(v) for v in R_re @ c + t_re) for c in centres]  # p_enu = R_re p + t_re


def _stamp(M, us: int):
    return M.Timestamp(int(us // 1_000_000), int(us % 1_000_000) * 1000)


def _vec_m(M, p):
    return M.Vector3(x=float(p[0]) * M_PER_MM, y=float(p[1]) * M_PER_MM, z=float(p[2]) * M_PER_MM)


def _quat(M, q):
    return M.Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3]))


def _rotate_z(q, length: float):
    """``R(q) @ [0, 0, length]`` for ``q = (w, x, y, z)``."""
    w, x, y, z = q
    return (2 * (x * z + w * y) * length, 2 * (y * z - w * x) * length, (1 - 2 * (x * x + y * y)) * length)


class FoxgloveLog:
    """Log fusiond data to Foxglove channels (an MCAP file, or a WebSocket server, or both: the context's sinks).

    The messages are the SDK's own (``foxglove.messages``) on its typed channels; a channel
    nobody listens to (the live view without a client) costs a ``has_sinks`` call and builds
    nothing.  (Encoding them by hand with struct was tried: 16 us a pose against the SDK's 9.)

    Parameters
    ----------
    context : foxglove.Context, optional
        The SDK context the channels belong to (default: a new one; its sinks are what
        receives the messages).
    workspace_mm : ((3,), (3,)), optional
        The coil-array workspace box, min and max corner, mm (the protocol's Limits workspace).
    cameras_mm : sequence of (3,), optional
        Camera positions in the fusion frame, mm (from the stereo rig's registration).
    """

    def __init__(self, context=None, workspace_mm=None, cameras_mm=()) -> None:
        import foxglove
        from foxglove import channels, messages

        self._fg, self._C, self.M = foxglove, channels, messages
        self.context = foxglove.Context() if context is None else context
        self.workspace_mm = workspace_mm
        self.cameras_mm = [tuple(map(float, c)) for c in cameras_mm]
        self._ch: dict[str, object] = {}
        self.last: dict[int, tuple] = {}  # dev -> (ts_us, p mm, q) of the newest fused pose
        self.counts: dict[str, int] = {}
        self._pending: list | None = None  # messages held by begin() until commit()

    def begin(self) -> None:
        """Hold the messages logged from now on until :meth:`commit`.

        The SDK's first message after an idle spell wakes its server's threads, which costs ~60 us
        of the caller's CPU on the lab VM (the next ones ~5 us each): a burst logged back to back
        pays that once.
        """
        if self._pending is None:
            self._pending = []

    def commit(self) -> int:
        """Log the messages held since :meth:`begin`, back to back; how many."""
        pending, self._pending = self._pending, None
        for log, data, log_ns in pending or ():
            log(data, log_time=log_ns)
        return len(pending or ())

    def _emit(self, ch, data, log_ns: int) -> None:
        if self._pending is None:
            ch.log(data, log_time=log_ns)
        else:
            self._pending.append((ch.log, data, log_ns))

    def _channel(self, topic: str, kind: str):
        """The channel of ``topic`` (``kind``: an SDK typed channel's class name, or ``json``), or
        ``_NOBODY`` while it has no sink."""
        ch = self._ch.get(topic)
        if ch is None:
            if kind == "json":
                schema = STATUS_SCHEMA if topic == "/status" else SIGMA_SCHEMA
                ch = self._fg.Channel(topic, schema=schema, context=self.context)
            else:
                ch = getattr(self._C, kind)(topic, context=self.context)
            self._ch[topic] = ch
        if not ch.has_sinks():  # nobody subscribed (live view without a client): build nothing
            return _NOBODY
        self.counts[topic] = self.counts.get(topic, 0) + 1
        return ch

    @property
    def topics(self) -> list[str]:
        """The topics opened so far."""
        return sorted(self._ch)

    def pose(self, dev: int, ts_us: int, p, q, ps=None, qs=None, m: int = 0, lat_us=None,
             log_us: int | None = None) -> None:
        """A fused pose (p mm, q ``w, x, y, z``), and its sigma record; logged at ``log_us`` (default ``ts_us``)."""
        M = self.M
        log_ns = (ts_us if log_us is None else log_us) * 1000
        self.last[dev] = (ts_us, tuple(p), tuple(q))
        ch = self._channel(f"/stylus/{dev}/pose", "PoseInFrameChannel")
        if ch is not _NOBODY:
            self._emit(ch, M.PoseInFrame(timestamp=_stamp(M, ts_us), frame_id=FRAME,
                                         pose=M.Pose(position=_vec_m(M, p), orientation=_quat(M, q))), log_ns)
        ch = self._channel(f"/stylus/{dev}/sigma", "json")
        if ch is not _NOBODY:
            self._emit(ch, {"ts_us": int(ts_us), "p_mm": [float(c) for c in p], "ps_mm": _num(ps),
                            "qs_deg": _num(qs), "m": int(m), "lat_us": None if lat_us is None else int(lat_us)},
                       log_ns)

    def stereo(self, dev: int, ts_us: int, p, log_us: int) -> None:
        """A stereo position fix (mm) as it arrived at ``log_us``."""
        M = self.M
        ch = self._channel(f"/stylus/{dev}/stereo", "Point3InFrameChannel")
        if ch is not _NOBODY:
            self._emit(ch, M.Point3InFrame(timestamp=_stamp(M, ts_us), frame_id=FRAME,
                                           point=M.Point3(x=p[0] * M_PER_MM, y=p[1] * M_PER_MM, z=p[2] * M_PER_MM)),
                       log_us * 1000)

    def dmp(self, dev: int, ts_us: int, q, log_us: int) -> None:
        """A DMP orientation as it arrived at ``log_us``, placed at the stylus's newest fused tip."""
        M = self.M
        ch = self._channel(f"/stylus/{dev}/dmp", "PoseInFrameChannel")
        if ch is not _NOBODY:
            p = self.last.get(dev, (0, (0.0, 0.0, 0.0), None))[1]
            self._emit(ch, M.PoseInFrame(timestamp=_stamp(M, ts_us), frame_id=FRAME,
                                         pose=M.Pose(position=_vec_m(M, p), orientation=_quat(M, q))), log_us * 1000)

    def truth(self, dev: int, ts_us: int, p, q, log_us: int) -> None:
        """Simulator ground truth (p mm, q)."""
        M = self.M
        ch = self._channel(f"/stylus/{dev}/truth", "PoseInFrameChannel")
        if ch is not _NOBODY:
            self._emit(ch, M.PoseInFrame(timestamp=_stamp(M, ts_us), frame_id=FRAME,
                                         pose=M.Pose(position=_vec_m(M, p), orientation=_quat(M, q))), log_us * 1000)

    def scene(self, ts_us: int, log_us: int | None = None) -> None:
        """The scene at ``ts_us``: workspace box, one cylinder per stylus (its newest fused pose), cameras."""
        ch = self._channel("/scene", "SceneUpdateChannel")
        if ch is _NOBODY:
            return
        M = self.M
        stamp = _stamp(M, ts_us)
        ident = M.Quaternion(w=1.0, x=0.0, y=0.0, z=0.0)
        entities = []
        if self.workspace_mm is not None:
            lo, hi = self.workspace_mm
            centre = [(a + b) / 2 for a, b in zip(lo, hi)]
            size = [(b - a) * M_PER_MM for a, b in zip(lo, hi)]
            entities.append(M.SceneEntity(
                timestamp=stamp, frame_id=FRAME, id="workspace", frame_locked=False,
                cubes=[M.CubePrimitive(pose=M.Pose(position=_vec_m(M, centre), orientation=ident),
                                       size=M.Vector3(x=size[0], y=size[1], z=size[2]),
                                       color=M.Color(r=0.3, g=0.6, b=1.0, a=0.08))]))
        for dev, (_, p, q) in sorted(self.last.items()):
            half = _rotate_z(q, STYLUS_LENGTH_MM / 2)  # the stylus runs from the tip along body +z
            centre = [p[i] + half[i] for i in range(3)]
            d = STYLUS_DIAMETER_MM * M_PER_MM
            entities.append(M.SceneEntity(
                timestamp=stamp, frame_id=FRAME, id=f"stylus/{dev}",
                cylinders=[M.CylinderPrimitive(pose=M.Pose(position=_vec_m(M, centre), orientation=_quat(M, q)),
                                               size=M.Vector3(x=d, y=d, z=STYLUS_LENGTH_MM * M_PER_MM),
                                               bottom_scale=0.3, top_scale=1.0,
                                               color=M.Color(r=0.95, g=0.35, b=0.2, a=0.9))],
                spheres=[M.SpherePrimitive(pose=M.Pose(position=_vec_m(M, p), orientation=ident),
                                           size=M.Vector3(x=0.004, y=0.004, z=0.004),
                                           color=M.Color(r=1.0, g=1.0, b=0.2, a=1.0))]))
        for i, c in enumerate(self.cameras_mm):
            entities.append(M.SceneEntity(
                timestamp=stamp, frame_id=FRAME, id=f"camera/{i}",
                spheres=[M.SpherePrimitive(pose=M.Pose(position=_vec_m(M, c), orientation=ident),
                                           size=M.Vector3(x=0.03, y=0.03, z=0.03),
                                           color=M.Color(r=0.2, g=0.9, b=0.3, a=1.0))]))
        self._emit(ch, M.SceneUpdate(entities=entities), (ts_us if log_us is None else log_us) * 1000)

    def status(self, doc: dict, log_us: int) -> None:
        """The status document (JSON)."""
        ch = self._channel("/status", "json")
        if ch is not _NOBODY:
            self._emit(ch, json.dumps(doc, default=str).encode(), log_us * 1000)

    def close(self) -> None:
        """Close the channels."""
        for ch in self._ch.values():
            ch.close()
        self._ch.clear()


class _Nobody:
    """Stands for a channel nobody listens to: logging to it costs a call."""

    @staticmethod
    def log(*args, **kwargs) -> None:
        return None


_NOBODY = _Nobody()


def _num(x):
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None
