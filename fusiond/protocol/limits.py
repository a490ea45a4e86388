"""Protocol v1's acceptance rules: the version, sizes and ranges a datagram must respect, and the rejections.

What :func:`fusiond.protocol.codec.decode` checks a datagram against, and how it names a rejection: the
protocol version, the largest datagram (:data:`MAX_DATAGRAM`), the integer bounds of the wire's fields, the
subscription lease, the physical ranges of a sensor message (:class:`Limits`, :data:`DEFAULT_LIMITS` unless
the daemon's ``[limits]`` narrows them), and :class:`ProtocolError`, whose ``reason`` is one of
:data:`REASONS`.  The contract is written out in ``docs/PROTOCOL.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fusiond.shared import GRAVITY  # m/s^2, standard gravity (Limits.accel_max)

PROTOCOL_VERSION = 1
MAX_DATAGRAM = 1200  # bytes, one MessagePack map per datagram
LEASE_S = 5  # subscription lease, seconds

REASONS = (
    "bad_msgpack",
    "not_a_map",
    "bad_version",
    "unknown_type",
    "missing_key",
    "bad_type",
    "non_finite",
    "out_of_range",
    "too_large",
)

UINT32_MAX = 2**32 - 1
UINT64_MAX = 2**64 - 1

MAX_COOKIE = 64  # bytes of a ck


class ProtocolError(ValueError):
    """A datagram that is not a valid protocol v1 message.

    Parameters
    ----------
    reason : str
        One of :data:`REASONS`; the daemon counts rejections under it.
    detail : str
        Human-readable detail (which key, which value).
    """

    __slots__ = ("reason", "detail")

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Limits:
    """Physical ranges a sensor message must respect to be accepted.

    Parameters
    ----------
    accel_max : float
        Largest accepted |a_i|, m/s^2 (MPU-6050 full scale, 16 g, plus 0.1 % for float32 rounding).
    gyro_max : float
        Largest accepted |g_i|, rad/s (2000 deg/s).
    quat_norm_tol : float
        Accepted | ||q|| - 1 |.
    workspace_min, workspace_max : tuple of float
        Accepted box for positions, mm, fusion frame.
    """

    accel_max: float = 16.0 * GRAVITY * 1.001  # 0.1 % margin: a saturated int16 sent as float32 rounds past 16 g
    gyro_max: float = math.radians(2000.0)
    quat_norm_tol: float = 1e-3
    workspace_min: tuple[float, float, float] = (-1000.0, -1000.0, -1000.0)
    workspace_max: tuple[float, float, float] = (1000.0, 1000.0, 1000.0)


DEFAULT_LIMITS = Limits()
