"""Online estimate of the DMP's lag behind the raw gyroscope (one stylus).

The DMP quaternion stamped ``t`` shows the orientation 5-20 ms earlier, a lag that differs
per device and that no message states.  :class:`DmpLagEstimator` finds it by matching
body-frame rotations between DMP fixes with the integrated gyro over candidate lags (the
math is in its docstring).  Used by the tracker (placing every DMP fix at its motion's
instant) and by training (moving the DMP labels the same way, :mod:`fusiond.learn.lag`).
"""

from __future__ import annotations

import bisect
import math
import os

import numpy as np

try:  # the comparison step compiled (fusiond/core/_dmplag.c), bit-identical; optional like the other kernels
    from fusiond.core._dmplag import compare as _compare_c
except ImportError:  # not built: the numpy below
    _compare_c = None
if os.environ.get("FUSIOND_PURE_PYTHON"):
    _compare_c = None

__all__ = ["DmpLagEstimator"]


class DmpLagEstimator:
    """Online estimate of the DMP's time lag behind the raw gyroscope, by matching rotations.

    The DMP quaternion stamped ``t`` describes the orientation some 5-20 ms
    earlier (its filtering and FIFO wait), a lag that differs per device and
    that nothing in one session's messages states.  The raw gyroscope is
    integrated per IMU tick, ``G(t) = sum g dt`` (rad, body frame); for every
    ``baseline``-th DMP fix the body-frame rotation since the fix ``baseline``
    fixes before, ``r = rotvec(q_0^-1 q_1)``, is compared with the gyro
    rotation over the same interval moved back by each candidate lag ``L``,

        S(L) <- forget * S(L) + |r - (G(t_1 - L) - G(t_0 - L))|^2

    and the lag is the minimiser of ``S`` (parabolic refinement between the
    1 ms candidates); the interval compared ends two DMP fixes back, so
    the gyro is known past it for every candidate.  The mounting misalignment of the two chips rotates ``r``
    by at most a few degrees and a gyro bias adds the same offset to every
    candidate, so neither moves the minimum.  The lag is relative to the raw
    gyro samples (which themselves lag the motion by their low-pass filter).

    Parameters
    ----------
    lo_us, hi_us, step_us : int
        Candidate lags, us.
    baseline : int
        DMP fixes per compared interval.
    keep : int
        Gyro integral samples kept (ticks).
    forget : float
        Exponential forgetting of ``S`` per compared interval.
    min_updates : int
        Intervals before the estimate is used (``lag_us`` is ``prior_us`` until then).
    prior_us : float
        Lag used before the estimate is ready, us.
    """

    __slots__ = ("cands", "S", "updates", "t", "G", "pos", "size", "count", "gx", "gy", "gz", "t_prev",
                 "g_prev", "fixes", "baseline", "forget", "min_updates", "lag_us", "_since")

    def __init__(self, lo_us: int = -5000, hi_us: int = 30000, step_us: int = 1000, baseline: int = 5,
                 keep: int = 128, forget: float = 0.998, min_updates: int = 40, prior_us: float = 0.0) -> None:
        self.cands = np.arange(lo_us, hi_us + 1, step_us, dtype=np.float64)
        self.S = np.zeros(self.cands.size)  # updated in place (the compiled step writes it through its buffer)
        self.updates = 0
        self.size = keep
        # two copies of a ring (written at p and p + keep, so the newest ``keep`` are one slice), plain
        # lists: a numpy item write costs several times a list's, and gyro() writes eight per tick
        self.t = [0.0] * (2 * keep)
        self.G = ([0.0] * (2 * keep), [0.0] * (2 * keep), [0.0] * (2 * keep))
        self.pos = 0
        self.count = 0
        self.gx = self.gy = self.gz = 0.0
        self.t_prev: int | None = None
        self.g_prev = (0.0, 0.0, 0.0)
        self.fixes: list = []
        self.baseline = baseline
        self.forget = forget
        self.min_updates = min_updates
        self.lag_us = float(prior_us)
        self._since = 0

    @property
    def ready(self) -> bool:
        """True once ``min_updates`` intervals were compared."""
        return self.updates >= self.min_updates

    def restart(self) -> None:
        """The streams broke off (an IMU gap, a controller restart): forget the gyro history and the fixes.

        The estimate and its sums ``S`` are kept (the device's lag did not change); comparisons
        start again once ``keep`` new gyro ticks and ``baseline + 3`` new fixes are in, so no
        interval spans the break (its gyro integral would be the two end samples' mean times the
        whole gap, and one such comparison outweighs hundreds of good ones in ``S``).
        """
        self.pos = 0
        self.count = 0
        self.t_prev = None
        self.fixes = []
        self._since = 0

    def gyro(self, t_us: int, g) -> None:
        """One IMU tick: integrate the gyro (trapezoid), rad, and store ``G(t)``."""
        if self.t_prev is not None:
            dt = (t_us - self.t_prev) * 1e-6
            if dt <= 0:
                return
            gp = self.g_prev
            h = 0.5 * dt
            self.gx += h * (gp[0] + g[0])  # G += (g_prev + g) dt / 2
            self.gy += h * (gp[1] + g[1])
            self.gz += h * (gp[2] + g[2])
        self.t_prev = t_us
        self.g_prev = (g[0], g[1], g[2])
        p, k = self.pos, self.size
        t, (G0, G1, G2) = self.t, self.G
        t[p] = t[p + k] = float(t_us)
        G0[p] = G0[p + k] = self.gx
        G1[p] = G1[p + k] = self.gy
        G2[p] = G2[p + k] = self.gz
        self.pos = p + 1 if p + 1 < k else 0
        self.count += 1

    def dmp(self, t_us: int, q) -> None:
        """One DMP fix (sample instant ``t_us`` on the daemon clock, ``q`` wxyz); may update ``lag_us``."""
        fx = self.fixes
        if fx and t_us <= fx[-1][0]:
            return  # out of order: ignored
        fx.append((t_us, q))
        if len(fx) > self.baseline + 3:
            del fx[0]
        self._since += 1
        # once settled (500 intervals, ~25 s), compare every 4th interval only: a quarter of the cost
        every = self.baseline if self.updates < 500 else 4 * self.baseline
        if len(fx) <= self.baseline + 2 or self._since < every or self.count < self.size:
            return
        self._since = 0
        # the interval ends two fixes back: the gyro has then been seen up past t1 - lo_us
        (t0, q0), (t1, q1) = fx[0], fx[-3]
        w0, x0, y0, z0 = q0
        w1, x1, y1, z1 = q1
        # q_rel = conj(q0) q1
        w = w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1
        x = w0 * x1 - x0 * w1 - y0 * z1 + z0 * y1
        y = w0 * y1 + x0 * z1 - y0 * w1 - z0 * x1
        z = w0 * z1 - x0 * y1 + y0 * x1 - z0 * w1
        if w < 0:
            w, x, y, z = -w, -x, -y, -z
        sn = math.sqrt(x * x + y * y + z * z)
        f = 2.0 * math.atan2(sn, w) / sn if sn > 1e-12 else 2.0  # rotvec = 2 atan2(|v|, w) v / |v|
        if _compare_c is not None:
            lag = _compare_c(self.t, self.G[0], self.G[1], self.G[2], self.pos, self.size, t0, t1, f * x, f * y,
                             f * z, self.cands, self.S, self.forget)
            if lag is None:
                return  # the gyro history does not cover the interval
            self.updates += 1
            if self.updates >= self.min_updates:
                self.lag_us = lag
            return
        self._compare(t0, t1, np.array((f * x, f * y, f * z)))

    def _compare(self, t0: int, t1: int, r) -> None:
        """The comparison over ``[t0, t1]`` (us) with the DMP's rotation ``r`` (rad): numpy, the reference.

        ``_dmplag.compare`` computes the same bits when built.
        """
        a, b = t0 - self.cands, t1 - self.cands
        p, k, t = self.pos, self.size, self.t
        if a[-1] < t[p] or b[0] > t[p + k - 1]:
            return  # the gyro history does not cover the interval
        # only the samples around the queried instants (~20 of the 128): np.interp takes the same two
        # neighbours of each query, so the same values, for half the cost of converting the whole ring
        i0 = bisect.bisect_right(t, float(a[-1]), p, p + k) - 1
        i1 = bisect.bisect_left(t, float(b[0]), p, p + k) + 1
        tw = np.array(t[i0:i1])
        d = np.empty((3, self.cands.size))
        for c in range(3):
            gw = np.array(self.G[c][i0:i1])
            d[c] = np.interp(b, tw, gw) - np.interp(a, tw, gw)  # G(t1 - L) - G(t0 - L)
        self.S[:] = self.forget * self.S + ((r[:, None] - d) ** 2).sum(axis=0)  # in place, as the compiled step
        self.updates += 1
        if self.updates >= self.min_updates:
            j = int(np.argmin(self.S))
            lag = self.cands[j]
            if 0 < j < self.cands.size - 1:
                s0, s1, s2 = self.S[j - 1], self.S[j], self.S[j + 1]
                den = s0 - 2.0 * s1 + s2
                if den > 0:
                    lag += 0.5 * (s0 - s2) / den * (self.cands[1] - self.cands[0])  # parabola vertex
            self.lag_us = float(lag)
