"""Trajectory accuracy: a pure metrics core (numpy + scipy), in the manner of evo.

Every function takes arrays and returns arrays or plain dicts; nothing here
reads files or clocks, so replay, the demo, the benches and the evaluation all
score poses the same way.

Conventions
-----------
- Times are integer microseconds on one clock (the daemon clock).
- Positions in mm, quaternions ``(w, x, y, z)`` body -> ENU.
- Orientation error is the angle of the relative rotation
  ``dR = R_ref^T R_est`` (deg), optionally after removing the constant
  rotation offset between the two trajectories (``align=True``): the DMP's
  mounting misalignment and yaw reference are not observable by any fusion of
  these sensors, so scoring against the simulator's truth without removing it
  would measure the sensor, not the estimator.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from fusiond.shared import wrap180_array


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Reorder quaternions from the protocol's ``(w, x, y, z)`` to scipy's ``(x, y, z, w)``."""
    q = np.asarray(q, dtype=float)
    return q[..., [1, 2, 3, 0]]


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Reorder quaternions from scipy's ``(x, y, z, w)`` to ``(w, x, y, z)``."""
    q = np.asarray(q, dtype=float)
    return q[..., [3, 0, 1, 2]]


def rotations(q_wxyz: np.ndarray) -> Rotation:
    """scipy Rotation from ``(w, x, y, z)`` quaternions (normalised by scipy)."""
    return Rotation.from_quat(wxyz_to_xyzw(q_wxyz))


