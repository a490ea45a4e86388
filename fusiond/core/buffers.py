"""Small preallocated buffers of one stylus: a rolling window of rows, the newest few fixes.

:class:`Ring` keeps the last ``size`` rows contiguous without copying (the cells' input
windows); :class:`RecentFixes` the newest valid fixes of one kind sorted by sample time, with
linear interpolation and a least-squares polynomial through the recent ones (initialisation,
Gamma, the fixes' own noise).
"""

from __future__ import annotations

import bisect

import numpy as np

__all__ = ["Ring", "RecentFixes", "FIX_KEEP"]

FIX_KEEP = 12  # recent valid fixes kept per kind (for Gamma and initialisation)


class Ring:
    """Rolling window of the last ``size`` rows, contiguous without copying.

    Each row is written twice (at ``i`` and ``i + size``) so that the window,
    oldest row first, is always the contiguous slice ``buf[pos:pos + size]``.
    """

    __slots__ = ("size", "buf", "pos", "count")

    def __init__(self, size: int, width: int) -> None:
        self.size = size
        self.buf = np.zeros((2 * size, width), dtype=np.float32)
        self.pos = 0
        self.count = 0

    def push(self, row) -> None:
        p = self.pos
        self.buf[p] = row
        self.buf[p + self.size] = row
        self.pos = p + 1 if p + 1 < self.size else 0
        self.count += 1

    def fill(self, rows: np.ndarray) -> None:
        """Replace the content by the last ``size`` of ``rows`` (oldest first)."""
        rows = rows[-self.size :]
        k = rows.shape[0]
        self.buf[self.size - k : self.size] = rows
        self.buf[2 * self.size - k :] = rows
        self.pos = 0
        self.count = k

    def window(self) -> np.ndarray:
        return self.buf[self.pos : self.pos + self.size]

    def last(self) -> np.ndarray:
        return self.buf[self.pos + self.size - 1]


class RecentFixes:
    """The newest few valid fixes of one kind, sorted by sample time."""

    __slots__ = ("t", "v")

    def __init__(self) -> None:
        self.t: list[int] = []
        self.v: list[np.ndarray] = []

    def add(self, t: int, v: np.ndarray) -> None:
        i = bisect.bisect_right(self.t, t)
        self.t.insert(i, t)
        self.v.insert(i, v)
        if len(self.t) > FIX_KEEP:
            del self.t[0], self.v[0]

    def smooth_at(self, ts, span_us: float, deg: int = 2, resid: np.ndarray | None = None) -> np.ndarray | None:
        """Least-squares polynomial (degree ``deg``) through the fixes of the last ``span_us``, at ``ts`` [K, 3].

        None when fewer than ``deg + 2`` fixes lie in the span (fall back to :meth:`at`).  With ``resid``
        ([3], written in place), also the residual variance of the fit per axis (NaN without spare points).
        """
        t = self.t
        if len(t) < deg + 2:
            return None
        t_new = t[-1]
        i = bisect.bisect_left(t, t_new - span_us)
        if len(t) - i < deg + 2:
            return None
        x = (np.asarray(t[i:], dtype=np.float64) - t_new) * 1e-6  # s, newest fix at 0
        y = np.stack(self.v[i:])
        X = np.vander(x, deg + 1)
        coef = np.linalg.solve(X.T @ X, X.T @ y)  # normal equations of min sum |p(x_i) - y_i|^2, [deg+1, 3]
        xs = (np.asarray(ts, dtype=np.float64) - t_new) * 1e-6
        if resid is not None:
            fit = X @ coef
            dof = len(x) - deg - 1
            if dof > 0:
                resid[:] = ((y - fit) ** 2).sum(axis=0) / dof  # unbiased residual variance per axis
            else:
                resid[:] = np.nan
        return np.vander(xs, deg + 1) @ coef

    def newest_t(self) -> int | None:
        return self.t[-1] if self.t else None

    def at(self, t: float) -> np.ndarray:
        """Linear interpolation between fixes; linear extrapolation beyond the two end fixes."""
        ts, vs = self.t, self.v
        if len(ts) == 1:
            return vs[0].copy()
        i = bisect.bisect_right(ts, t)
        i = min(max(i, 1), len(ts) - 1)
        t0, t1 = ts[i - 1], ts[i]
        if t1 == t0:
            return vs[i].copy()
        alpha = (t - t0) / (t1 - t0)
        return vs[i - 1] + alpha * (vs[i] - vs[i - 1])  # v(t) = v0 + (t - t0)/(t1 - t0) (v1 - v0)


