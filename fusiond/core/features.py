"""Input features of the cascade-LSTM cells, shared by training and the daemon.

One feature row is computed per IMU sample from the raw accelerometer ``a``
(specific force, body frame, m/s^2), the raw gyroscope ``g`` (angular rate,
body frame, rad/s) and an orientation ``q`` (wxyz, body -> ENU): at training
time ``q`` is the DMP orientation interpolated at the IMU instant, at run time
it is the tracker's current orientation.  The same arithmetic serves both
sides: :func:`feature_rows` (vectorised, training) and :func:`feature_row`
(one sample, hand-written scalar math because it runs once per IMU sample and
per stylus in the daemon).  A test checks that they agree.

Layouts (the name is stored in checkpoints and ONNX sidecars):

``"ag"`` (6)
    ``[a_x, a_y, a_z, g_x, g_y, g_z]`` raw body frame, the paper's input.
``"ag_up"`` (9)
    ``"ag"`` plus the ENU up axis seen in the body frame, ``R(q)^T e_z``.  The
    Euler-angle rates depend on pitch and roll
    (``dyaw = (sin r * w_y + cos r * w_z) / cos p``), which the raw gyro alone
    does not carry; the accelerometer carries them only when the stylus is
    not accelerating.
``"enu"`` (6)
    Gravity-free acceleration and angular rate in the ENU frame,
    ``[R a - G e_z, R g]`` (m/s^2, rad/s).  The position increment is an ENU
    quantity; rotating the specific force with ``q`` and removing gravity is
    the paper's "preprocessing" and leaves the network to learn only the
    double integration (yaw is not observable from ``a`` alone).
``"enu_ag"`` (12)
    ``"enu"`` followed by ``"ag"``: lets a network undo errors of ``q``.
``"residual"`` (9)
    The residual cells' input (:mod:`fusiond.core.residual`): the filter's own
    gravity-free ENU acceleration and ENU rate (after its bias and correction
    estimates), then the strapdown increment of the tick (orientation: body
    rotation vector, deg; position: tip displacement, mm).  Built by the filter
    from its state, not from ``(a, g, q)``: :func:`feature_row` refuses it.

Rotation of a body vector ``v`` by a unit quaternion ``q = (w, x, y, z)``::

    R(q) = [[1-2(y^2+z^2), 2(xy-wz),     2(xz+wy)],
            [2(xy+wz),     1-2(x^2+z^2), 2(yz-wx)],
            [2(xz-wy),     2(yz+wx),     1-2(x^2+y^2)]]
"""

from __future__ import annotations

import numpy as np

from fusiond.shared import GRAVITY  # m/s^2, standard gravity

LAYOUTS: dict[str, tuple[str, ...]] = {
    "ag": ("a_x", "a_y", "a_z", "g_x", "g_y", "g_z"),
    "ag_up": ("a_x", "a_y", "a_z", "g_x", "g_y", "g_z", "up_x", "up_y", "up_z"),
    "enu": ("lin_e", "lin_n", "lin_u", "w_e", "w_n", "w_u"),
    "enu_ag": ("lin_e", "lin_n", "lin_u", "w_e", "w_n", "w_u", "a_x", "a_y", "a_z", "g_x", "g_y", "g_z"),
    "residual": ("lin_e", "lin_n", "lin_u", "w_e", "w_n", "w_u", "sd_0", "sd_1", "sd_2"),
}


def feature_size(layout: str) -> int:
    """Number of features per IMU sample of ``layout``."""
    return len(_names(layout))


def feature_names(layout: str) -> tuple[str, ...]:
    """Column names of ``layout`` (units: lin/a m/s^2, w/g rad/s, up unitless)."""
    return _names(layout)


def _names(layout: str) -> tuple[str, ...]:
    try:
        return LAYOUTS[layout]
    except KeyError:
        raise ValueError(f"unknown feature layout {layout!r}; choose one of {sorted(LAYOUTS)}") from None


