"""Stereo correspondence by the epipolar constraint, and triangulation.

Detected centroids are first undistorted to ideal pixel coordinates (``P = K``),
where a left point ``x1`` and its right match ``x2`` satisfy ``x2^T F x1 = 0``.
A pair is a candidate when the symmetric epipolar distance

    d(x1, x2) = ( |l2 . x2| / ||l2[:2]|| + |l1 . x1| / ||l1[:2]|| ) / 2,   l2 = F x1,  l1 = F^T x2

is below a gate (px) and the triangulated depth lies in the working range.
Markers on one stylus can share an epipolar line (stylus parallel to the
baseline), so this module returns *all* candidate matchings and lets the
stylus model pick the one it can explain (:mod:`stereo.pipeline`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from stereo.calibration import CameraModel, StereoCalibration


@dataclass(frozen=True)
class TriangulationConfig:
    """Gates for stereo matching.

    Parameters
    ----------
    max_epipolar_px : float
        Largest accepted symmetric epipolar distance, px.
    min_depth_mm, max_depth_mm : float
        Accepted depth (z in the left camera), mm.
    max_matchings : int
        Cap on enumerated candidate matchings per frame (clutter guard).
    """

    max_epipolar_px: float = 2.0
    min_depth_mm: float = 50.0
    max_depth_mm: float = 5000.0
    max_matchings: int = 512


def undistort_px(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Distorted pixel coordinates (Nx2) -> ideal pinhole pixel coordinates (Nx2)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    if uv.shape[0] == 0:
        return np.zeros((0, 2))
    return cv2.undistortPoints(uv, cam.K, cam.dist, P=cam.K).reshape(-1, 2)


def epipolar_distances(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance matrix (len(x1) x len(x2)), px.

    Plain Python floats: a frame has a few blobs a side, for which numpy's per-call cost
    would be most of the time.
    """
    (f00, f01, f02), (f10, f11, f12), (f20, f21, f22) = np.asarray(F, np.float64).tolist()
    l2 = [(f00 * u + f01 * v + f02, f10 * u + f11 * v + f12, f20 * u + f21 * v + f22)
          for u, v in np.asarray(x1, np.float64).reshape(-1, 2).tolist()]  # l2_i = F x1_i (right image)
    x2l = np.asarray(x2, np.float64).reshape(-1, 2).tolist()
    inv1 = []  # 1 / ||l1_j[:2]||, l1_j = F^T x2_j (left image)
    for u, v in x2l:
        a, b = f00 * u + f10 * v + f20, f01 * u + f11 * v + f21
        n = math.sqrt(a * a + b * b)
        inv1.append(1.0 / n if n > 0.0 else math.inf)  # a line through no point: never a candidate
    D = []
    for a, b, c in l2:
        n = math.sqrt(a * a + b * b)
        inv2 = 1.0 / n if n > 0.0 else math.inf
        D.append([0.5 * abs(a * u + b * v + c) * (inv2 + i1) for (u, v), i1 in zip(x2l, inv1)])  # |x2^T F x1|
    return np.array(D, np.float64).reshape(len(l2), len(x2l))


def triangulate(calib: StereoCalibration, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Triangulate undistorted pixel pairs (Nx2 each) to rig-frame points (Nx3, mm), linear DLT."""
    if len(x1) == 0:
        return np.zeros((0, 3))
    P1, P2 = calib._projection
    X = cv2.triangulatePoints(P1, P2, np.asarray(x1, float).T, np.asarray(x2, float).T)
    return (X[:3] / X[3]).T  # homogeneous -> Euclidean


def project(calib: StereoCalibration, X_rig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project rig-frame points (Nx3, mm) into both images with distortion (Nx2 px each).

    The same model as ``cv2.projectPoints`` (which also ignores the skew ``K[0, 1]``): in
    each camera ``x = X / Z``, ``y = Y / Z`` (Z = 0 taken as 1), ``r^2 = x^2 + y^2``,

        x' = x g + 2 p1 x y + p2 (r^2 + 2 x^2),   y' = y g + p1 (r^2 + 2 y^2) + 2 p2 x y,
        g = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6),

    and ``u = fx x' + cx``, ``v = fy y' + cy``.  It is computed for both cameras in one
    pass of numpy (OpenCV's call also builds the Jacobians, and costs several times
    more for the few points of a frame); cameras with 12 or 14 coefficients go to OpenCV.
    """
    X = np.asarray(X_rig, np.float64).reshape(-1, 3)
    lens = calib._lens
    if lens is None:
        ul, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), calib.left.K, calib.left.dist)
        ur, _ = cv2.projectPoints(X, calib.rvec, calib.T.astype(np.float64), calib.right.K, calib.right.dist)
        return ul.reshape(-1, 2), ur.reshape(-1, 2)
    (left, right), (R, T) = lens
    pts = X.tolist()
    pts_r = [  # X_r = R X_l + T
        (R[0][0] * a + R[0][1] * b + R[0][2] * c + T[0], R[1][0] * a + R[1][1] * b + R[1][2] * c + T[1],
         R[2][0] * a + R[2][1] * b + R[2][2] * c + T[2])
        for a, b, c in pts
    ]
    return _distort(pts, left), _distort(pts_r, right)


