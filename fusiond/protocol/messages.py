"""Protocol v1's message types: one dataclass per datagram type, the pose flags and the pose's Euler angles.

:class:`Imu`, :class:`Dmp` and :class:`Pos` are what the controllers send, :class:`Pose` what the daemon
publishes, :class:`Sub`, :class:`Unsub` and :class:`Ack` the subscription exchange; :data:`TYPE_NAMES` maps
each to its wire ``t``.  Their fields are the wire keys of ``docs/PROTOCOL.md`` (a few renamed, as each
docstring says).  Units: position mm, acceleration m/s^2, angular rate rad/s, time integer microseconds.
Quaternions are ``(w, x, y, z)``, body -> fusion frame (ENU).  They are built and checked by
:mod:`fusiond.protocol.codec`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Union

from fusiond.protocol.limits import LEASE_S

# The datagram types below are never changed once made, yet not ``frozen``: a frozen slotted
# dataclass's __init__ sets each field through object.__setattr__, about 4x the cost of a plain
# one (9 against 2 us for an 11-field pose on the 2-core Xeon, timeit in one process), paid per datagram
# on the tick path.  Rerun: python -m timeit -s "from fusiond.core.poses import PoseEstimate as P"
# "P(0, 0, 0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, 0)", beside the same with frozen=True.
# ``unsafe_hash`` keeps them hashable as the frozen ones were.
_NOT_FROZEN = True

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(slots=True, unsafe_hash=True)  # immutable by contract: see _NOT_FROZEN
class Imu:
    """Raw accelerometer + gyroscope sample (inertial controller, 200 Hz).

    ``a`` is specific force in the body frame (m/s^2), ``g`` angular rate in
    the body frame (rad/s), ``ts`` the sampling instant on the sender's clock.
    """

    dev: int
    seq: int
    ts: int
    a: Vec3
    g: Vec3
    tx: int | None = None
    n: int | None = None  # wire key n: consecutive samples this one stands for (means of a, g), seq the newest


@dataclass(slots=True, unsafe_hash=True)  # immutable by contract: see _NOT_FROZEN
class Dmp:
    """Orientation from the MPU-6050 Digital Motion Processor (100 Hz)."""

    dev: int
    seq: int
    ts: int
    q: Quat
    tx: int | None = None


@dataclass(slots=True, unsafe_hash=True)  # immutable by contract: see _NOT_FROZEN
class Pos:
    """Triangulated tip position from the visual controller (20 Hz).

    ``p`` is ``None`` when the markers are not seen (occlusion).  ``e`` is the
    reprojection error in px and ``n`` the number of markers used, both
    optional.
    """

    dev: int
    seq: int
    ts: int
    p: Vec3 | None
    tx: int | None = None
    e: float | None = None
    n: int | None = None


@dataclass(slots=True, unsafe_hash=True)  # immutable by contract: see _NOT_FROZEN
class Pose:
    """Fused pose the daemon publishes, one per processed IMU sample.

    ``ts`` is the IMU sample's instant on the daemon's wall clock (UNIX epoch,
    microseconds); ``m`` holds flags :data:`M_POS` and :data:`M_ORI`; ``lat``
    is microseconds from the IMU datagram's arrival to this pose's send.
    Optional (wire keys ``ps``, ``qs``): ``p_sigma`` the position's 1-sigma per axis, mm,
    and ``q_sigma`` the orientation's 1-sigma per rotation axis, deg, from the
    estimator's covariance (each coordinate's error lies within 2 sigma about 95 % of
    the time); None when the estimator gives none.  ``ov`` (wire key ``ov``): the daemon
    was overloaded and merged this many stale IMU samples into the pose's tick
    (:mod:`fusiond.core.overload`); None otherwise.
    """

    dev: int
    seq: int
    ts: int
    imu_seq: int
    p: Vec3
    q: Quat
    ypr: Vec3
    m: int
    lat: int
    tx: int | None = None
    p_sigma: float | None = None
    q_sigma: float | None = None
    ov: int | None = None  # wire key ov: the IMU samples merged into this pose's tick under overload (>= 2)


@dataclass(frozen=True, slots=True)
class Sub:
    """Subscription (lease of :data:`LEASE_S` s); ``dev`` None means all styluses.

    ``ck`` (wire key ``ck``, optional bytes): the return-address cookie of the daemon's
    latest ``ack``, echoed; see PROTOCOL.md "Return-address check".
    """

    dev: int | None
    seq: int | None = None
    ts: int | None = None
    tx: int | None = None
    ck: bytes | None = None


@dataclass(frozen=True, slots=True)
class Unsub:
    """Ends the sender's lease at once.

    ``ck`` (optional bytes): the return-address cookie of the daemon's latest ``ack``; where the
    daemon requires cookies, an ``unsub`` without a valid one is ignored (else anyone could end
    another client's lease with a forged source address).
    """

    dev: int | None = None
    seq: int | None = None
    ts: int | None = None
    tx: int | None = None
    ck: bytes | None = None


@dataclass(frozen=True, slots=True)
class Ack:
    """Answer to each ``sub``; ``lease_s`` 0 (with ``ck``): no lease yet, echo ``ck`` in the next ``sub``.

    ``ck`` (wire key ``ck``, optional bytes): the return-address cookie the client echoes.
    """

    lease_s: int = LEASE_S
    dev: int | None = None
    seq: int | None = None
    ts: int | None = None
    tx: int | None = None
    ck: bytes | None = None


Message = Union[Imu, Dmp, Pos, Pose, Sub, Unsub, Ack]

M_POS = 1  # pose flag: position measured at this tick
M_ORI = 2  # pose flag: orientation measured at this tick

TYPE_NAMES = {Imu: "imu", Dmp: "dmp", Pos: "pos", Pose: "pose", Sub: "sub", Unsub: "unsub", Ack: "ack"}
SENSOR_TYPES = ("imu", "dmp", "pos")


def quat_to_ypr_deg(q: Quat) -> Vec3:
    """Euler angles of PROTOCOL.md: ``[yaw, pitch, roll]`` in degrees, intrinsic Z-Y'-X''.

    Written out by hand (not scipy) because it runs once per published pose.

    yaw   = atan2(2(wz + xy), 1 - 2(y^2 + z^2))
    pitch = asin(2(wy - zx))
    roll  = atan2(2(wx + yz), 1 - 2(x^2 + y^2))
    """
    w, x, y, z = q
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(1.0 if s > 1.0 else -1.0 if s < -1.0 else s)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    return (math.degrees(yaw), math.degrees(pitch), math.degrees(roll))
