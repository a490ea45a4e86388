"""A classical loosely-coupled Kalman filter: the reference the cascade LSTMs are compared with.

Two filters run side by side, causally, over one stylus' stream (numpy only):

**Attitude** (error-state, 6 states ``[dtheta, b_g]``): the nominal
orientation ``q`` (wxyz, body -> ENU) is propagated with the bias-corrected
gyro, ``q_k = q_{k-1} Exp((g_k - b_g) dt)``; each DMP quaternion ``q_m`` is a
direct measurement of it, residual ``r = Log(q^-1 q_m)`` (body-frame angle),
``H = [I 0]``.  Error propagation ``F = [[I - [w]x dt, -I dt], [0, I]]``.

**Position** (linear, 15 states ``[p, v, b_a, phi, r]``): ``p``, ``v`` are the
accelerometer's position (mm) and velocity (mm/s) in ENU, ``b_a`` the
accelerometer bias (m/s^2, body), ``phi`` the small misalignment (rad)
between the raw IMU and the DMP frame, ``r`` the tip relative to the
accelerometer in the body frame (mm).  With the attitude filter's ``R``::

    a    = R ((f - b_a) + phi x f) - G e_z          (m/s^2, ENU; f: specific force)
    p_k  = p + v dt + a dt^2 / 2,  v_k = v + a dt   (x 1000: mm)
    z    = p + R r                                  (stereo tip fix, H = [I 0 0 0 R])

The lever arm ``r`` and the misalignment make the filter track the *tip*
the cameras see from an accelerometer on the stylus' back end; both are
observable once the stylus turns.  Measurements are applied at the first
IMU instant at or after their own time stamp (exposure for stereo, read
instant for the DMP), in time order, so nothing later than an instant is
used to estimate it.  Units: a m/s^2, g rad/s, mm, mm/s, times in us.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fusiond.core.features import rotation_matrices
from fusiond.shared import GRAVITY, wrap180_array

__all__ = ["KalmanConfig", "KalmanTrack", "run_kalman", "open_loop_increments"]


@dataclass(frozen=True)
class KalmanConfig:
    """Noise model of the loosely-coupled filter (1 sigma).

    Parameters
    ----------
    gyro_noise : float
        Gyro white noise, rad/s per sample (MPU-6050: 0.005 deg/s/sqrt(Hz) at 200 Hz ~ 1.2e-3).
    gyro_bias_rw : float
        Gyro bias random walk, rad/s/sqrt(s).
    gyro_bias0 : float
        Initial gyro bias uncertainty, rad/s (calibrated residual +-0.2 deg/s).
    dmp_sigma_deg : float
        DMP orientation measurement noise per axis, deg (noise, quantisation and latency).
    accel_noise : float
        Process noise on the acceleration, m/s^2 per sample: sensor noise plus what the model
        leaves out (scale and cross-axis errors, the DMP latency, DLPF lag).
    accel_bias_rw : float
        Accelerometer bias random walk, m/s^2/sqrt(s).
    accel_bias0 : float
        Initial accelerometer bias uncertainty, m/s^2.
    misalign0_deg : float
        Initial IMU-to-DMP misalignment uncertainty, deg.
    lever_mm : tuple of float
        Prior tip position relative to the accelerometer, body frame, mm (stylus design value).
    lever0_mm : tuple of float
        Its uncertainty per body axis, mm (lateral offsets are small, the length along z varies).
    pos_sigma_mm : float
        Stereo fix noise per axis, mm.
    vel0_mm_s : float
        Initial velocity uncertainty, mm/s.
    """

    gyro_noise: float = 1.5e-3
    gyro_bias_rw: float = 2e-5
    gyro_bias0: float = np.deg2rad(0.3)
    dmp_sigma_deg: float = 0.02
    accel_noise: float = 0.3
    accel_bias_rw: float = 2e-3
    accel_bias0: float = 0.15
    misalign0_deg: float = 1.0
    lever_mm: tuple = (0.0, 0.0, -90.0)
    lever0_mm: tuple = (5.0, 5.0, 30.0)
    pos_sigma_mm: float = 0.3
    vel0_mm_s: float = 100.0

    def __post_init__(self) -> None:
        for key in ("gyro_noise", "dmp_sigma_deg", "accel_noise", "pos_sigma_mm", "vel0_mm_s"):
            if not getattr(self, key) > 0:
                raise ValueError(f"KalmanConfig.{key} must be > 0 (got {getattr(self, key)!r})")
        for key in ("lever_mm", "lever0_mm"):
            if len(getattr(self, key)) != 3:
                raise ValueError(f"KalmanConfig.{key} must hold 3 numbers (got {getattr(self, key)!r})")


@dataclass
class KalmanTrack:
    """The filter's estimate after each IMU sample.

    Attributes
    ----------
    p : float64 [K, 3]
        Tip position, mm ENU (NaN before the first stereo fix).
    q : float64 [K, 4]
        Orientation wxyz body -> ENU.
    ypr : float64 [K, 3]
        ``[yaw, pitch, roll]`` deg, yaw and roll unwrapped along the track.
    lever : float64 [K, 3]
        Estimated tip relative to the accelerometer, body frame, mm.
    accel_bias : float64 [K, 3]
        m/s^2, body frame.
    x : float64 [K, 15]
        Position-filter state ``[p_imu, v, b_a, phi, r]`` after each sample (NaN before the first fix).
    gyro_bias : float64 [K, 3]
        rad/s, body frame.
    p_smooth : float64 [K, 3] or None
        With ``run_kalman(..., smooth=True)``: the tip position from the
        Rauch-Tung-Striebel smoothed position state (every measurement of the
        run, before and after each instant), mm ENU; NaN before the first fix.
    """

    p: np.ndarray
    q: np.ndarray
    ypr: np.ndarray
    lever: np.ndarray
    accel_bias: np.ndarray
    x: np.ndarray | None = None
    gyro_bias: np.ndarray | None = None
    p_smooth: np.ndarray | None = None


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _exp_q(phi: np.ndarray) -> np.ndarray:
    """Quaternion wxyz of the rotation vector ``phi`` (rad)."""
    a = float(np.sqrt(phi @ phi))
    if a < 1e-12:
        return np.array([1.0, 0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2]])
    s = np.sin(0.5 * a) / a
    return np.array([np.cos(0.5 * a), s * phi[0], s * phi[1], s * phi[2]])


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of wxyz quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def _log_q(q: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of the wxyz quaternion ``q`` (shortest way)."""
    if q[0] < 0:
        q = -q
    v = q[1:]
    s = float(np.sqrt(v @ v))
    if s < 1e-12:
        return 2.0 * v
    return 2.0 * np.arctan2(s, q[0]) / s * v