def interpolate_reference(
    ref_ts: np.ndarray, ref_p: np.ndarray, ref_q: np.ndarray, ts: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference pose at the instants ``ts``.

    Position by linear interpolation, orientation by slerp.  Instants outside
    the reference's span are flagged invalid rather than extrapolated.

    Parameters
    ----------
    ref_ts : (K,) int, us, strictly increasing
    ref_p : (K, 3) float, mm
    ref_q : (K, 4) float, wxyz
    ts : (M,) int, us

    Returns
    -------
    p : (M, 3) mm
    q : (M, 4) wxyz
    valid : (M,) bool, ``ref_ts[0] <= ts <= ref_ts[-1]``
    """
    ref_ts = np.asarray(ref_ts, dtype=np.int64)
    ts = np.asarray(ts, dtype=np.int64)
    valid = (ts >= ref_ts[0]) & (ts <= ref_ts[-1])
    tc = np.clip(ts, ref_ts[0], ref_ts[-1])
    t0 = ref_ts[0]
    rel_ref = (ref_ts - t0).astype(float)
    rel = (tc - t0).astype(float)
    p = np.stack([np.interp(rel, rel_ref, np.asarray(ref_p)[:, i]) for i in range(3)], axis=1)
    slerp = Slerp(rel_ref, rotations(ref_q))
    q = xyzw_to_wxyz(slerp(rel).as_quat())
    return p, q, valid


def rotation_offset(est_q: np.ndarray, ref_q: np.ndarray) -> Rotation:
    """The constant rotation ``C`` that best maps the reference onto the estimate.

    ``R_est ~= C R_ref`` for a fixed world-frame offset (yaw reference, mounting
    misalignment expressed in the world frame); ``C`` is the chordal mean of
    ``R_est R_ref^T`` (scipy ``Rotation.mean``).
    """
    return (rotations(est_q) * rotations(ref_q).inv()).mean()


def two_sided_offsets(est_q: np.ndarray, ref_q: np.ndarray, max_samples: int = 3000) -> tuple[Rotation, Rotation]:
    """The constant rotations ``C_w``, ``C_b`` that best map the reference onto the estimate, ``R_est ~= C_w R_ref C_b``.

    An orientation sensor reports its own frame: offset from the reference in
    heading (a world-side rotation ``C_w``) and by its mounting (a body-side
    rotation ``C_b``), both constant.  Least squares on the rotation angles,
    ``min sum_i |Log((C_w R_ref,i C_b)^T R_est,i)|^2`` over the six rotation-vector
    components (scipy ``least_squares``), started from the world-side chordal mean
    and fitted on at most ``max_samples`` evenly spaced samples.  (Alternating
    chordal means converge slowly here: five rounds left 0.3 deg of a 2 deg mount.)
    """
    from scipy.optimize import least_squares

    r_est, r_ref = rotations(est_q), rotations(ref_q)
    step = max(1, len(r_est) // max_samples)
    re, rr = r_est[::step], r_ref[::step]
    cw0 = (re * rr.inv()).mean()

    def resid(x):
        cw = Rotation.from_rotvec(x[:3]) * cw0
        cb = Rotation.from_rotvec(x[3:])
        return ((cw * rr * cb).inv() * re).as_rotvec().ravel()

    x = least_squares(resid, np.zeros(6), method="lm").x
    return Rotation.from_rotvec(x[:3]) * cw0, Rotation.from_rotvec(x[3:])


def heading_detrended_error_deg(ts_us: np.ndarray, est_q: np.ndarray, ref_q: np.ndarray) -> np.ndarray:
    """Orientation error (deg) with both constant offsets *and* a linear heading drift removed.

    After :func:`two_sided_offsets`, the residual rotation in the world frame,
    ``E = R_est (C_w R_ref C_b)^T``, has its heading (rotation-vector z) fitted by a line in
    time, ``psi(t) = a + b t``, and removed: ``E' = Rz(-psi(t)) E``.  A magnetometer-less DMP's
    yaw drifts by 0.1-0.5 deg/min (SENSORS), which no fusion of these sensors observes well;
    this reading shows what is left when the drift is set aside (informative, not a target).
    """
    cw, cb = two_sided_offsets(est_q, ref_q)
    r_est, r_ref = rotations(est_q), rotations(ref_q)
    e = r_est * (cw * r_ref * cb).inv()
    z = e.as_rotvec()[:, 2]
    t = (np.asarray(ts_us, dtype=np.int64) - int(ts_us[0])) * 1e-6
    b, a = np.polyfit(t, z, 1)  # psi(t) = a + b t
    e2 = Rotation.from_rotvec(np.c_[np.zeros((len(t), 2)), -(a + b * t)]) * e
    return np.degrees(e2.magnitude())


def orientation_error_deg(est_q: np.ndarray, ref_q: np.ndarray, align: bool | str = True) -> np.ndarray:
    """Angle (deg) of the relative rotation per sample, after removing constant offsets.

    ``align=False``: ``dR = R_ref^T R_est``; ``True``: ``(C R_ref)^T R_est`` with the
    world-side offset ``C`` (:func:`rotation_offset`); ``"both"``: ``(C_w R_ref C_b)^T R_est``
    with world- and body-side offsets (:func:`two_sided_offsets`), the error of an
    orientation sensor in its own frame.
    """
    r_est = rotations(est_q)
    r_ref = rotations(ref_q)
    if align == "both":
        cw, cb = two_sided_offsets(est_q, ref_q)
        r_ref = cw * r_ref * cb
    elif align:
        r_ref = rotation_offset(est_q, ref_q) * r_ref
    return np.degrees((r_ref.inv() * r_est).magnitude())


def ypr_error_deg(est_q: np.ndarray, ref_q: np.ndarray, align: bool = True) -> np.ndarray:
    """Per-axis Euler error ``[yaw, pitch, roll]`` (deg) after optional alignment, wrapped to [-180, 180)."""
    r_est = rotations(est_q)
    r_ref = rotations(ref_q)
    if align:
        r_ref = rotation_offset(est_q, ref_q) * r_ref
    d = r_est.as_euler("ZYX", degrees=True) - r_ref.as_euler("ZYX", degrees=True)
    return wrap180_array(d)


def pose_errors(
    ts: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    ref_ts: np.ndarray,
    ref_p: np.ndarray,
    ref_q: np.ndarray,
    align: bool = True,
) -> dict:
    """Score an estimated trajectory against a reference.

    Returns
    -------
    dict
        ``n`` scored samples; ``pos_mae_mm`` (mean |e| over the three axes),
        ``pos_mae_axis_mm`` [x, y, z], ``pos_rmse_mm`` (of the error norm),
        ``pos_p99_mm`` (error norm), ``ori_mae_deg`` (mean rotation angle),
        ``ori_mae_ypr_deg`` [yaw, pitch, roll], ``ori_p99_deg``.
    """
    rp, rq, valid = interpolate_reference(ref_ts, ref_p, ref_q, ts)
    p = np.asarray(p, dtype=float)[valid]
    q = np.asarray(q, dtype=float)[valid]
    rp, rq = rp[valid], rq[valid]
    if len(p) == 0:
        return {"n": 0}
    e = p - rp
    norm = np.linalg.norm(e, axis=1)
    ang = orientation_error_deg(q, rq, align=align)
    ypr = np.abs(ypr_error_deg(q, rq, align=align))
    return {
        "n": int(len(p)),
        "pos_mae_mm": float(np.mean(np.abs(e))),
        "pos_mae_axis_mm": np.mean(np.abs(e), axis=0).tolist(),
        "pos_rmse_mm": float(np.sqrt(np.mean(norm**2))),
        "pos_p99_mm": float(np.percentile(norm, 99)),
        "ori_mae_deg": float(np.mean(ang)),
        "ori_mae_ypr_deg": np.mean(ypr, axis=0).tolist(),
        "ori_p99_deg": float(np.percentile(ang, 99)),
    }


def hold_newest(
    query_us: np.ndarray, avail_us: np.ndarray, values: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The "hold the newest fix" baseline: at each query instant, the newest value already available.

    Parameters
    ----------
    query_us : (M,) int, us
        When a pose is wanted (e.g. the IMU datagram's arrival).
    avail_us : (K,) int, us, non-decreasing
        When each fix became available (its arrival at the daemon).
    values : (K, D)
        The fixes (rows with NaN, e.g. occluded positions, are skipped).

    Returns
    -------
    held : (M, D) the held value (NaN before the first fix)
    valid : (M,) bool
    """
    values = np.asarray(values, dtype=float)
    ok = ~np.isnan(values).any(axis=1)
    avail = np.asarray(avail_us, dtype=np.int64)[ok]
    vals = values[ok]
    idx = np.searchsorted(avail, np.asarray(query_us, dtype=np.int64), side="right") - 1
    valid = idx >= 0
    held = np.full((len(idx), values.shape[1]), np.nan)
    held[valid] = vals[idx[valid]]
    return held, valid


def newest_before(query_us: np.ndarray, avail_us: np.ndarray, ok: np.ndarray | None = None) -> np.ndarray:
    """Index of the newest entry available (``avail_us <= query``) at each query instant, -1 when none.

    ``avail_us`` must be non-decreasing (arrival order); entries with ``ok`` False are skipped.
    """
    avail = np.asarray(avail_us, dtype=np.int64)
    idx_all = np.arange(len(avail))
    if ok is not None:
        avail, idx_all = avail[ok], idx_all[ok]
    j = np.searchsorted(avail, np.asarray(query_us, dtype=np.int64), side="right") - 1
    return np.where(j >= 0, idx_all[np.maximum(j, 0)], -1)


def constant_velocity(query_us: np.ndarray, at_us: np.ndarray, avail_us: np.ndarray, fix_t_us: np.ndarray,
                      fix_p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The "constant velocity from the last two fixes" baseline.

    At each query (a pose's IMU arrival, ``query_us``) take the two newest valid fixes
    that had arrived, ``(t0, p0)`` and ``(t1, p1)`` at their sample instants, and
    extrapolate to the pose's instant ``at_us``: ``p = p1 + (p1 - p0) (t - t1) / (t1 - t0)``.

    Returns
    -------
    p : (M, 3) mm (NaN where fewer than two fixes had arrived)
    valid : (M,) bool
    """
    fix_p = np.asarray(fix_p, dtype=float)
    ok = ~np.isnan(fix_p).any(axis=1)
    avail = np.asarray(avail_us, dtype=np.int64)[ok]
    t = np.asarray(fix_t_us, dtype=np.int64)[ok].astype(float)
    p = fix_p[ok]
    j = np.searchsorted(avail, np.asarray(query_us, dtype=np.int64), side="right") - 1
    valid = j >= 1
    out = np.full((len(j), 3), np.nan)
    jj = j[valid]
    t1, t0 = t[jj], t[jj - 1]
    dt = np.where(t1 > t0, t1 - t0, np.nan)
    v = (p[jj] - p[jj - 1]) / dt[:, None]  # mm/us
    out[valid] = p[jj] + v * (np.asarray(at_us, dtype=float)[valid] - t1)[:, None]
    valid &= ~np.isnan(out).any(axis=1)
    return out, valid


def sigma_coverage(err: np.ndarray, sigma: np.ndarray, k: float = 2.0) -> float:
    """Share of error components within ``k`` sigma: ``|e_ij| <= k s_i`` over every sample i and axis j.

    ``err`` (M, 3), ``sigma`` (M,) the per-axis 1-sigma each sample states.  For an honest
    Gaussian sigma the share is 95.4 % at ``k = 2``.
    """
    err = np.abs(np.asarray(err, dtype=float))
    s = np.asarray(sigma, dtype=float)[:, None]
    ok = np.isfinite(s[:, 0])
    if not ok.any():
        return float("nan")
    return float(np.mean(err[ok] <= k * s[ok]))
