"""Learning labels: one stylus's IMU series on the daemon clock, with its labels at every IMU instant.

For each recording and stylus (:func:`stylus_series`):

1. **Clocks.**  Every stream's ``ts`` is mapped onto the daemon clock with
   :func:`fusiond.core.clock_fit.fit_clock`, fitted on that stream's own
   ``tx`` (``ts`` where absent) against its arrivals (a sender clock jump
   splits the fit into segments, see :func:`fusiond.core.clock_fit.fit_clock`).  IMU and DMP come from the
   inertial controller's clock, ``pos`` from the visual controller's.
2. **IMU series.**  Samples sorted by mapped time, duplicates (same ``seq``
   and ``ts``) dropped, the first ``samples`` kept.  A *gap* sits before sample ``j``
   when ``seq`` does not step by one (a dropped datagram) or when the time
   step exceeds ``gap_factor`` nominal periods; no window spans a gap.
3. **Labels at the IMU instants.**  With ``dmp_lag="estimate"`` each
   stylus' DMP stamps are first moved back by its estimated lag behind the
   motion (:mod:`fusiond.learn.lag`); by default they are used as stamped.
   Orientation: the DMP quaternions are interpolated with :class:`scipy.spatial.transform.RotationSpline` (C2
   cubic in the rotation vector, per run of DMP samples without a gap) and
   converted to ``[yaw, pitch, roll]`` degrees, intrinsic Z-Y'-X''; yaw and
   roll are unwrapped along each run, and increments are wrapped to
   [-180, 180) (:func:`fusiond.shared.wrap180_array`, the published poses' wrap).  Position: the stereo fixes are interpolated with a cubic
   spline per run of consecutive fixes (optionally a GCV smoothing spline,
   ``pos_spline="smoothing"``); a run ends at an occlusion (``nil``) or a
   stereo gap, so no label interval touches either.  The DMP
   orientation ``q`` is interpolated at the IMU instants for both targets.

(Steps 4-5, the windows and the splits, are :mod:`fusiond.learn.windows`; the
pipeline as a whole is :mod:`fusiond.learn.data`.)

Units: a m/s^2, g rad/s (raw body frame), angles deg, positions mm,
times int64 microseconds on the daemon clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline, make_smoothing_spline
from scipy.spatial.transform import Rotation, RotationSpline

from fusiond.core.clock_fit import fit_clock
from fusiond.metrics import newest_before
from fusiond.learn.windows import WindowConfig

__all__ = [
    "StylusSeries",
    "stylus_series",
    "quat_wxyz_to_ypr_deg",
]


def quat_wxyz_to_ypr_deg(q: np.ndarray) -> np.ndarray:
    """``(w, x, y, z)`` quaternions [K, 4] -> ``[yaw, pitch, roll]`` deg [K, 3], intrinsic Z-Y'-X''."""
    q = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_euler("ZYX", degrees=True)


def _unwrap_runs(ypr: np.ndarray, run_id: np.ndarray) -> np.ndarray:
    """Unwrap yaw and roll (columns 0 and 2) along each run of equal ``run_id`` (>= 0)."""
    out = ypr.copy()
    if run_id.size == 0:
        return out
    starts = np.flatnonzero(np.r_[True, run_id[1:] != run_id[:-1]])
    ends = np.r_[starts[1:], run_id.size]
    for s, e in zip(starts, ends):
        if run_id[s] < 0:
            continue
        for c in (0, 2):
            out[s:e, c] = np.unwrap(ypr[s:e, c], period=360.0)
    return out


def _runs(t: np.ndarray, ok: np.ndarray, gap_us: float) -> list[tuple[int, int]]:
    """Maximal index ranges [i, j) of consecutive ``ok`` samples with steps <= gap_us."""
    brk = np.ones(t.size, dtype=bool)  # a run starts at i
    brk[1:] = (np.diff(t) > gap_us) | ~ok[1:] | ~ok[:-1]
    starts = np.flatnonzero(brk)
    ends = np.r_[starts[1:], t.size]
    return [(int(s), int(e)) for s, e in zip(starts, ends) if ok[s]]