def _events(t_imu: np.ndarray, t_meas: np.ndarray) -> np.ndarray:
    """Index of the first IMU instant at or after each measurement time (K when after the last)."""
    return np.searchsorted(t_imu, t_meas, side="left")


def run_kalman(t_imu: np.ndarray, imu: np.ndarray, dmp_t: np.ndarray, dmp_q: np.ndarray, pos_t: np.ndarray,
               pos_p: np.ndarray, cfg: KalmanConfig = KalmanConfig(), smooth: bool = False) -> KalmanTrack:
    """Run both filters causally over one stylus' stream (and optionally smooth the position).

    Parameters
    ----------
    t_imu : int64 [K]
        IMU sample instants, us, increasing (one clock for every stream).
    imu : array [K, 6]
        Raw ``[a (m/s^2), g (rad/s)]`` body frame.
    dmp_t : int64 [J]
        DMP sample instants, us.
    dmp_q : array [J, 4]
        DMP quaternions wxyz body -> ENU.
    pos_t : int64 [P]
        Stereo fix instants (exposure), us.
    pos_p : array [P, 3]
        Tip fixes, mm ENU; NaN rows (occlusion) are skipped.
    cfg : KalmanConfig
    smooth : bool
        Also run the Rauch-Tung-Striebel backward pass over the position
        filter (:func:`_rts`) and return the smoothed tip in
        ``KalmanTrack.p_smooth``.  Offline only (labels): it uses the future.

    Returns
    -------
    KalmanTrack

    Raises
    ------
    ValueError
        If there is no DMP sample to start the attitude from, or the shapes disagree.
    """
    t_imu = np.asarray(t_imu, dtype=np.int64)
    imu = np.asarray(imu, dtype=np.float64)
    K = t_imu.size
    if imu.shape != (K, 6):
        raise ValueError(f"imu must have shape [{K}, 6], got {imu.shape}")
    dmp_t = np.asarray(dmp_t, dtype=np.int64)
    dmp_q = np.asarray(dmp_q, dtype=np.float64)
    pos_t = np.asarray(pos_t, dtype=np.int64)
    pos_p = np.asarray(pos_p, dtype=np.float64)
    seen = np.all(np.isfinite(pos_p), axis=1)
    pos_t, pos_p = pos_t[seen], pos_p[seen]
    o = np.argsort(dmp_t, kind="stable")
    dmp_t, dmp_q = dmp_t[o], dmp_q[o]
    o = np.argsort(pos_t, kind="stable")
    pos_t, pos_p = pos_t[o], pos_p[o]
    if dmp_t.size == 0:
        raise ValueError("run_kalman: no DMP sample to start the attitude from")
    dmp_at = _events(t_imu, dmp_t)
    pos_at = _events(t_imu, pos_t)
    dts = np.diff(t_imu).astype(np.float64) * 1e-6  # s

    # attitude: nominal q, gyro bias, error covariance [dtheta, b_g]
    q = dmp_q[0] / np.linalg.norm(dmp_q[0])
    bg = np.zeros(3)
    Pa = np.diag([np.deg2rad(1.0) ** 2] * 3 + [cfg.gyro_bias0 ** 2] * 3)
    Ra = np.eye(3) * np.deg2rad(cfg.dmp_sigma_deg) ** 2
    # position: x = [p, v, b_a, phi, r]
    x = np.zeros(15)
    x[12:15] = cfg.lever_mm
    Pp = np.diag([1e6] * 3 + [cfg.vel0_mm_s ** 2] * 3 + [cfg.accel_bias0 ** 2] * 3
                 + [np.deg2rad(cfg.misalign0_deg) ** 2] * 3 + [float(s) ** 2 for s in cfg.lever0_mm])
    Rp = np.eye(3) * cfg.pos_sigma_mm ** 2
    started = False
    out_p = np.full((K, 3), np.nan)
    out_q = np.empty((K, 4))
    out_r = np.empty((K, 3))
    out_b = np.empty((K, 3))
    out_x = np.full((K, 15), np.nan)
    out_bg = np.empty((K, 3))
    if smooth:  # per sample: predicted and filtered state and covariance, transition from the sample before
        rec_xp = np.full((K, 15), np.nan)
        rec_Pp = np.zeros((K, 15, 15))
        rec_F = np.zeros((K, 15, 15))
        rec_Pf = np.zeros((K, 15, 15))
    jd = jp = 0
    eye3 = np.eye(3)
    for k in range(K):
        dt = dts[k - 1] if k > 0 else 0.0
        f, g = imu[k, :3], imu[k, 3:]
        if k > 0 and dt > 0:
            # --- attitude prediction: q <- q Exp((g - b_g) dt)
            w = g - bg
            q = _qmul(q, _exp_q(w * dt))
            q /= np.linalg.norm(q)
            Fa = np.eye(6)
            Fa[:3, :3] -= _skew(w) * dt  # d(dtheta)/dt = -[w]x dtheta - db_g
            Fa[:3, 3:] = -eye3 * dt
            # angle noise (sigma_g dt)^2, bias random walk sigma_bg^2 dt
            Qa = np.diag([(cfg.gyro_noise * dt) ** 2] * 3 + [cfg.gyro_bias_rw ** 2 * dt] * 3)
            Pa = Fa @ Pa @ Fa.T + Qa
            # --- position prediction (only once a fix has started the track)
            if started:
                R = rotation_matrices(q)
                fc = f - x[6:9] + np.cross(x[9:12], f)  # bias- and misalignment-corrected specific force
                a = (R @ fc - np.array([0.0, 0.0, GRAVITY])) * 1000.0  # a = R f_c - G e_z, mm/s^2
                x[0:3] += x[3:6] * dt + 0.5 * a * dt * dt  # p += v dt + a dt^2 / 2
                x[3:6] += a * dt  # v += a dt
                Fp = np.eye(15)
                Fp[0:3, 3:6] = eye3 * dt
                da_db = -R * 1000.0  # da/db_a
                da_dphi = -R @ _skew(f) * 1000.0  # da/dphi: R (phi x f) = -R [f]x phi
                Fp[0:3, 6:9] = 0.5 * da_db * dt * dt
                Fp[3:6, 6:9] = da_db * dt
                Fp[0:3, 9:12] = 0.5 * da_dphi * dt * dt
                Fp[3:6, 9:12] = da_dphi * dt
                qa = (cfg.accel_noise * 1000.0) ** 2  # (mm/s^2)^2 per sample
                Qp = np.zeros((15, 15))
                Qp[0:3, 0:3] = eye3 * qa * dt ** 4 / 4.0
                Qp[0:3, 3:6] = Qp[3:6, 0:3] = eye3 * qa * dt ** 3 / 2.0
                Qp[3:6, 3:6] = eye3 * qa * dt * dt
                Qp[6:9, 6:9] = eye3 * cfg.accel_bias_rw ** 2 * dt
                Pp = Fp @ Pp @ Fp.T + Qp
                if smooth:
                    rec_xp[k], rec_Pp[k], rec_F[k] = x, Pp, Fp
        # --- DMP updates due by this instant: r = Log(q^-1 q_m), H = [I 0]
        while jd < dmp_t.size and dmp_at[jd] <= k:
            qm = dmp_q[jd] / np.linalg.norm(dmp_q[jd])
            qinv = q * np.array([1.0, -1.0, -1.0, -1.0])
            r = _log_q(_qmul(qinv, qm))
            S = Pa[:3, :3] + Ra
            Kg = Pa[:, :3] @ np.linalg.inv(S)
            dx = Kg @ r
            q = _qmul(q, _exp_q(dx[:3]))
            q /= np.linalg.norm(q)
            bg = bg + dx[3:]
            Pa = (np.eye(6) - Kg[:, :3] @ np.eye(3, 6)) @ Pa
            jd += 1
        # --- stereo updates: z = p + R r, H = [I 0 0 0 R]
        while jp < pos_t.size and pos_at[jp] <= k:
            R = rotation_matrices(q)
            if not started:
                x[0:3] = pos_p[jp] - R @ x[12:15]
                started = True
            else:
                H = np.zeros((3, 15))
                H[:, 0:3] = eye3
                H[:, 12:15] = R
                res = pos_p[jp] - (x[0:3] + R @ x[12:15])
                S = H @ Pp @ H.T + Rp
                Kg = Pp @ H.T @ np.linalg.inv(S)
                x = x + Kg @ res
                IKH = np.eye(15) - Kg @ H
                Pp = IKH @ Pp @ IKH.T + Kg @ Rp @ Kg.T  # Joseph form
            jp += 1
        out_q[k] = q if q[0] >= 0 else -q
        out_r[k] = x[12:15]
        out_b[k] = x[6:9]
        out_bg[k] = bg
        if started:
            out_x[k] = x
            if smooth:
                rec_Pf[k] = Pp
            out_p[k] = x[0:3] + rotation_matrices(q) @ x[12:15]  # tip = p_imu + R r
    ypr = Rotation.from_quat(out_q[:, [1, 2, 3, 0]]).as_euler("ZYX", degrees=True)
    for c in (0, 2):
        ypr[:, c] = np.unwrap(ypr[:, c], period=360.0)
    p_s = None
    if smooth:
        xs = _rts(out_x, rec_Pf, rec_xp, rec_Pp, rec_F)
        p_s = xs[:, 0:3] + np.einsum("kij,kj->ki", rotation_matrices(out_q), xs[:, 12:15])  # tip = p_imu + R r
    return KalmanTrack(p=out_p, q=out_q, ypr=ypr, lever=out_r, accel_bias=out_b, x=out_x, gyro_bias=out_bg,
                       p_smooth=p_s)


