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
made, never by the daemon otherwise.
"""

from __future__ import annotations

import json
import math

from fusiond import foxglove_pb as pb

FRAME = "fusion"
M_PER_MM = 1e-3
STYLUS_LENGTH_MM = 140.0
STYLUS_DIAMETER_MM = 10.0
_FRAME_FIELD = pb.frame_id(FRAME)
_TIP_SIZE = pb.vector3(0.004, 0.004, 0.004)  # the tip's sphere, m
_TIP_COLOR = pb.color(1.0, 1.0, 0.2, 1.0)
_STYLUS_COLOR = pb.color(0.95, 0.35, 0.2, 0.9)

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


def _rotate_z(q, length: float):
    """``R(q) @ [0, 0, length]`` for ``q = (w, x, y, z)``."""
    w, x, y, z = q
    return (2 * (x * z + w * y) * length, 2 * (y * z - w * x) * length, (1 - 2 * (x * x + y * y)) * length)


def _jnum(x) -> str:
    """``x`` as a JSON number, ``null`` when None or not finite."""
    if x is None:
        return "null"
    x = float(x)
    return repr(x) if math.isfinite(x) else "null"


_IDENT_Q = (1.0, 0.0, 0.0, 0.0)
_SCHEMAS = {"pose": "PoseInFrame", "point": "Point3InFrame", "scene": "SceneUpdate"}


class FoxgloveLog:
    """Log fusiond data to Foxglove channels (an MCAP file, or a WebSocket server, or both: the context's sinks).

    The protobuf messages are encoded by :mod:`fusiond.foxglove_pb` and logged as bytes on channels
    carrying the SDK's own schemas; a channel nobody listens to (the live view
    without a client) costs a ``has_sinks`` call and builds nothing.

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
        from foxglove import messages

        self._fg = foxglove
        self._schemas = {k: getattr(messages, v).get_schema() for k, v in _SCHEMAS.items()}
        self.context = foxglove.Context() if context is None else context
        self.workspace_mm = workspace_mm
        self.cameras_mm = [tuple(map(float, c)) for c in cameras_mm]
        self._ch: dict[str, object] = {}
        self.last: dict[int, tuple] = {}  # dev -> (ts_us, p mm, q) of the newest fused pose
        self.counts: dict[str, int] = {}
        self._static = self._static_entities()  # the scene's box and cameras (SceneEntity tails, no timestamp)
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
        """The channel of ``topic`` (``kind``: ``pose``, ``point``, ``scene`` (protobuf) or ``json``), or
        ``_NOBODY`` while it has no sink."""
        ch = self._ch.get(topic)
        if ch is None:
            if kind == "json":
                schema = STATUS_SCHEMA if topic == "/status" else SIGMA_SCHEMA
                ch = self._fg.Channel(topic, schema=schema, context=self.context)
            else:
                ch = self._fg.Channel(topic, schema=self._schemas[kind], message_encoding="protobuf",
                                      context=self.context)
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
        log_ns = (ts_us if log_us is None else log_us) * 1000
        p = (float(p[0]), float(p[1]), float(p[2]))
        q = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        self.last[dev] = (ts_us, p, q)
        ch = self._channel(f"/stylus/{dev}/pose", "pose")
        if ch is not _NOBODY:
            self._emit(ch, pb.pose_in_frame(pb.timestamp(ts_us), _FRAME_FIELD,
                                            pb.pose(p[0] * M_PER_MM, p[1] * M_PER_MM, p[2] * M_PER_MM, *q)), log_ns)
        ch = self._channel(f"/stylus/{dev}/sigma", "json")
        if ch is not _NOBODY:
            self._emit(ch, (f'{{"ts_us":{int(ts_us)},"p_mm":[{_jnum(p[0])},{_jnum(p[1])},{_jnum(p[2])}],'
                            f'"ps_mm":{_jnum(ps)},"qs_deg":{_jnum(qs)},"m":{int(m)},'
                            f'"lat_us":{"null" if lat_us is None else int(lat_us)}}}').encode(), log_ns)

    def stereo(self, dev: int, ts_us: int, p, log_us: int) -> None:
        """A stereo position fix (mm) as it arrived at ``log_us``."""
        ch = self._channel(f"/stylus/{dev}/stereo", "point")
        if ch is not _NOBODY:
            self._emit(ch, pb.point3_in_frame(pb.timestamp(ts_us), _FRAME_FIELD, float(p[0]) * M_PER_MM,
                                              float(p[1]) * M_PER_MM, float(p[2]) * M_PER_MM), log_us * 1000)

    def dmp(self, dev: int, ts_us: int, q, log_us: int) -> None:
        """A DMP orientation as it arrived at ``log_us``, placed at the stylus's newest fused tip."""
        ch = self._channel(f"/stylus/{dev}/dmp", "pose")
        if ch is not _NOBODY:
            p = self.last.get(dev, (0, (0.0, 0.0, 0.0), None))[1]
            self._emit(ch, pb.pose_in_frame(pb.timestamp(ts_us), _FRAME_FIELD,
                                            pb.pose(p[0] * M_PER_MM, p[1] * M_PER_MM, p[2] * M_PER_MM,
                                                    float(q[0]), float(q[1]), float(q[2]), float(q[3]))),
                       log_us * 1000)

    def truth(self, dev: int, ts_us: int, p, q, log_us: int) -> None:
        """Simulator ground truth (p mm, q)."""
        ch = self._channel(f"/stylus/{dev}/truth", "pose")
        if ch is not _NOBODY:
            self._emit(ch, pb.pose_in_frame(pb.timestamp(ts_us), _FRAME_FIELD,
                                            pb.pose(float(p[0]) * M_PER_MM, float(p[1]) * M_PER_MM,
                                                    float(p[2]) * M_PER_MM, float(q[0]), float(q[1]), float(q[2]),
                                                    float(q[3]))), log_us * 1000)

    def _static_entities(self) -> list[bytes]:
        """The scene's fixed entities (workspace box, cameras) without their timestamps."""
        out = []
        if self.workspace_mm is not None:
            lo, hi = self.workspace_mm
            c = [(a + b) / 2 * M_PER_MM for a, b in zip(lo, hi)]
            size = [(b - a) * M_PER_MM for a, b in zip(lo, hi)]
            out.append(pb.entity_tail(_FRAME_FIELD, "workspace", cubes=[pb.primitive(
                pb.pose(c[0], c[1], c[2], *_IDENT_Q), pb.vector3(*size), pb.color(0.3, 0.6, 1.0, 0.08))]))
        for i, c in enumerate(self.cameras_mm):
            out.append(pb.entity_tail(_FRAME_FIELD, f"camera/{i}", spheres=[pb.primitive(
                pb.pose(c[0] * M_PER_MM, c[1] * M_PER_MM, c[2] * M_PER_MM, *_IDENT_Q), pb.vector3(0.03, 0.03, 0.03),
                pb.color(0.2, 0.9, 0.3, 1.0))]))
        return out

    def scene(self, ts_us: int, log_us: int | None = None) -> None:
        """The scene at ``ts_us``: workspace box, one cylinder per stylus (its newest fused pose), cameras."""
        ch = self._channel("/scene", "scene")
        if ch is _NOBODY:
            return
        stamp = pb.timestamp(ts_us)
        parts = [pb.entity(stamp, tail) for tail in self._static[:1]]  # the box first, the cameras last
        d = STYLUS_DIAMETER_MM * M_PER_MM
        for dev, (_, p, q) in sorted(self.last.items()):
            half = _rotate_z(q, STYLUS_LENGTH_MM / 2)  # the stylus runs from the tip along body +z
            parts.append(pb.entity(stamp, pb.entity_tail(
                _FRAME_FIELD, f"stylus/{dev}",
                spheres=[pb.primitive(pb.pose(p[0] * M_PER_MM, p[1] * M_PER_MM, p[2] * M_PER_MM, *_IDENT_Q),
                                      _TIP_SIZE, _TIP_COLOR)],
                cylinders=[pb.primitive(pb.pose((p[0] + half[0]) * M_PER_MM, (p[1] + half[1]) * M_PER_MM,
                                                (p[2] + half[2]) * M_PER_MM, *q),
                                        pb.vector3(d, d, STYLUS_LENGTH_MM * M_PER_MM), _STYLUS_COLOR,
                                        pb.cylinder_scales(0.3, 1.0))])))
        start = 1 if self.workspace_mm is not None else 0
        parts += [pb.entity(stamp, tail) for tail in self._static[start:]]
        self._emit(ch, b"".join(parts), (ts_us if log_us is None else log_us) * 1000)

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

