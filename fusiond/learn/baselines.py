"""Classical baselines for the theta-increment task, on the same windows the cascade LSTMs see.

Every baseline answers the question each learned model answers: given the
window's N = m + n - 1 IMU samples, its DMP orientation ``q`` and the label
increments of the two n-step intervals before (``y_prev``), what is the label
increment over the window's last n IMU steps?  Window sample ``s`` is at time
``s dt``; the last n steps end at samples ``m-1 .. N-1``, so they start at
sample ``m - 2`` (the instant of the label ``y0``).

``zero_order_hold``
    The label does not move: ``dY = 0``.  Its MAE is the mean |increment|.
``constant_velocity``
    The label keeps its last rate: ``dY = y_prev[1]`` (the previous n-step increment).
``strapdown_orientation``
    Gyro integration from the DMP orientation at sample m-2,
    ``q_s = q_{s-1} Exp((g_{s-1} + g_s) / 2 dt)``, converted to the Euler increment.
``strapdown_position``
    Gravity-compensated double integration of the rotated specific force,
    ``a_s = R(q_s) f_s - G e_z``, from the initialization Gamma's velocity at
    sample m-2; optionally with the IMU-to-tip lever arm (the tip is where the
    stereo label is, the accelerometer sits on the stylus' back end).

All functions are numpy only (no torch), vectorised over windows, units as in
:mod:`fusiond.learn.data`: a m/s^2, g rad/s, angles deg, positions mm, dt s.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fusiond.core.features import rotation_matrices
from fusiond.shared import GRAVITY
from fusiond.shared import wrap180_array as wrap_deg  # the one angle wrap, [-180, 180)

__all__ = [
    "zero_order_hold",
    "constant_velocity",
    "strapdown_orientation",
    "strapdown_position",
    "gamma_velocity",
    "wrap_deg",
]


def _check(imu: np.ndarray, q: np.ndarray | None, m: int, n: int) -> None:
    if imu.ndim != 3 or imu.shape[2] != 6:
        raise ValueError(f"imu must have shape [W, N, 6], got {imu.shape}")
    if imu.shape[1] != m + n - 1:
        raise ValueError(f"windows have {imu.shape[1]} samples, expected N = m + n - 1 = {m + n - 1}")
    if m < 2:
        raise ValueError(f"strapdown needs m >= 2 (the start sample m-2 must be in the window), got m={m}")
    if q is not None and q.shape != imu.shape[:2] + (4,):
        raise ValueError(f"q must have shape {imu.shape[:2] + (4,)}, got {q.shape}")


def zero_order_hold(y_prev: np.ndarray) -> np.ndarray:
    """Increment 0 for every window.

    Parameters
    ----------
    y_prev : array [W, 2, 3]
        Only its length is used.

    Returns
    -------
    ndarray float64 [W, 3]
    """
    return np.zeros((np.asarray(y_prev).shape[0], 3))


def constant_velocity(y_prev: np.ndarray) -> np.ndarray:
    """The previous n-step label increment, ``dY = y_prev[:, 1]`` (deg or mm).

    Parameters
    ----------
    y_prev : array [W, 2, 3]
        Label increments of the two n-step intervals before the last n steps, earliest first.

    Returns
    -------
    ndarray float64 [W, 3]
    """
    return np.asarray(y_prev, dtype=np.float64)[:, 1].copy()


def strapdown_orientation(imu: np.ndarray, q: np.ndarray, m: int, n: int, dt: float) -> np.ndarray:
    """Euler increment over the last n steps from gyro integration.

    Parameters
    ----------
    imu : array [W, N, 6]
        Raw ``[a (m/s^2), g (rad/s)]`` body frame.
    q : array [W, N, 4]
        DMP orientation wxyz body -> ENU at each sample; only sample m-2 (the start) is used.
    m, n : int
        Cell window and ratio (N = m + n - 1).
    dt : float
        IMU period, s.

    Returns
    -------
    ndarray float64 [W, 3]
        ``[dyaw, dpitch, droll]`` deg, wrapped to [-180, 180).
    """
    imu = np.asarray(imu, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    _check(imu, q, m, n)
    s0 = m - 2
    start = Rotation.from_quat(q[:, s0][:, [1, 2, 3, 0]])
    rot = start
    for s in range(m - 1, m + n - 1):
        w = 0.5 * (imu[:, s - 1, 3:] + imu[:, s, 3:])  # trapezoid of the body rate over step s, rad/s
        rot = rot * Rotation.from_rotvec(w * dt)  # q_s = q_{s-1} Exp(w dt) (body-frame rate: right product)
    ypr0 = start.as_euler("ZYX", degrees=True)
    ypr1 = rot.as_euler("ZYX", degrees=True)
    return wrap_deg(ypr1 - ypr0)  # dY = ypr(q_{N-1}) - ypr(q_{m-2})


def gamma_velocity(kind: str, y_prev: np.ndarray, n: int, dt: float, rng: np.random.Generator | None = None):
    """Tip velocity (mm/s) at the start of the last n steps, as the initialization Gamma assumes it.

    ``uniform_velocity``: ``v0 = y1 / (n dt)``.  ``uniform_acceleration``: the
    interval means ``y0 / (n dt)`` and ``y1 / (n dt)`` lie n dt apart, so
    ``a = (y1 - y0) / (n dt)^2`` and, half an interval after the y1 centre,
    ``v0 = y1 / (n dt) + a n dt / 2``.  ``random``: Gamma's random motion
    state, ``v0 = u y1 / (n dt)`` with ``u ~ U(0, 2)`` per window and axis
    (mean: the known rate), as :func:`fusiond.core.cells.gamma_steps` draws it.

    Parameters
    ----------
    kind : {"uniform_velocity", "uniform_acceleration", "random"} (or u, ua, r)
    y_prev : array [W, 2, 3]
        mm.
    n : int
    dt : float
        s.
    rng : numpy Generator, optional
        For ``random`` (default ``default_rng(0)``).

    Returns
    -------
    ndarray float64 [W, 3]
    """
    kind = {"u": "uniform_velocity", "ua": "uniform_acceleration", "r": "random"}.get(kind, kind)
    y_prev = np.asarray(y_prev, dtype=np.float64)
    y0, y1 = y_prev[:, 0], y_prev[:, 1]
    T = n * dt  # s, one label interval
    if kind == "uniform_velocity":
        return y1 / T  # v0 = y1 / (n dt)
    if kind == "uniform_acceleration":
        return y1 / T + (y1 - y0) / (2.0 * T)  # v0 = y1/T + a T/2, a = (y1 - y0)/T^2
    if kind == "random":
        rng = np.random.default_rng(0) if rng is None else rng
        return rng.uniform(0.0, 2.0, y1.shape) * y1 / T  # v0 = u y1 / T, E[u] = 1
    raise ValueError(f"unknown initialization {kind!r}; choose uniform_velocity, uniform_acceleration or random")


def strapdown_position(imu: np.ndarray, q: np.ndarray, y_prev: np.ndarray, m: int, n: int, dt: float,
                       init: str = "uniform_velocity", lever_mm: tuple | None = None,
                       rng: np.random.Generator | None = None) -> np.ndarray:
    """Tip position increment over the last n steps by strapdown double integration.

    Parameters
    ----------
    imu : array [W, N, 6]
        Raw ``[a (m/s^2), g (rad/s)]`` body frame.
    q : array [W, N, 4]
        DMP orientation wxyz body -> ENU at each sample.
    y_prev : array [W, 2, 3]
        Previous n-step position label increments (mm), for the initial velocity.
    m, n : int
        Cell window and ratio.
    dt : float
        IMU period, s.
    init : str
        Initialization whose velocity starts the integration (:func:`gamma_velocity`).
    lever_mm : tuple of 3 float, optional
        Tip relative to the accelerometer in the body frame, mm (the stylus'
        design value is ``(0, 0, -90)``: the IMU sits 90 mm up the body z
        axis).  None integrates the accelerometer as if it were at the tip.
    rng : numpy Generator, optional
        For ``init="random"``.

    Returns
    -------
    ndarray float64 [W, 3]
        ``[dx, dy, dz]`` mm, ENU.
    """
    imu = np.asarray(imu, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    _check(imu, q, m, n)
    s0 = m - 2
    seg = slice(s0, m + n - 1)  # samples m-2 .. N-1
    r = rotation_matrices(q[:, seg] / np.linalg.norm(q[:, seg], axis=-1, keepdims=True))  # [W, n+1, 3, 3]
    acc = np.einsum("wsij,wsj->wsi", r, imu[:, seg, :3])  # R(q_s) f_s, m/s^2
    acc[..., 2] -= GRAVITY  # a_s = R f_s - G e_z
    acc *= 1000.0  # mm/s^2
    v = gamma_velocity(init, y_prev, n, dt, rng)  # tip velocity at sample m-2, mm/s
    if lever_mm is not None:
        lever = np.asarray(lever_mm, dtype=np.float64)
        w0 = imu[:, s0, 3:]  # body rate at the start, rad/s
        v = v - np.einsum("wij,wj->wi", r[:, 0], np.cross(w0, lever))  # v_imu = v_tip - R (w x r_tip)
    dp = np.zeros_like(v)
    for k in range(1, n + 1):
        a = 0.5 * (acc[:, k - 1] + acc[:, k])  # trapezoid over step k
        dp += v * dt + 0.5 * a * dt * dt  # p += v dt + a dt^2 / 2
        v = v + a * dt  # v += a dt
    if lever_mm is not None:
        dp += np.einsum("wij,j->wi", r[:, -1] - r[:, 0], lever)  # p_tip = p_imu + R r_tip
    return dp
