"""Pose and angle maths shared by the fusion core: the pose record, Euler angles, the angle wrap.

Conventions (docs/DEVELOPING.md): quaternions ``(w, x, y, z)`` rotate body vectors into the
ENU fusion frame; Euler angles are ``[yaw, pitch, roll]`` in degrees, intrinsic Z-Y'-X''; an
angle is wrapped into ``[-180, 180)`` (:func:`wrap180`, the one wrap of the project, defined in
:mod:`fusiond.shared`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


from fusiond.protocol.codec import encode_pose, slot_filler
from fusiond.shared import wrap180, wrap180_array  # noqa: F401  (the one angle wrap, re-exported)

__all__ = ["PoseEstimate", "new_pose", "pose_message", "ypr_to_quat", "wrap180", "wrap180_array", "CASES", "cases_of",
           "qmul", "qexp", "qlog", "qrot_matrix"]

_RAD = math.pi / 180.0

CASES = ("imu_only", "pos_fix", "ori_fix", "both")
"""The paper's four cases of a tick, named by the fixes a pose carries (``m`` 0, 1, 2, 3)."""


def cases_of(m: int) -> str:
    """The case a pose with flags ``m`` counts under (:data:`CASES`)."""
    return CASES[m & 3]


@dataclass(slots=True, unsafe_hash=True)  # immutable by contract, not frozen: see fusiond.protocol.messages._NOT_FROZEN
class PoseEstimate:
    """One fused pose, produced per processed IMU tick (re-exported by :mod:`fusiond.core.fusion`).

    Attributes
    ----------
    dev : int
        Stylus id.
    imu_seq : int
        ``seq`` of the IMU datagram of this tick.
    ts_us : int
        The IMU sample instant on the daemon clock (UNIX epoch), us.
    p : tuple of 3 float
        Tip position, mm, ENU fusion frame.
    q : tuple of 4 float
        Orientation (w, x, y, z), body -> ENU.
    ypr : tuple of 3 float
        ``[yaw, pitch, roll]`` deg, intrinsic Z-Y'-X'', yaw in [-180, 180).
    m : int
        Flags: :data:`~fusiond.protocol.messages.M_POS` (1) position from a stereo fix
        at this tick, :data:`~fusiond.protocol.messages.M_ORI` (2) orientation from a
        DMP fix (see the module docstring for late fixes).
    arrival_us : int
        Arrival of the IMU datagram on the daemon clock, us.
    p_sigma_mm : float or None
        1-sigma of the position, mm (the root of the mean of the three axes' variances),
        from the estimator's covariance; None when the estimator gives none.
    q_sigma_deg : float or None
        1-sigma of the orientation, deg (the same mean over the three rotation axes).
    merged : int or None
        The IMU samples this tick stands for when stale ones were merged under overload
        (:mod:`fusiond.core.overload`; wire key ``ov``), None otherwise.
    """

    dev: int
    imu_seq: int
    ts_us: int
    p: tuple[float, float, float]
    q: tuple[float, float, float, float]
    ypr: tuple[float, float, float]
    m: int
    arrival_us: int
    p_sigma_mm: float | None = None
    q_sigma_deg: float | None = None
    merged: int | None = None


new_pose = slot_filler(PoseEstimate)  # PoseEstimate(*fields), all eleven given: its slots filled (the tick's path)


def ypr_to_quat(yaw: float, pitch: float, roll: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of intrinsic Z-Y'-X'' Euler angles in degrees.

    q = q_z(yaw) * q_y(pitch) * q_x(roll), the inverse of
    :func:`fusiond.protocol.messages.quat_to_ypr_deg`.
    """
    hy, hp, hr = 0.5 * yaw * _RAD, 0.5 * pitch * _RAD, 0.5 * roll * _RAD
    cy, sy = math.cos(hy), math.sin(hy)
    cp, sp = math.cos(hp), math.sin(hp)
    cr, sr = math.cos(hr), math.sin(hr)
    return (
        cr * cp * cy + sr * sp * sy,  # w
        sr * cp * cy - cr * sp * sy,  # x
        cr * sp * cy + sr * cp * sy,  # y
        cr * cp * sy - sr * sp * cy,  # z
    )


def pose_datagram(pe: "PoseEstimate", seq: int, lat_us: int) -> bytes:
    """``encode(pose_message(pe, seq, lat_us))``, the same bytes, without building the message (hot path)."""
    return encode_pose(pe.dev, seq, pe.ts_us, pe.imu_seq, pe.p, pe.q, pe.ypr, int(pe.m), int(lat_us), pe.p_sigma_mm,
                       pe.q_sigma_deg, pe.merged)


def pose_message(pe: "PoseEstimate", seq: int, lat_us: int):
    """The protocol ``pose`` message of a pose (the one conversion: daemon, replay, recordings).

    ``seq`` counts the stylus's published poses; ``lat_us`` is arrival -> send, us (0 in replay).
    """
    from fusiond.protocol.messages import Pose

    p, q, y = pe.p, pe.q, pe.ypr
    return Pose(pe.dev, seq, pe.ts_us, pe.imu_seq, (float(p[0]), float(p[1]), float(p[2])),
                (float(q[0]), float(q[1]), float(q[2]), float(q[3])), (float(y[0]), float(y[1]), float(y[2])),
                int(pe.m), int(lat_us), None, pe.p_sigma_mm, pe.q_sigma_deg, pe.merged)


# ----------------------------------------------------------------------------
# quaternions as tuples of floats (the estimator's hot path; scipy Rotation elsewhere)


def qmul(a, b):
    """Hamilton product ``a b`` of (w, x, y, z) quaternions (tuples of floats)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def qexp(x: float, y: float, z: float):
    """Quaternion ``Exp(v)`` of the rotation vector ``v = (x, y, z)`` rad: ``(cos |v|/2, sin(|v|/2) v/|v|)``."""
    a2 = x * x + y * y + z * z
    if a2 < 1e-16:
        return (1.0 - a2 / 8.0, 0.5 * x, 0.5 * y, 0.5 * z)  # second-order series
    a = math.sqrt(a2)
    s = math.sin(0.5 * a) / a
    return (math.cos(0.5 * a), s * x, s * y, s * z)


def qlog(q) -> tuple[float, float, float]:
    """Rotation vector (rad) of a unit quaternion, the shorter way round."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    f = 2.0 * math.atan2(s, w) / s  # Log(q) = 2 atan2(|v|, w) v / |v|
    return (f * x, f * y, f * z)


def qrot_matrix(q) -> tuple:
    """Row-major rotation matrix (9 floats) of a unit quaternion (body -> world)."""
    w, x, y, z = q
    return (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
            2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
            2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))