def _distort(pts: list, lens: tuple) -> np.ndarray:
    """Camera-frame points (N triples, mm) -> distorted px (Nx2), the model of :func:`project`.

    Plain Python floats: a frame has a handful of points, for which this is cheaper
    than either numpy's or OpenCV's per-call cost.
    """
    fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 = lens
    rational = bool(k4 or k5 or k6)
    out = []
    for X0, X1, X2 in pts:
        if X2 == 0.0:
            X2 = 1.0
        x, y = X0 / X2, X1 / X2
        r2 = x * x + y * y
        g = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        if rational:
            g /= 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        xy2 = 2.0 * x * y
        xd = x * g + p1 * xy2 + p2 * (r2 + 2.0 * x * x)
        yd = y * g + p1 * (r2 + 2.0 * y * y) + p2 * xy2
        out.append((fx * xd + cx, fy * yd + cy))
    return np.array(out, np.float64).reshape(-1, 2)


@dataclass(frozen=True)
class Candidates:
    """Gated left/right pairs of one frame.

    ``pairs[k] = (i, j)`` pairs left blob ``i`` with right blob ``j``; its
    triangulated rig point is ``points[k]`` (mm) and its epipolar distance
    ``dist_px[k]``.
    """

    pairs: list[tuple[int, int]]
    points: np.ndarray
    dist_px: np.ndarray


def candidate_pairs(
    calib: StereoCalibration, uv_left: np.ndarray, uv_right: np.ndarray, cfg: TriangulationConfig,
    F: np.ndarray | None = None,
) -> Candidates:
    """All left/right pairs passing the epipolar gate and the depth range (``F``: the cached fundamental matrix)."""
    x1, x2 = undistort_px(calib.left, uv_left), undistort_px(calib.right, uv_right)
    if len(x1) == 0 or len(x2) == 0:
        return Candidates([], np.zeros((0, 3)), np.zeros(0))
    D = epipolar_distances(calib.fundamental() if F is None else F, x1, x2)
    ii, jj = np.nonzero(D <= cfg.max_epipolar_px)
    if len(ii) == 0:
        return Candidates([], np.zeros((0, 3)), np.zeros(0))
    X = triangulate(calib, x1[ii], x2[jj])
    z_right = X @ calib.R[2] + calib.T[2]  # depth in the right camera
    ok = (X[:, 2] >= cfg.min_depth_mm) & (X[:, 2] <= cfg.max_depth_mm) & (z_right > 0)
    if ok.all():
        return Candidates(list(zip(ii.tolist(), jj.tolist())), X, D[ii, jj])
    pairs = [(i, j) for i, j, k in zip(ii.tolist(), jj.tolist(), ok.tolist()) if k]
    return Candidates(pairs, X[ok], D[ii, jj][ok])


def matchings(cands: Candidates, limit: int) -> list[list[int]]:
    """Maximal one-to-one matchings among the candidate pairs (indices into ``cands.pairs``).

    Depth-first over left blobs; a matching is kept when no further candidate
    pair could be added to it.  At most ``limit`` are returned, largest first.
    """
    lefts_seen = {i for i, _ in cands.pairs}
    if len(lefts_seen) == len(cands.pairs) == len({j for _, j in cands.pairs}):
        return [list(range(len(cands.pairs)))] if cands.pairs and limit > 0 else []  # one-to-one already
    by_left: dict[int, list[int]] = {}
    for k, (i, _) in enumerate(cands.pairs):
        by_left.setdefault(i, []).append(k)
    lefts = sorted(by_left)
    out: list[list[int]] = []

    def rec(pos: int, used_r: set, chosen: list[int]) -> None:
        if len(out) >= limit:
            return
        if pos == len(lefts):
            # maximal: no skipped left blob has a free right partner
            chosen_left = {cands.pairs[k][0] for k in chosen}
            for i in lefts:
                if i not in chosen_left and any(cands.pairs[k][1] not in used_r for k in by_left[i]):
                    return
            if chosen:
                out.append(list(chosen))
            return
        for k in by_left[lefts[pos]]:
            j = cands.pairs[k][1]
            if j not in used_r:
                used_r.add(j)
                chosen.append(k)
                rec(pos + 1, used_r, chosen)
                chosen.pop()
                used_r.discard(j)
        rec(pos + 1, used_r, chosen)

    rec(0, set(), [])
    out.sort(key=len, reverse=True)
    return out
