"""Marker -> tip mapping: fit the stylus axis through the markers and extrapolate.

The markers sit on the stylus axis at known distances ``d_i`` from the tip, so
a marker seen at ``p_i`` (fusion frame, mm) obeys ``p_i = c + d_i u`` with tip
``c`` and unit axis ``u`` (tip -> markers).  For a guessed assignment of seen
markers to model markers the least-squares line is

    u* = sum (d_i - d_mean)(p_i - p_mean) / sum (d_i - d_mean)^2,   u = u* / |u*|,   c = p_mean - d_mean u

and the fit's RMS residual ``sqrt(mean |p_i - c - d_i u|^2)`` judges it (a
wrong assignment stretches or shrinks the spacing).  All assignments
preserving the order along the axis, both ends, and every subset of at least
two points are tried; the fit with the most markers under the residual gate
wins, then the lowest score ``rms + w (1 - u . hint) / 2``, where the hint
breaks the two-marker end ambiguity (the stylus is held tip-down).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from stereo.calibration import StylusGeometry


@dataclass(frozen=True)
class StylusFit:
    """A fitted stylus.

    Parameters
    ----------
    tip : numpy.ndarray
        Tip position, mm (frame of the input points).
    axis : numpy.ndarray
        Unit vector tip -> markers.
    used : tuple of int
        Indices of the input points used.
    model : tuple of int
        For each used point, the index of the model marker it was assigned to.
    rms_mm : float
        RMS residual of the line fit, mm.
    score : float
        ``rms_mm + hint_weight_mm (1 - axis . hint) / 2``.
    """

    tip: np.ndarray
    axis: np.ndarray
    used: tuple[int, ...]
    model: tuple[int, ...]
    rms_mm: float
    score: float

    def marker_positions(self, geom: StylusGeometry) -> np.ndarray:
        """Model positions ``c + d_i u`` of the used markers (len(used) x 3, mm)."""
        d = np.asarray(geom.marker_offsets_mm)[list(self.model)]
        return self.tip + d[:, None] * self.axis


def _line_fit(p: list, d: list) -> tuple[tuple, tuple, float]:
    """Least-squares line ``p_i = c + d_i u`` through points ``p`` (n triples, mm) at offsets ``d`` (mm).

    Returns ``(c, u, rms)``: tip and unit axis as triples, RMS residual, mm.  Plain Python
    floats: this runs for every assignment, on 2-4 points, where numpy's per-call cost
    would be most of the time.
    """
    n = len(d)
    dm = sum(d) / n
    sx = sy = sz = 0.0  # sums of p
    ux = uy = uz = 0.0  # S_dp = sum (d_i - d_mean) p_i
    sdd = 0.0
    for (x, y, z), di in zip(p, d):
        w = di - dm
        sx += x
        sy += y
        sz += z
        ux += w * x
        uy += w * y
        uz += w * z
        sdd += w * w
    ux, uy, uz = ux / sdd, uy / sdd, uz / sdd  # u* = S_dp / S_dd
    nrm = math.sqrt(ux * ux + uy * uy + uz * uz)
    if nrm > 0:
        ux, uy, uz = ux / nrm, uy / nrm, uz / nrm
    cx, cy, cz = sx / n - dm * ux, sy / n - dm * uy, sz / n - dm * uz  # c = p_mean - d_mean u
    ss = 0.0
    for (x, y, z), di in zip(p, d):
        rx, ry, rz = x - cx - di * ux, y - cy - di * uy, z - cz - di * uz
        ss += rx * rx + ry * ry + rz * rz
    return (cx, cy, cz), (ux, uy, uz), math.sqrt(ss / n)


def _order_along(p: list) -> list[int]:
    """Indices of the points ``p`` (n triples) in their order along the line they lie on.

    The direction is that of the two points farthest apart.  Points that lie within a
    few mm of a line and are spread along it (the only ones the line fit accepts) come
    out in the same order as along their principal direction, at a fraction of the
    cost of an SVD.
    """
    n = len(p)
    if n == 2:
        return [0, 1]
    best, a, b = -1.0, 0, 1
    for i in range(n):
        xi, yi, zi = p[i]
        for j in range(i + 1, n):
            xj, yj, zj = p[j]
            d2 = (xi - xj) ** 2 + (yi - yj) ** 2 + (zi - zj) ** 2
            if d2 > best:
                best, a, b = d2, i, j
    wx, wy, wz = p[b][0] - p[a][0], p[b][1] - p[a][1], p[b][2] - p[a][2]
    return sorted(range(n), key=lambda i: p[i][0] * wx + p[i][1] * wy + p[i][2] * wz)


def fit_stylus(
    points: np.ndarray,
    geom: StylusGeometry,
    max_rms_mm: float = 2.0,
    hint_weight_mm: float = 1.0,
    hint: np.ndarray | None = None,
    accept: Callable[["StylusFit"], bool] | None = None,
) -> StylusFit | None:
    """Fit the stylus to triangulated marker points.

    Parameters
    ----------
    points : numpy.ndarray
        Nx3 candidate marker positions, mm (may include outliers).
    geom : StylusGeometry
        Marker distances from the tip and the up hint.
    max_rms_mm : float
        Residual gate, mm.
    hint_weight_mm : float
        Weight of the up hint in the score, mm.
    hint : numpy.ndarray, optional
        Direction tip -> markers to prefer instead of ``geom.markers_up_hint``
        (the tracker passes the last fitted axis).
    accept : callable, optional
        ``accept(fit) -> bool``: fits it refuses are skipped (the tracker's
        time-consistency gate), so a smaller subset that passes can still win.

    Returns
    -------
    StylusFit or None
        None when fewer than two points fit the model.
    """
    pts = np.asarray(points, float).reshape(-1, 3).tolist()
    offs = [float(x) for x in geom.marker_offsets_mm]
    h = [float(x) for x in np.asarray(geom.markers_up_hint if hint is None else hint, float).ravel()]
    hn = math.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
    h = [x / hn for x in h]
    k = len(offs)
    best: StylusFit | None = None
    for size in range(min(len(pts), k), 1, -1):
        combos = [(combo, [offs[i] for i in combo]) for combo in itertools.combinations(range(k), size)]
        for subset in itertools.combinations(range(len(pts)), size):
            p = [pts[i] for i in subset]
            order = _order_along(p)
            for ordered in (order, order[::-1]):
                ps = [p[i] for i in ordered]
                for combo, d in combos:
                    c, u, rms = _line_fit(ps, d)
                    if rms > max_rms_mm:
                        continue
                    score = rms + hint_weight_mm * (1.0 - (u[0] * h[0] + u[1] * h[1] + u[2] * h[2])) / 2.0
                    if best is None or score < best.score:
                        used = tuple(subset[i] for i in ordered)
                        fit = StylusFit(np.array(c), np.array(u), used, combo, rms, score)
                        if accept is None or accept(fit):
                            best = fit
        if best is not None:
            return best  # the largest subset that fits wins
    return None
