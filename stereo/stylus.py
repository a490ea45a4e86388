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


def _line_fit(p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    # sums instead of .mean() and np.linalg.norm: this runs for every assignment, on 2-4 points
    n = len(d)
    dm = float(d.sum()) / n
    pm = p.sum(0) / n
    dd = d - dm
    us = dd @ (p - pm) / float(dd @ dd)  # u* = S_dp / S_dd
    nrm = math.sqrt(float(us @ us))
    u = us / nrm if nrm > 0 else us
    c = pm - dm * u  # c = p_mean - d_mean u
    r = p - c - d[:, None] * u
    return c, u, math.sqrt(float((r * r).sum()) / n)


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
    pts = np.asarray(points, float).reshape(-1, 3)
    offs = np.asarray(geom.marker_offsets_mm, float)
    hint = np.asarray(geom.markers_up_hint if hint is None else hint, float)
    hint = hint / np.linalg.norm(hint)
    k = len(offs)
    best: StylusFit | None = None
    for size in range(min(len(pts), k), 1, -1):
        for subset in itertools.combinations(range(len(pts)), size):
            p = pts[list(subset)]
            centred = p - p.sum(0) / len(p)
            w = np.linalg.svd(centred, full_matrices=False)[2][0]  # principal direction
            order = np.argsort(centred @ w)
            for ordered in (order, order[::-1]):
                ps = p[ordered]
                for combo in itertools.combinations(range(k), size):
                    c, u, rms = _line_fit(ps, offs[list(combo)])
                    if rms > max_rms_mm:
                        continue
                    score = rms + hint_weight_mm * (1.0 - float(u @ hint)) / 2.0
                    if best is None or score < best.score:
                        used = tuple(subset[i] for i in ordered)
                        fit = StylusFit(c, u, used, combo, rms, score)
                        if accept is None or accept(fit):
                            best = fit
        if best is not None:
            return best  # the largest subset that fits wins
    return None