def _sorted_unique(t_local: np.ndarray, seq: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """Indices ordering a stream by mapped time, duplicates (same ``seq`` and ``ts``; first arrival kept) dropped."""
    _, first = np.unique(np.stack([seq, ts], axis=1), axis=0, return_index=True)  # first occurrence in arrival order
    keep = np.sort(first)
    order = keep[np.argsort(t_local[keep], kind="stable")]
    if order.size > 1:  # identical mapped times would break the splines: keep the first
        dup = np.r_[False, np.diff(t_local[order]) <= 0]
        order = order[~dup]
    return order


def _nominal_period(t: np.ndarray) -> float:
    d = np.diff(t)
    d = d[d > 0]
    if d.size == 0:
        return float("inf")
    return float(np.median(d))


def _map_stream(s: dict[str, np.ndarray]) -> np.ndarray:
    """Daemon-clock instants of a stream's samples (fit on tx/arrival, in arrival order)."""
    fit = fit_clock(s["tx"], s["arrival"])
    return fit.to_local(s["ts"], index=np.arange(s["ts"].size))


def arrived_fixes(pos: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A stylus's stereo fixes in arrival order, as a scorer needs them to ask "what had arrived by then".

    Parameters
    ----------
    pos : dict of str to ndarray
        One stylus's ``pos`` stream of :func:`fusiond.recording.load_recording` (``ts``, ``tx``, ``arrival``, ``p``).

    Returns
    -------
    dict of str to ndarray
        ``arrival`` (us, non-decreasing), ``t`` (the fix's sample instant on the daemon clock, us), ``p`` (mm,
        NaN for ``nil``) and ``ok`` (a valid position), sorted by arrival (stable).
    """
    t = _map_stream(pos)
    order = np.argsort(pos["arrival"], kind="stable")
    p = np.asarray(pos["p"])[order]
    return {"arrival": np.asarray(pos["arrival"])[order], "t": np.asarray(t)[order], "p": p,
            "ok": np.all(np.isfinite(p), axis=1)}


def newest_fix_age_ms(fixes: dict[str, np.ndarray], arrival_us: np.ndarray, at_us: np.ndarray) -> np.ndarray:
    """How old the newest valid fix that had arrived is at each pose, ms (inf before the first one).

    ``age = at - t_fix`` with ``t_fix`` the sample instant of the newest valid fix of ``fixes``
    (:func:`arrived_fixes`) whose arrival is at or before the pose's ``arrival_us``; ``at_us`` is the pose's
    own instant.  The scorers split poses by it: in vision (a recent fix) or in an occlusion.
    """
    j = newest_before(arrival_us, fixes["arrival"], fixes["ok"])
    return np.where(j >= 0, (np.asarray(at_us) - fixes["t"][np.maximum(j, 0)]) / 1000.0, np.inf)


@dataclass
class StylusSeries:
    """One stylus's IMU series with its labels at every IMU sample.

    Attributes
    ----------
    t : int64 [K]
        IMU sample instants on the daemon clock, us.
    imu : float32 [K, 6]
        Raw accelerometer (m/s^2) and gyroscope (rad/s).
    gap_before : bool [K]
        True when sample j does not follow sample j-1 contiguously.
    q : float64 [K, 4]
        DMP orientation interpolated at the IMU instants (NaN where undefined).
    label : float64 [K, 3]
        Target label at the IMU instants (NaN where undefined).
    truth : float64 [K, 3]
        The same quantity from the truth channel (NaN where absent).
    imu_seq : int64 [K]
    gamma_label : float64 [K, 3] or None
        Where ``y_prev`` (the initialization's input) comes from, when not
        ``label``: with ``pos_spline="kalman"`` the smoothing-spline labels, as
        the daemon's Gamma comes from smoothed fixes (a velocity the smoother's
        labels know better than anything the daemon has at run time).
    """

    t: np.ndarray
    imu: np.ndarray
    gap_before: np.ndarray
    q: np.ndarray
    label: np.ndarray
    truth: np.ndarray
    imu_seq: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    gamma_label: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t.size)


def _orientation_at(t_imu: np.ndarray, dmp: dict[str, np.ndarray], cfg: WindowConfig, origin: int):
    """DMP quaternion (wxyz) and unwrapped ypr (deg) at the IMU instants; NaN outside the DMP runs."""
    K = t_imu.size
    q_out = np.full((K, 4), np.nan)
    ypr = np.full((K, 3), np.nan)
    run_of = np.full(K, -1, dtype=np.int64)
    if dmp is None or dmp["ts"].size < cfg.min_run:
        return q_out, ypr
    td = _map_stream(dmp)
    order = _sorted_unique(td, dmp["seq"], dmp["ts"])
    td = td[order]
    qd = dmp["q"][order]
    qd = qd / np.linalg.norm(qd, axis=1, keepdims=True)
    gap = cfg.gap_factor * _nominal_period(td)
    for k, (i, j) in enumerate(_runs(td, np.ones(td.size, bool), gap)):
        if j - i < cfg.min_run:
            continue
        ts = (td[i:j] - origin) / 1e6  # s
        spline = RotationSpline(ts, Rotation.from_quat(qd[i:j][:, [1, 2, 3, 0]]))
        lo = np.searchsorted(t_imu, td[i], side="left")
        hi = np.searchsorted(t_imu, td[j - 1], side="right")
        if hi <= lo:
            continue
        rot = spline((t_imu[lo:hi] - origin) / 1e6)
        xyzw = rot.as_quat()
        xyzw *= np.where(xyzw[:, 3:4] < 0, -1.0, 1.0)  # w >= 0
        q_out[lo:hi] = xyzw[:, [3, 0, 1, 2]]
        ypr[lo:hi] = rot.as_euler("ZYX", degrees=True)
        run_of[lo:hi] = k
    return q_out, _unwrap_runs(ypr, run_of)


def _position_at(t_imu: np.ndarray, pos: dict[str, np.ndarray] | None, cfg: WindowConfig, origin: int,
                 smoothed: np.ndarray | None = None):
    """Stereo tip position (mm) at the IMU instants per run of fixes; NaN elsewhere.

    By cubic spline through the run's fixes, or (``smoothed`` given, ``[K, 3]``
    at the IMU instants) that track inside each run.
    """
    K = t_imu.size
    out = np.full((K, 3), np.nan)
    if pos is None or pos["ts"].size < cfg.min_run:
        return out
    tp = _map_stream(pos)
    order = _sorted_unique(tp, pos["seq"], pos["ts"])
    tp = tp[order]
    pp = pos["p"][order]
    seen = np.all(np.isfinite(pp), axis=1)  # False at an occlusion (nil)
    gap = cfg.gap_factor * _nominal_period(tp)
    smooth = cfg.pos_spline == "smoothing"
    min_run = max(cfg.min_run, 5) if smooth else cfg.min_run  # a smoothing spline needs 5 points
    for i, j in _runs(tp, seen, gap):
        if j - i < min_run:
            continue
        ts = (tp[i:j] - origin) / 1e6  # s
        lo = np.searchsorted(t_imu, tp[i], side="left")
        hi = np.searchsorted(t_imu, tp[j - 1], side="right")
        if hi <= lo:
            continue
        x = (t_imu[lo:hi] - origin) / 1e6
        if smoothed is not None:
            out[lo:hi] = smoothed[lo:hi]
        elif smooth:
            # argmin_f sum (p_i - f(t_i))^2 + lam * int f''^2, lam by GCV, per axis
            out[lo:hi] = np.stack([make_smoothing_spline(ts, pp[i:j, c])(x) for c in range(3)], axis=1)
        else:
            out[lo:hi] = CubicSpline(ts, pp[i:j], axis=0)(x)
    return out


def _truth_at(imu_seq: np.ndarray, truth: dict[str, np.ndarray] | None, target: str) -> np.ndarray:
    """Truth label ([yaw, pitch, roll] deg unwrapped, or p mm) at each IMU sample, matched by imu_seq."""
    K = imu_seq.size
    out = np.full((K, 3), np.nan)
    if truth is None or truth["ts"].size == 0:
        return out
    tseq = truth["imu_seq"]
    order = np.argsort(tseq, kind="stable")
    tseq_s = tseq[order]
    pos = np.clip(np.searchsorted(tseq_s, imu_seq), 0, tseq_s.size - 1)
    hit = tseq_s[pos] == imu_seq
    src = order[pos[hit]]
    if target == "position":
        out[hit] = truth["p"][src]
    else:
        ypr = quat_wxyz_to_ypr_deg(truth["q"][src])
        run = np.zeros(ypr.shape[0], dtype=np.int64)
        full = np.full((K, 3), np.nan)
        full[hit] = _unwrap_runs(ypr, run)
        out = full
    return out


def _kalman_tip(rec: Any, dev: int, t: np.ndarray, imu: np.ndarray, cfg: WindowConfig) -> np.ndarray:
    """RTS-smoothed tip (mm, [K, 3] at the IMU instants ``t``) of the loosely-coupled filter; NaN without DMP/stereo.

    The DMP samples sit at their lag-corrected instants: as they are when the
    recording's stamps were already shifted (``cfg.dmp_lag == "estimate"``),
    else moved back by :func:`fusiond.learn.lag.dmp_shift_us` here.
    """
    from fusiond.learn.kalman import run_kalman  # numpy only; imported when these labels are asked for

    dmp, pos = rec.dmp.get(dev), rec.pos.get(dev)
    if dmp is None or pos is None or dmp["ts"].size == 0 or pos["ts"].size < cfg.min_run:
        return np.full((t.size, 3), np.nan)  # no filter, no label (never a silent fall-back to a spline)
    t_dmp = _map_stream(dmp)
    if cfg.dmp_lag != "estimate":
        from fusiond.learn.lag import dmp_shift_us

        t_dmp = t_dmp - int(round(dmp_shift_us(rec, dev)))  # the sample shows the motion at ts - L
    return run_kalman(t, imu, t_dmp, dmp["q"], _map_stream(pos), pos["p"], smooth=True).p_smooth


def stylus_series(rec: Any, dev: int, cfg: WindowConfig) -> StylusSeries | None:
    """Build one stylus's IMU series and labels from a loaded recording.

    Parameters
    ----------
    rec : fusiond.recording.Recording
        A loaded recording (``imu``, ``dmp``, ``pos``, ``truth`` dicts per dev).
    dev : int
        Stylus id.
    cfg : WindowConfig

    Returns
    -------
    StylusSeries or None
        None when the stylus has fewer IMU samples than one window needs.
    """
    imu = rec.imu.get(dev)
    if imu is None or imu["ts"].size < cfg.extent + 1:
        return None
    ti = _map_stream(imu)
    order = _sorted_unique(ti, imu["seq"], imu["ts"])
    if cfg.samples is not None:
        order = order[: cfg.samples]
    t = ti[order]
    seq = imu["seq"][order]
    x = np.concatenate([imu["a"][order], imu["g"][order]], axis=1).astype(np.float32)
    period = _nominal_period(t)
    gap_before = np.zeros(t.size, dtype=bool)
    gap_before[0] = True
    gap_before[1:] = (np.mod(np.diff(seq), 2**32) != 1) | (np.diff(t) > cfg.gap_factor * period)
    origin = int(t[0])
    q, ypr = _orientation_at(t, rec.dmp.get(dev), cfg, origin)
    gamma_label = None
    if cfg.target == "orientation":
        label = ypr
    elif cfg.pos_spline == "kalman":
        label = _position_at(t, rec.pos.get(dev), cfg, origin, _kalman_tip(rec, dev, t, x, cfg))
        gamma_label = _position_at(t, rec.pos.get(dev), replace(cfg, pos_spline="smoothing"), origin)
    else:
        label = _position_at(t, rec.pos.get(dev), cfg, origin)
    truth = _truth_at(seq, rec.truth.get(dev), cfg.target)
    return StylusSeries(t=t, imu=x, gap_before=gap_before, q=q, label=label, truth=truth, imu_seq=seq,
                        gamma_label=gamma_label)