def _rts(xf: np.ndarray, Pf: np.ndarray, xp: np.ndarray, Pp: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Rauch-Tung-Striebel backward pass over the position filter's record.

    With filtered ``x_k|k, P_k|k``, predicted ``x_k+1|k, P_k+1|k`` and the
    transition ``F_k+1`` (sample k -> k+1)::

        C_k    = P_k|k F_k+1^T P_k+1|k^-1
        x_k|K  = x_k|k + C_k (x_k+1|K - x_k+1|k)

    Samples where the filter had not started (NaN in ``xf``) stay NaN; the
    pass starts from the last sample, where the smoothed state is the filtered one.

    Returns
    -------
    float64 [K, 15]
    """
    xs = xf.copy()
    K = xf.shape[0]
    for k in range(K - 2, -1, -1):
        if not np.isfinite(xf[k, 0]) or not np.isfinite(xp[k + 1, 0]):
            continue
        # C^T = P_k+1|k^-1 F P_k|k (P symmetric)
        Ct = np.linalg.solve(Pp[k + 1], F[k + 1] @ Pf[k])
        xs[k] = xf[k] + Ct.T @ (xs[k + 1] - xp[k + 1])
    return xs


def open_loop_increments(track: KalmanTrack, t_imu: np.ndarray, imu: np.ndarray, ends: np.ndarray, n: int,
                         target: str) -> np.ndarray:
    """n-step increments from the filter's state at ``e - n`` propagated to ``e`` with no measurement.

    This puts the filter in the learned models' information setting: everything up to
    sample ``e - n``, then only the IMU (and, for position, the attitude filter's orientation,
    as the models get the window's DMP orientation) over the last n steps.

    Parameters
    ----------
    track : KalmanTrack
        From :func:`run_kalman` over ``t_imu``, ``imu``.
    t_imu : int64 [K]
        us.
    imu : array [K, 6]
    ends : int array [W]
        Sample indices ``e`` of the window ends (``e >= n``).
    n : int
    target : {"orientation", "position"}

    Returns
    -------
    ndarray float64 [W, 3]
        ``[dyaw, dpitch, droll]`` deg (wrapped) or ``[dx, dy, dz]`` mm of the tip; NaN where the
        position filter had not started at ``e - n``.
    """
    ends = np.asarray(ends, dtype=np.int64)
    s0 = ends - n
    if np.any(s0 < 0):
        raise ValueError("open_loop_increments: every window end needs n samples before it")
    dt = np.diff(np.asarray(t_imu, dtype=np.int64)).astype(np.float64) * 1e-6  # dt[k-1]: step k-1 -> k, s
    imu = np.asarray(imu, dtype=np.float64)
    if target == "orientation":
        q0 = track.q[s0]
        start = Rotation.from_quat(q0[:, [1, 2, 3, 0]])
        rot = start
        bg = track.gyro_bias[s0]
        for j in range(1, n + 1):
            k = s0 + j
            rot = rot * Rotation.from_rotvec((imu[k, 3:] - bg) * dt[k - 1][:, None])  # q <- q Exp((g - b_g) dt)
        d = rot.as_euler("ZYX", degrees=True) - start.as_euler("ZYX", degrees=True)
        return wrap180_array(d)
    x = track.x[s0]
    p, v, ba, phi, r = x[:, 0:3].copy(), x[:, 3:6].copy(), x[:, 6:9], x[:, 9:12], x[:, 12:15]
    for j in range(1, n + 1):
        k = s0 + j
        R = rotation_matrices(track.q[k])
        f = imu[k, :3]
        fc = f - ba + np.cross(phi, f)
        a = np.einsum("wij,wj->wi", R, fc)
        a[:, 2] -= GRAVITY  # a = R f_c - G e_z
        a *= 1000.0  # mm/s^2
        h = dt[k - 1][:, None]
        p += v * h + 0.5 * a * h * h  # p += v dt + a dt^2 / 2
        v += a * h
    tip_end = p + np.einsum("wij,wj->wi", rotation_matrices(track.q[ends]), r)  # tip = p_imu + R r
    tip_start = x[:, 0:3] + np.einsum("wij,wj->wi", rotation_matrices(track.q[s0]), r)
    return tip_end - tip_start
