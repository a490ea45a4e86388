"""The offline clock fit: the lower-envelope estimator over a whole recording.

:func:`fit_clock` maps one sender stream of a recording onto the daemon clock with
the estimator of :mod:`fusiond.core.clock` (its module docstring has the model and
the envelope): the series is split into segments at the sender clock jumps the
online detector (:class:`~fusiond.core.clock.ClockAligner`) finds, and each segment
gets one hull line per ``chunk_s`` of sender time, joined into a piecewise-linear
map (slow drift changes are followed).  The result is a :class:`ClockFit`.

Used by the learning code to place recorded samples on the daemon clock.  All times
are integer microseconds; the module is pure (reads no clock).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusiond.core.clock import ClockAligner, ClockConfig, envelope_line

__all__ = ["ClockFit", "fit_clock"]


@dataclass(frozen=True)
class _Segment:
    start: int  # first index (in the fitted series) of the segment
    sender_lo: int  # smallest sender instant in the segment, us
    sender_hi: int  # largest sender instant in the segment, us
    knot_t: np.ndarray  # knot sender instants relative to sender_lo, us (float64, ascending)
    knot_d: np.ndarray  # envelope value (daemon - sender) at the knots, us
    slope_lo: float  # slope used before the first knot
    slope_hi: float  # slope used after the last knot

    def offset(self, sender_us: np.ndarray) -> np.ndarray:
        t = (sender_us - self.sender_lo).astype(np.float64)
        kt, kd = self.knot_t, self.knot_d
        out = np.interp(t, kt, kd)  # piecewise-linear envelope between knots
        lo = t < kt[0]
        hi = t > kt[-1]
        out[lo] = kd[0] + self.slope_lo * (t[lo] - kt[0])
        out[hi] = kd[-1] + self.slope_hi * (t[hi] - kt[-1])
        return out


@dataclass(frozen=True)
class ClockFit:
    """Offline clock map of one sender stream (result of :func:`fit_clock`).

    Attributes
    ----------
    segments : tuple
        One piecewise-linear envelope per stretch between detected clock jumps.
    """

    segments: tuple[_Segment, ...]

    @property
    def resets(self) -> int:
        """Number of sender clock jumps found in the series."""
        return len(self.segments) - 1

    @property
    def offset_us(self) -> int:
        """``daemon - sender`` offset at the start of the first segment, us."""
        seg = self.segments[0]
        return int(round(float(seg.offset(np.array([seg.sender_lo], dtype=np.int64))[0])))

    @property
    def drift_ppm(self) -> float:
        """Mean rate error of the sender clock over the first segment, ppm (positive: the sender runs fast)."""
        seg = self.segments[0]
        if len(seg.knot_t) >= 2 and seg.knot_t[-1] > seg.knot_t[0]:
            slope = float((seg.knot_d[-1] - seg.knot_d[0]) / (seg.knot_t[-1] - seg.knot_t[0]))
        else:
            slope = seg.slope_lo
        return -slope / (1.0 + slope) * 1e6  # drift = 1 / (1 + slope) - 1

    def segment_index(self, index: np.ndarray) -> np.ndarray:
        """Segment of each position of the fitted series (positions in the order given to :func:`fit_clock`)."""
        starts = np.array([s.start for s in self.segments], dtype=np.int64)
        return np.searchsorted(starts, np.asarray(index, dtype=np.int64), side="right") - 1

    def to_local(self, sender_us: np.ndarray, index: np.ndarray | None = None) -> np.ndarray:
        """Map sender-clock instants to the daemon clock.

        Parameters
        ----------
        sender_us : array of int
            Sender instants, us (e.g. the stream's ``ts``).
        index : array of int, optional
            Position of each value in the series given to :func:`fit_clock`,
            which picks its segment unambiguously when the clock jumped.
            Without it, each value uses the last segment whose sender range
            contains it (else the nearest one).

        Returns
        -------
        numpy.ndarray of int64
            Daemon-clock instants, us.
        """
        x = np.asarray(sender_us, dtype=np.int64)
        out = np.empty(x.shape, dtype=np.int64)
        if len(self.segments) == 1:
            seg_of = np.zeros(x.shape, dtype=np.int64)
        elif index is not None:
            seg_of = self.segment_index(index)
        else:
            seg_of = np.full(x.shape, -1, dtype=np.int64)
            dist = np.full(x.shape, np.inf)
            for k, seg in enumerate(self.segments):
                gap = np.maximum(seg.sender_lo - x, x - seg.sender_hi).astype(np.float64)
                gap = np.maximum(gap, 0.0)
                better = gap <= dist  # ties (both contain x) go to the later segment
                seg_of[better] = k
                dist[better] = gap[better]
        for k, seg in enumerate(self.segments):
            sel = seg_of == k
            if np.any(sel):
                out[sel] = x[sel] + np.rint(seg.offset(x[sel])).astype(np.int64)
        return out


def _bin_minima(t: np.ndarray, d: np.ndarray, bin_us: int) -> tuple[np.ndarray, np.ndarray]:
    """Per bin of ``bin_us`` sender time, the point with the smallest d (sorted by time)."""
    b = t // bin_us
    order = np.lexsort((d, b))
    first = np.ones(order.size, dtype=bool)
    first[1:] = b[order][1:] != b[order][:-1]
    sel = order[first]
    sel = sel[np.argsort(t[sel], kind="stable")]
    return t[sel], d[sel]


def fit_clock(
    sender_us: np.ndarray,
    arrival_us: np.ndarray,
    config: ClockConfig = ClockConfig(),
    chunk_s: float = 30.0,
    bin_s: float = 0.5,
) -> ClockFit:
    """Fit the lower envelope of ``arrival - sender`` over a whole recording.

    Parameters
    ----------
    sender_us : array of int
        ``tx`` (or ``ts`` where there is no ``tx``) of each datagram of one
        sender stream, in arrival order, us.
    arrival_us : array of int
        Arrival of each datagram on the daemon clock, us.
    config : ClockConfig
        Jump detection parameters (the online detector is run over the series
        to split it into segments between sender clock jumps).
    chunk_s : float
        Sender-time length of the pieces of the piecewise-linear map, s.
    bin_s : float
        Bin width for the envelope minima, s.

    Returns
    -------
    ClockFit

    Raises
    ------
    ValueError
        On empty or mismatched inputs.
    """
    s = np.asarray(sender_us, dtype=np.int64).ravel()
    a = np.asarray(arrival_us, dtype=np.int64).ravel()
    if s.size == 0 or s.size != a.size:
        raise ValueError(f"fit_clock needs two equal-length non-empty series (got {s.size} and {a.size})")
    if not chunk_s > 0 or not bin_s > 0:
        raise ValueError("fit_clock: chunk_s and bin_s must be > 0")
    bin_us = max(1, int(round(bin_s * 1e6)))
    chunk_us = chunk_s * 1e6
    max_slope = config.max_drift_ppm * 1e-6
    min_span = config.drift_span_s * 1e6

    # segments between sender clock jumps, found by the online detector
    det = ClockAligner(config)
    starts = [0]
    restarts = 0
    for i in range(s.size):
        det.update(int(s[i]), int(a[i]))
        if det._restarts != restarts:
            restarts = det._restarts
            starts.append(det._last_restart_at)
    starts = sorted(set(starts))
    bounds = starts + [s.size]

    segments = []
    prior = 0.0
    for k in range(len(starts)):
        i0, i1 = bounds[k], bounds[k + 1]
        if i1 <= i0:
            continue
        ss = s[i0:i1]
        lo = int(ss.min())
        t = ss - lo
        d = a[i0:i1] - ss
        bt, bd = _bin_minima(t, d, bin_us)
        bt_l = bt.astype(np.float64).tolist()
        bd_l = bd.astype(np.float64).tolist()
        t_g, d_g, slope = envelope_line(bt_l, bd_l, prior, max_slope, min_span)
        prior = slope
        span = float(bt[-1] - bt[0])
        n_chunks = int(span // chunk_us)
        if n_chunks >= 2:
            edges = np.linspace(float(bt[0]), float(bt[-1]) + 1.0, n_chunks + 1)
            kt, kd = [], []
            for c in range(n_chunks):
                m = (bt >= edges[c]) & (bt < edges[c + 1])
                if np.count_nonzero(m) < 2:
                    continue
                tc, dc, _ = envelope_line(
                    bt[m].astype(np.float64).tolist(), bd[m].astype(np.float64).tolist(), slope, max_slope, min_span
                )
                kt.append(tc)
                kd.append(dc)
            knot_t, knot_d = np.array(kt), np.array(kd)
            if knot_t.size >= 2:
                s_lo = (knot_d[1] - knot_d[0]) / (knot_t[1] - knot_t[0])
                s_hi = (knot_d[-1] - knot_d[-2]) / (knot_t[-1] - knot_t[-2])
            else:
                s_lo = s_hi = slope
        else:
            knot_t, knot_d = np.array([t_g]), np.array([d_g])
            s_lo = s_hi = slope
        segments.append(_Segment(i0, lo, int(ss.max()), knot_t, knot_d, float(s_lo), float(s_hi)))
    return ClockFit(tuple(segments))
