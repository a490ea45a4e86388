"""Learning windows: what a window holds and how a stylus series is cut into them, per split.

A *stylus series* (:class:`fusiond.learn.labels.StylusSeries`) is one stylus's IMU
samples with their labels at the IMU instants; :func:`series_windows` cuts it,
as a :class:`WindowConfig` says, into :class:`Windows`:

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
   from the training split only (:func:`fusiond.learn.data.build_dataset`).

(Steps 1-3, the clocks, the IMU series and the labels, are
:mod:`fusiond.learn.labels`; the pipeline as a whole is :mod:`fusiond.learn.data`.)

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

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from fusiond.shared import wrap180_array as wrap_deg  # the one angle wrap, [-180, 180)

if TYPE_CHECKING:
    from fusiond.learn.labels import StylusSeries  # series_windows' input; labels.py imports this module

__all__ = [
    "WindowConfig",
    "Windows",
    "series_windows",
]

TARGETS = ("orientation", "position")
POS_LABELS = ("cubic", "smoothing", "kalman")  # WindowConfig.pos_spline: how the stereo fixes become labels
SPLITS = ("train", "val", "test")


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
        paired with.  Applied by :func:`fusiond.learn.data.build_dataset`; the labels are still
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
    out = {name: Windows.empty(N) for name in SPLITS}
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
    for name, (lo, hi) in zip(SPLITS, _split_bounds(K, cfg.split)):
        inside = (e - L >= lo) & (e < hi)  # the whole extent lies in [lo, hi)
        out[name] = allw.select(inside)
    return out