def rotation_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``R(q)`` (body -> ENU) of unit quaternions ``q [..., 4]`` wxyz -> ``[..., 3, 3]``."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    r[..., 0, 1] = 2.0 * (x * y - w * z)
    r[..., 0, 2] = 2.0 * (x * z + w * y)
    r[..., 1, 0] = 2.0 * (x * y + w * z)
    r[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    r[..., 1, 2] = 2.0 * (y * z - w * x)
    r[..., 2, 0] = 2.0 * (x * z - w * y)
    r[..., 2, 1] = 2.0 * (y * z + w * x)
    r[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return r


def feature_rows(layout: str, imu: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Feature rows for many samples (training side).

    Parameters
    ----------
    layout : str
        One of :data:`LAYOUTS`.
    imu : ndarray [..., 6]
        ``[a (m/s^2), g (rad/s)]`` raw body frame.
    q : ndarray [..., 4]
        Orientation wxyz body -> ENU at the same samples (normalised here).

    Returns
    -------
    ndarray float32 [..., F]
    """
    _names(layout)
    if layout == "residual":
        raise ValueError("layout 'residual' is built by the filter from its state (fusiond.learn.residual), not from (a, g, q)")
    imu = np.asarray(imu, dtype=np.float64)
    if imu.shape[-1] != 6:
        raise ValueError(f"imu must have 6 columns [a, g], got shape {imu.shape}")
    a, g = imu[..., :3], imu[..., 3:]
    if layout == "ag":
        return imu.astype(np.float32)
    q = np.asarray(q, dtype=np.float64)
    if q.shape[:-1] != imu.shape[:-1] or q.shape[-1] != 4:
        raise ValueError(f"q must have shape {imu.shape[:-1] + (4,)}, got {q.shape}")
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    r = rotation_matrices(q)
    if layout == "ag_up":
        up = r[..., 2, :]  # R^T e_z = third row of R
        return np.concatenate([imu, up], axis=-1).astype(np.float32)
    lin = np.einsum("...ij,...j->...i", r, a)  # R a
    lin[..., 2] -= GRAVITY  # R a - G e_z: the specific force of a body at rest is +G up
    w = np.einsum("...ij,...j->...i", r, g)  # R g
    out = np.concatenate([lin, w], axis=-1)
    if layout == "enu_ag":
        out = np.concatenate([out, imu], axis=-1)
    return out.astype(np.float32)


def feature_row(layout: str, a, g, q, out: np.ndarray | None = None) -> np.ndarray:
    """One sample's feature row (run-time side, scalar math).

    Parameters
    ----------
    layout : str
        One of :data:`LAYOUTS`.
    a : sequence of 3 float
        Specific force, body frame, m/s^2.
    g : sequence of 3 float
        Angular rate, body frame, rad/s.
    q : sequence of 4 float
        Orientation wxyz body -> ENU (need not be exactly unit; normalised).
    out : ndarray float32 [F], optional
        Written in place and returned when given.

    Returns
    -------
    ndarray float32 [F]
    """
    ax, ay, az = float(a[0]), float(a[1]), float(a[2])
    gx, gy, gz = float(g[0]), float(g[1]), float(g[2])
    if out is None:
        out = np.empty(feature_size(layout), dtype=np.float32)
    if layout == "ag":
        out[:] = (ax, ay, az, gx, gy, gz)
        return out
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    s = 1.0 / (w * w + x * x + y * y + z * z) ** 0.5
    w, x, y, z = w * s, x * s, y * s, z * s
    r20 = 2.0 * (x * z - w * y)
    r21 = 2.0 * (y * z + w * x)
    r22 = 1.0 - 2.0 * (x * x + y * y)
    if layout == "ag_up":
        out[:] = (ax, ay, az, gx, gy, gz, r20, r21, r22)
        return out
    if layout not in ("enu", "enu_ag"):
        _names(layout)
        raise ValueError(f"layout {layout!r} is built by the filter from its state, not from (a, g, q)")
    r00 = 1.0 - 2.0 * (y * y + z * z)
    r01 = 2.0 * (x * y - w * z)
    r02 = 2.0 * (x * z + w * y)
    r10 = 2.0 * (x * y + w * z)
    r11 = 1.0 - 2.0 * (x * x + z * z)
    r12 = 2.0 * (y * z - w * x)
    row = (
        r00 * ax + r01 * ay + r02 * az,  # (R a)_e
        r10 * ax + r11 * ay + r12 * az,  # (R a)_n
        r20 * ax + r21 * ay + r22 * az - GRAVITY,  # (R a)_u - G
        r00 * gx + r01 * gy + r02 * gz,  # (R g)_e
        r10 * gx + r11 * gy + r12 * gz,  # (R g)_n
        r20 * gx + r21 * gy + r22 * gz,  # (R g)_u
    )
    if layout == "enu":
        out[:] = row
    else:
        out[:] = row + (ax, ay, az, gx, gy, gz)
    return out
