"""Learning datasets: recordings -> the windows the cascade LSTMs train on.

One target at a time (``"orientation"`` or ``"position"``).  For each
recording and stylus:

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
4. **Windows.**  A window ends at IMU sample ``e`` and holds the N = m + n - 1
   samples ``e-N+1 .. e``.  With ``L(t)`` the label at sample ``t``:

       y          = L(e) - L(e - n)                       (increment over the last n steps)
       y_prev[0]  = L(e - 2n) - L(e - 3n),  y_prev[1] = L(e - n) - L(e - 2n)
       y0         = L(e - n)
       y_truth    = T(e) - T(e - n)                       (T: the simulator's truth, NaN without)

   so a window's *extent* is the samples ``e - max(N - 1, 3n) .. e``; it is kept
   only if the extent has no IMU gap, every label in it is defined, and ``q``
   is defined over its N samples.
5. **Splits.**  Each stylus series is cut 8:1:1 (``split``) in time order by
   IMU sample index; a window belongs to a split only if its whole extent lies
   inside it, so no window crosses a boundary.  Normalisation statistics come
   from the training split only.

Any ``n`` works, whatever the ratio of the IMU rate to the label rate: labels
are interpolated at the IMU instants, which in general fall between label
samples anyway (the clocks are not phase-locked).  When ``n`` is not a multiple
of that ratio (odd ``n`` for a 100 Hz DMP under a 200 Hz IMU, ``n`` not a
multiple of 10 for 20 Hz stereo) the increment simply spans a fraction of a
label period and rests more on the interpolator.

Units: a m/s^2, g rad/s (raw body frame), angles deg, positions mm,
times int64 microseconds on the daemon clock.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline, make_smoothing_spline
from scipy.spatial.transform import Rotation, RotationSpline

from fusiond.core.clock_fit import fit_clock
from fusiond.shared import sha256_file as file_sha256  # noqa: F401  (this module's name for it)
from fusiond.shared import wrap180_array as wrap_deg  # noqa: F401  (the one angle wrap, [-180, 180))

__all__ = [
    "WindowConfig",
    "Windows",
    "DatasetSplits",
    "StylusSeries",
    "build_dataset",
    "recording_windows",
    "stylus_series",
    "file_sha256",
    "quat_wxyz_to_ypr_deg",
    "wrap_deg",
]

TARGETS = ("orientation", "position")
POS_LABELS = ("cubic", "smoothing", "kalman")  # WindowConfig.pos_spline: how the stereo fixes become labels
_SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class WindowConfig:
    """What windows to cut from the recordings.

    Parameters
    ----------
    target : {"orientation", "position"}
        Which label: DMP ``[yaw, pitch, roll]`` (deg) or stereo ``[x, y, z]`` (mm).
    m : int
        IMU samples in one shared-LSTM cell's input window.
    n : int
        Cells in the cascade = IMU steps the label increment spans (the ratio).
    samples : int or None
        IMU samples taken from the start of each stylus series (30,000 as in
        the paper); None takes all.
    split : tuple of int
        Train : validation : test proportions, in time order.
    stride : int
        Step between consecutive window ends, IMU samples.
    gap_factor : float
        A time step longer than this many nominal periods is a gap (IMU, DMP
        and stereo streams alike).
    min_run : int
        Fewest label samples in a run between gaps for it to be interpolated.
    devs : tuple of int or None
        Styluses to use; None uses every stylus with IMU data.
    pos_spline : {"cubic", "smoothing", "kalman"}
        Position labels: the interpolating cubic spline through the stereo
        fixes (as the paper), or a cubic smoothing spline per axis with its
        smoothing chosen by generalised cross-validation, which averages out
        part of the stereo noise (and, like any 20 Hz label, cannot see tremor),
        or ``"kalman"``: the Rauch-Tung-Striebel smoothed tip of the
        loosely-coupled filter (:func:`fusiond.learn.kalman.run_kalman`) over
        the stylus' own IMU, DMP and stereo streams, with the DMP stamps at
        their estimated lag.  It uses no truth; the IMU fills in the motion
        between the fixes (tremor), the fixes on both sides of an instant bound
        its drift.  Defined over the same runs of fixes as the splines.
    dmp_lag : {None, "estimate"}
        None: the DMP samples sit at their own time stamps (as the paper).
        ``"estimate"``: each stylus' DMP stamps are first moved back by its
        lag estimated over the whole recording
        (:func:`fusiond.learn.lag.shift_dmp_stamps`: gyro-vs-DMP rotation
        matching plus the gyro's filter delay), so the orientation labels and
        the window's ``q`` describe the motion at the IMU instants they are
        paired with.  Applied by :func:`build_dataset`; the labels are still
        the DMP's quaternions.
    """

    target: str
    m: int = 10
    n: int = 2
    samples: int | None = 30000
    split: tuple = (8, 1, 1)
    stride: int = 1
    gap_factor: float = 1.5
    min_run: int = 4
    devs: tuple | None = None
    pos_spline: str = "cubic"
    dmp_lag: str | None = None

    def __post_init__(self) -> None:
        def bad(key: str, why: str) -> None:
            raise ValueError(f"WindowConfig.{key}: {why} (got {getattr(self, key)!r})")

        if self.target not in TARGETS:
            bad("target", f"must be one of {TARGETS}")
        for key in ("m", "n", "stride"):
            v = getattr(self, key)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1):
                bad(key, "must be an integer >= 1")
        if self.samples is not None and not (isinstance(self.samples, (int, np.integer)) and self.samples >= 1):
            bad("samples", "must be a positive integer or None")
        if not (
            isinstance(self.split, tuple)
            and len(self.split) == 3
            and all(isinstance(x, (int, float)) and x >= 0 for x in self.split)
            and self.split[0] > 0
        ):
            bad("split", "must be a tuple of three non-negative numbers, train > 0")
        if not self.gap_factor > 1.0:
            bad("gap_factor", "must be > 1")
        if not (isinstance(self.min_run, int) and self.min_run >= 2):
            bad("min_run", "must be an integer >= 2")
        if self.pos_spline not in POS_LABELS:
            bad("pos_spline", f"must be one of {POS_LABELS}")
        if self.dmp_lag not in (None, "estimate"):
            bad("dmp_lag", 'must be None (the DMP stamps as they are) or "estimate"')

    @property
    def N(self) -> int:
        """IMU samples per window, N = m + n - 1."""
        return self.m + self.n - 1

    @property
    def extent(self) -> int:
        """IMU steps a window reaches back from its last sample: max(N - 1, 3n)."""
        return max(self.N - 1, 3 * self.n)


@dataclass
class Windows:
    """W windows of N = m + n - 1 IMU samples, with labels (see the module docstring).

    Attributes
    ----------
    imu : float32 [W, N, 6]
        ``[ax, ay, az]`` m/s^2 and ``[gx, gy, gz]`` rad/s, raw body frame.
    q : float32 [W, N, 4]
        DMP orientation at each IMU sample, ``(w, x, y, z)`` body -> ENU.
    y : float32 [W, 3]
        Label increment over the last n IMU steps: ``[dyaw, dpitch, droll]``
        deg or ``[dx, dy, dz]`` mm.
    y_prev : float32 [W, 2, 3]
        Label increments of the two n-step intervals before those, earliest first.
    y0 : float32 [W, 3]
        Label value at the start of the last n steps (ypr deg or p mm).
    y_truth : float32 [W, 3]
        The increment ``y`` from the truth channel; NaN without truth.
    t_end : int64 [W]
        Daemon-clock instant of the last sample, us.
    recording : int32 [W]
        Index of the source recording in the ``paths`` given.
    dev : int32 [W] or None
        Stylus id of each window.
    """

    imu: np.ndarray
    q: np.ndarray
    y: np.ndarray
    y_prev: np.ndarray
    y0: np.ndarray
    y_truth: np.ndarray
    t_end: np.ndarray
    recording: np.ndarray
    dev: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.y.shape[0])

    @classmethod
    def empty(cls, N: int) -> "Windows":
        """No windows, with the right shapes and dtypes."""
        f = np.float32
        return cls(
            imu=np.zeros((0, N, 6), f), q=np.zeros((0, N, 4), f), y=np.zeros((0, 3), f),
            y_prev=np.zeros((0, 2, 3), f), y0=np.zeros((0, 3), f), y_truth=np.zeros((0, 3), f),
            t_end=np.zeros(0, np.int64), recording=np.zeros(0, np.int32), dev=np.zeros(0, np.int32),
        )

    @staticmethod
    def concat(parts: list["Windows"], N: int) -> "Windows":
        """Concatenate windows (in the order given)."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return Windows.empty(N)
        out = {}
        for f in fields(Windows):
            cols = [getattr(p, f.name) for p in parts]
            out[f.name] = None if any(c is None for c in cols) else np.concatenate(cols)
        return Windows(**out)

    def select(self, idx: np.ndarray) -> "Windows":
        """The windows at ``idx`` (indices or boolean mask)."""
        return Windows(**{
            f.name: None if getattr(self, f.name) is None else getattr(self, f.name)[idx] for f in fields(Windows)
        })


@dataclass
class DatasetSplits:
    """Train / validation / test windows with training-split statistics.

    Attributes
    ----------
    train, val, test : Windows
    stats : dict of str to numpy.ndarray
        ``imu_mean``, ``imu_std`` [6] over the training windows' samples and
        ``y_mean``, ``y_std`` [3] over the training labels (float32; a std
        below 1e-6 is raised to 1e-6).
    sources : list of dict
        Per recording: ``path``, ``sha256``, ``samples`` (IMU samples used,
        all styluses), ``windows`` (per split) and, with
        ``WindowConfig.dmp_lag="estimate"``, ``dmp_shift_ms`` (stylus id ->
        how far its DMP stamps were moved back, ms).
    config : WindowConfig
    """

    train: Windows
    val: Windows
    test: Windows
    stats: dict[str, np.ndarray]
    sources: list[dict[str, Any]]
    config: WindowConfig | None = None


# ----------------------------------------------------------------------------
# helpers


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


def imu_rate_hz(rec) -> float | None:
    """The recording's IMU rate, Hz: 1e6 / the median sender-clock step (us) over its styluses; None without IMU."""
    steps = [np.diff(np.asarray(s["ts"], dtype=np.float64)) for s in rec.imu.values() if len(s["ts"]) > 1]
    steps = np.concatenate(steps) if steps else np.zeros(0)
    steps = steps[steps > 0]
    if steps.size == 0:
        return None
    return round(1e6 / float(np.median(steps)), 2)  # f = 1 / median(dt), all styluses' steps pooled


def source_entry(path: str, rec, per_split: dict, used: int, dmp_shift_ms: dict | None = None) -> dict:
    """What a checkpoint records of one training recording: path, sha256, samples, windows per split, IMU rate."""
    src = {"path": path, "sha256": file_sha256(path), "samples": used,
           "windows": {k: len(v) for k, v in per_split.items()}, "imu_rate_hz": imu_rate_hz(rec)}
    if dmp_shift_ms is not None:
        src["dmp_shift_ms"] = dmp_shift_ms
    return src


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


# ----------------------------------------------------------------------------
# per stylus series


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


def _split_bounds(K: int, split: tuple) -> list[tuple[int, int]]:
    """Sample-index ranges [lo, hi) of the train, val and test parts of a K-sample series."""
    w = np.asarray(split, dtype=np.float64)
    c = np.round(np.cumsum(w) / w.sum() * K).astype(np.int64)
    c[-1] = K
    lo = np.r_[0, c[:-1]]
    return [(int(a), int(b)) for a, b in zip(lo, c)]


def series_windows(series: StylusSeries, cfg: WindowConfig, recording: int = 0, dev: int = 0) -> dict[str, Windows]:
    """Cut one stylus series into windows, per split (see the module docstring).

    Returns
    -------
    dict of str to Windows
        ``"train"``, ``"val"``, ``"test"``.
    """
    K = len(series)
    n, N, L = cfg.n, cfg.N, cfg.extent
    out = {name: Windows.empty(N) for name in _SPLITS}
    if K < L + 1:
        return out
    e = np.arange(L, K, cfg.stride, dtype=np.int64)  # candidate window ends
    ok = np.ones(e.size, dtype=bool)

    def none_in(flags: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """No flag set at indices lo..hi inclusive."""
        cs = np.r_[0, np.cumsum(flags, dtype=np.int64)]
        return cs[hi + 1] - cs[lo] == 0

    ok &= none_in(series.gap_before, e - L + 1, e)  # no gap inside the extent
    ok &= none_in(~np.all(np.isfinite(series.label), axis=1), e - 3 * n, e)  # labels defined
    glab = series.label if series.gamma_label is None else series.gamma_label
    if series.gamma_label is not None:
        ok &= none_in(~np.all(np.isfinite(glab), axis=1), e - 3 * n, e - n)
    ok &= none_in(~np.all(np.isfinite(series.q), axis=1), e - N + 1, e)  # q defined
    e = e[ok]
    lab = series.label
    y = lab[e] - lab[e - n]  # y = L(e) - L(e - n)
    y_prev = np.stack([glab[e - 2 * n] - glab[e - 3 * n], glab[e - n] - glab[e - 2 * n]], axis=1)
    y0 = lab[e - n]
    y_truth = series.truth[e] - series.truth[e - n]
    if cfg.target == "orientation":
        y, y_prev, y_truth = wrap_deg(y), wrap_deg(y_prev), wrap_deg(y_truth)
    idx = e[:, None] + np.arange(-N + 1, 1)[None, :]
    allw = Windows(
        imu=series.imu[idx].astype(np.float32),
        q=series.q[idx].astype(np.float32),
        y=y.astype(np.float32),
        y_prev=y_prev.astype(np.float32),
        y0=y0.astype(np.float32),
        y_truth=y_truth.astype(np.float32),
        t_end=series.t[e].astype(np.int64),
        recording=np.full(e.size, recording, dtype=np.int32),
        dev=np.full(e.size, dev, dtype=np.int32),
    )
    for name, (lo, hi) in zip(_SPLITS, _split_bounds(K, cfg.split)):
        inside = (e - L >= lo) & (e < hi)  # the whole extent lies in [lo, hi)
        out[name] = allw.select(inside)
    return out


def recording_windows(rec: Any, cfg: WindowConfig, recording: int = 0) -> tuple[dict[str, Windows], int]:
    """Windows of every (selected) stylus of a loaded recording, per split, and the IMU samples used.

    The recording's DMP stamps are taken as they are (``cfg.dmp_lag`` is applied
    by :func:`build_dataset`, which loads the recording).
    """
    parts: dict[str, list[Windows]] = {name: [] for name in _SPLITS}
    used = 0
    devs = sorted(rec.imu) if cfg.devs is None else [d for d in cfg.devs if d in rec.imu]
    for dev in devs:
        series = stylus_series(rec, dev, cfg)
        if series is None:
            continue
        used += len(series)
        for name, w in series_windows(series, cfg, recording, dev).items():
            parts[name].append(w)
    return {name: Windows.concat(parts[name], cfg.N) for name in _SPLITS}, used


def _stats(train: Windows) -> dict[str, np.ndarray]:
    x = train.imu.reshape(-1, 6).astype(np.float64)
    y = train.y.astype(np.float64)
    return {
        "imu_mean": x.mean(axis=0).astype(np.float32),
        "imu_std": np.maximum(x.std(axis=0), 1e-6).astype(np.float32),
        "y_mean": y.mean(axis=0).astype(np.float32),
        "y_std": np.maximum(y.std(axis=0), 1e-6).astype(np.float32),
    }


def build_dataset(paths: list[str], cfg: WindowConfig, progress: bool | None = None) -> DatasetSplits:
    """Build train / val / test windows for one target from MCAP recordings.

    Parameters
    ----------
    paths : list of str
        Recordings (:mod:`fusiond.recording` MCAP files).
    cfg : WindowConfig
    progress : bool, optional
        Show a progress bar over the files (default: when stderr is a terminal).

    Returns
    -------
    DatasetSplits

    Raises
    ------
    ValueError
        If ``paths`` is empty or no training window could be cut.
    FileNotFoundError
        If a recording does not exist.
    """
    from fusiond.recording import load_recording  # floor-2 module, imported when used

    paths = [os.fspath(p) for p in paths]
    if not paths:
        raise ValueError("build_dataset: no recordings given (record or simulate one: `fusiond simulate ...`)")
    for p in paths:
        if not os.path.isfile(p):
            raise FileNotFoundError(f"build_dataset: recording {p!r} does not exist")
    if progress is None:
        progress = sys.stderr.isatty()
    it = paths
    if progress:
        from tqdm import tqdm

        it = tqdm(paths, desc=f"windows ({cfg.target})", unit="file")
    parts: dict[str, list[Windows]] = {name: [] for name in _SPLITS}
    sources = []
    for i, p in enumerate(it):
        rec = load_recording(p)
        shifts = None
        if cfg.dmp_lag == "estimate":
            from fusiond.learn.lag import shift_dmp_stamps

            shifts = shift_dmp_stamps(rec)  # ts <- ts - L per stylus, L = L_gyro + gyro filter delay
        per_split, used = recording_windows(rec, cfg, recording=i)
        for name in _SPLITS:
            parts[name].append(per_split[name])
        sources.append(source_entry(p, rec, per_split, used, shifts))
    splits = {name: Windows.concat(parts[name], cfg.N) for name in _SPLITS}
    if len(splits["train"]) == 0:
        raise ValueError(
            f"build_dataset: no training window for target {cfg.target!r} with m={cfg.m}, n={cfg.n} in {paths} "
            "(too few samples, or no DMP/stereo labels)"
        )
    return DatasetSplits(
        train=splits["train"], val=splits["val"], test=splits["test"], stats=_stats(splits["train"]),
        sources=sources, config=cfg,
    )
