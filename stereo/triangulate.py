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
    """Symmetric epipolar distance matrix (len(x1) x len(x2)), px."""
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    h2 = np.hstack([x2, np.ones((len(x2), 1))])
    l2 = h1 @ F.T  # l2_i = F x1_i (lines in the right image)
    l1 = h2 @ F  # l1_j = F^T x2_j (lines in the left image)
    alg = h2 @ F @ h1.T  # alg[j, i] = x2_j^T F x1_i
    d2 = np.abs(alg.T) / np.linalg.norm(l2[:, :2], axis=1, keepdims=True)
    d1 = np.abs(alg.T) / np.linalg.norm(l1[:, :2], axis=1)[None, :]
    return 0.5 * (d1 + d2)


def triangulate(calib: StereoCalibration, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Triangulate undistorted pixel pairs (Nx2 each) to rig-frame points (Nx3, mm), linear DLT."""
    if len(x1) == 0:
        return np.zeros((0, 3))
    P1, P2 = calib._projection
    X = cv2.triangulatePoints(P1, P2, np.asarray(x1, float).T, np.asarray(x2, float).T)
    return (X[:3] / X[3]).T  # homogeneous -> Euclidean


def project(calib: StereoCalibration, X_rig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project rig-frame points (Nx3, mm) into both images with distortion (Nx2 px each)."""
    X = np.asarray(X_rig, np.float64).reshape(-1, 3)
    ul, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), calib.left.K, calib.left.dist)
    ur, _ = cv2.projectPoints(X, calib.rvec, calib.T.astype(np.float64), calib.right.K, calib.right.dist)
    return ul.reshape(-1, 2), ur.reshape(-1, 2)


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
    pairs = [(int(i), int(j)) for i, j, k in zip(ii, jj, ok) if k]
    return Candidates(pairs, X[ok], D[ii, jj][ok])


def matchings(cands: Candidates, limit: int) -> list[list[int]]:
    """Maximal one-to-one matchings among the candidate pairs (indices into ``cands.pairs``).

    Depth-first over left blobs; a matching is kept when no further candidate
    pair could be added to it.  At most ``limit`` are returned, largest first.
    """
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
