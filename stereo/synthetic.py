"""Synthetic stereo images with a pinhole model, for tests, benchmarks and dry runs.

Scenes are rendered at ``SS`` times the target resolution and area-averaged
down, which anti-aliases edges the way a real sensor integrates light.  A
super-sampled pixel ``x_s`` covers image coordinate ``x = (x_s + 0.5) / SS - 0.5``,
so image -> super-sampled coordinates is ``x_s = SS x + (SS - 1) / 2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from stereo.calibration import CameraModel, StereoCalibration

SS = 4  # super-sampling factor


@dataclass(frozen=True)
class SyntheticRig:
    """A stereo rig with known geometry.

    Parameters
    ----------
    width, height : int
        Image size, px.
    f_px : float
        Focal length, px (554 px is 60 deg horizontal at 640 px).
    baseline_mm : float
        Distance between the optical centres, mm (right camera at +x).
    toe_in_deg : float
        Each camera turned this much towards the other (about y), deg.
    dist : tuple of float
        Distortion ``(k1, k2, p1, p2, k3)`` of both cameras.
    """

    width: int = 640
    height: int = 480
    f_px: float = 554.0
    baseline_mm: float = 150.0
    toe_in_deg: float = 5.0
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def K(self) -> np.ndarray:
        return np.array([[self.f_px, 0.0, (self.width - 1) / 2], [0.0, self.f_px, (self.height - 1) / 2], [0, 0, 1.0]])

    def calibration(self) -> StereoCalibration:
        """The exact calibration of this rig (left camera = rig frame)."""
        # world(rig) -> cam: the left camera turns by +toe about y, the right by -toe
        Rl = Rotation.from_euler("y", self.toe_in_deg, degrees=True).as_matrix()
        Rr = Rotation.from_euler("y", -self.toe_in_deg, degrees=True).as_matrix()
        c_right = np.array([self.baseline_mm, 0.0, 0.0])  # right centre in the unrotated left frame
        # X_l = Rl X_w ; X_r = Rr (X_w - c) => X_r = Rr Rl^T X_l - Rr c
        R = Rr @ Rl.T
        T = -Rr @ c_right
        cam = CameraModel(self.K(), np.array(self.dist, float))
        return StereoCalibration((self.width, self.height), cam, cam, R, T)


def _super_matrix() -> np.ndarray:
    o = (SS - 1) / 2.0
    return np.array([[SS, 0.0, o], [0.0, SS, o], [0.0, 0.0, 1.0]])  # x_s = SS x + (SS-1)/2


def cluttered_background(width: int, height: int, rng: np.random.Generator, n_shapes: int = 40) -> np.ndarray:
    """Super-sampled BGR clutter: grey gradient, non-red shapes, desaturated pinks and oranges."""
    W, H = width * SS, height * SS
    y, x = np.mgrid[0:H, 0:W]
    base = (60 + 60 * x / W + 30 * y / H).astype(np.uint8)
    img = np.dstack([base, base, base]).copy()
    for _ in range(n_shapes):
        kind = rng.integers(0, 3)
        hue = int(rng.choice([rng.integers(20, 160), rng.integers(0, 180)]))  # mostly non-red hues
        sat = int(rng.integers(20, 255)) if 20 <= hue <= 160 else int(rng.integers(10, 80))  # reds stay pale
        val = int(rng.integers(60, 255))
        color = cv2.cvtColor(np.uint8([[[hue, sat, val]]]), cv2.COLOR_HSV2BGR)[0, 0].tolist()
        cx, cy = int(rng.integers(0, W)), int(rng.integers(0, H))
        s = int(rng.integers(20, 60)) * SS
        if kind == 0:
            cv2.rectangle(img, (cx, cy), (cx + s, cy + s // 2), color, -1)
        elif kind == 1:
            cv2.circle(img, (cx, cy), s // 2, color, -1)
        else:
            cv2.line(img, (cx, cy), (cx + s, cy + int(rng.integers(-s, s))), color, SS * 3)
    return img


def red_distractors(img: np.ndarray, rng: np.random.Generator, keep_out: np.ndarray, keep_out_px: float) -> None:
    """Draw saturated red shapes the detector must reject: specks (too small) and bars (not round).

    ``keep_out`` holds image points (Nx2, px) to stay ``keep_out_px`` away from.
    """
    H, W = img.shape[:2]
    placed = 0
    while placed < 6:
        c = rng.uniform([0, 0], [W / SS, H / SS])
        if len(keep_out) and np.min(np.linalg.norm(keep_out - c, axis=1)) < keep_out_px:
            continue
        cs = (int(c[0] * SS), int(c[1] * SS))
        red = (20, 20, int(rng.integers(180, 250)))
        if placed % 2 == 0:
            cv2.circle(img, cs, int(1.2 * SS), red, -1)  # ~4.5 px^2 speck
        else:
            ang = rng.uniform(0, np.pi)
            d = np.array([np.cos(ang), np.sin(ang)]) * 30 * SS
            cv2.line(img, cs, (int(cs[0] + d[0]), int(cs[1] + d[1])), red, 3 * SS)  # 30x3 px bar
        placed += 1


def render_markers(
    calib: StereoCalibration,
    points_rig: np.ndarray,
    radius_mm: float = 5.0,
    seed: int = 0,
    visible_left: np.ndarray | None = None,
    visible_right: np.ndarray | None = None,
    noise_sigma: float = 2.0,
    clutter: bool = True,
    points_right: np.ndarray | None = None,
    radii_mm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render red marker spheres (as discs) at rig-frame points into both cameras.

    Parameters
    ----------
    calib : StereoCalibration
        Camera models (distortion is applied to the disc centres).
    points_rig : numpy.ndarray
        Nx3 marker centres, left-camera frame, mm.
    radius_mm : float
        Marker radius, mm; the disc radius is ``f r / z`` px.
    seed : int
        Clutter and noise seed.
    visible_left, visible_right : numpy.ndarray of bool, optional
        Per-marker visibility (occlusion) in each image.
    noise_sigma : float
        Additive Gaussian pixel noise, grey levels.
    clutter : bool
        Draw the cluttered background and red distractors.
    points_right : numpy.ndarray, optional
        Where the markers are when the right camera exposes (same shape as
        ``points_rig``): models unsynchronised cameras, the stylus having moved
        between the two exposures.  Default: ``points_rig``.
    radii_mm : numpy.ndarray, optional
        Per-point radius, mm (overrides ``radius_mm``; red distractor balls).

    Returns
    -------
    (left, right) : BGR uint8 images
    """
    from stereo.triangulate import project

    rng = np.random.default_rng(seed)
    pts = np.asarray(points_rig, float).reshape(-1, 3)
    pts_r = pts if points_right is None else np.asarray(points_right, float).reshape(-1, 3)
    radii = np.full(len(pts), radius_mm) if radii_mm is None else np.asarray(radii_mm, float).ravel()
    w, h = calib.image_size
    uv = (project(calib, pts)[0], project(calib, pts_r)[1])
    depth = [pts[:, 2], pts_r @ calib.R[2] + calib.T[2]]
    vis = [visible_left, visible_right]
    out = []
    for side, (cam, uvs) in enumerate(zip((calib.left, calib.right), uv)):
        if clutter:
            img = cluttered_background(w, h, rng)
            red_distractors(img, rng, uvs, keep_out_px=40.0)
        else:
            img = np.full((h * SS, w * SS, 3), 90, np.uint8)
        f = cam.K[0, 0]
        for k, ((u, v), z) in enumerate(zip(uvs, depth[side])):
            if vis[side] is not None and not vis[side][k]:
                continue
            r = f * radii[k] / z  # disc radius, px
            c = (u * SS + (SS - 1) / 2, v * SS + (SS - 1) / 2)
            shade = int(rng.integers(200, 240))
            cv2.circle(img, (int(round(c[0] * 16)), int(round(c[1] * 16))), int(round(r * SS * 16)),
                       (25, 20, shade), -1, cv2.LINE_AA, shift=4)
        small = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
        small += rng.normal(0.0, noise_sigma, small.shape).astype(np.float32)
        out.append(np.clip(small, 0, 255).astype(np.uint8))
    return out[0], out[1]


def distractor_pair(rng: np.random.Generator, gap_mm: float, centre_rig: np.ndarray, spread_mm: float = 60.0) -> np.ndarray:
    """Two red balls ``gap_mm`` apart (a gap of the stylus model) around ``centre_rig``: a false-fix test (2x3, mm)."""
    c = np.asarray(centre_rig, float) + rng.uniform(-spread_mm, spread_mm, 3) * [1.0, 1.0, 0.5]
    d = rng.normal(size=3)
    d[2] *= 0.3  # mostly across the view, so both balls stay visible
    d /= np.linalg.norm(d)
    return np.vstack([c - d * gap_mm / 2, c + d * gap_mm / 2])


def occlude(img: np.ndarray, center_px: tuple[float, float], radius_px: float) -> np.ndarray:
    """A skin-coloured 'finger' disc over part of an image (copy)."""
    out = img.copy()
    cv2.circle(out, (int(center_px[0]), int(center_px[1])), int(radius_px), (120, 150, 200), -1, cv2.LINE_AA)
    return out


# ----------------------------------------------------------------------------
# chessboards


def _board_texture(board: tuple[int, int], px_per_mm: float, square_mm: float) -> tuple[np.ndarray, float]:
    cols, rows = board
    margin = square_mm  # one square of white around the squares
    sq = int(round(square_mm * px_per_mm))
    m = int(round(margin * px_per_mm))
    tex = np.full(((rows + 1) * sq + 2 * m, (cols + 1) * sq + 2 * m), 255, np.uint8)
    for j in range(rows + 1):
        for i in range(cols + 1):
            if (i + j) % 2 == 0:
                tex[m + j * sq: m + (j + 1) * sq, m + i * sq: m + (i + 1) * sq] = 0
    return tex, square_mm + margin  # texture origin sits at (-(square + margin), -(square + margin)) mm


def render_chessboard(
    cam: CameraModel,
    image_size: tuple[int, int],
    R_board: np.ndarray,
    t_board_mm: np.ndarray,
    board: tuple[int, int],
    square_mm: float,
    seed: int = 0,
    noise_sigma: float = 2.0,
) -> np.ndarray:
    """Render a planar chessboard seen by an undistorted pinhole camera (BGR uint8).

    The board frame has inner corner (0, 0) at its origin, x along the
    ``cols`` corners, z = 0 on the board; ``X_cam = R_board X_board + t_board``.
    """
    px_per_mm = 4.0
    tex, off = _board_texture(board, px_per_mm, square_mm)
    A = np.array([[1 / px_per_mm, 0, -off], [0, 1 / px_per_mm, -off], [0, 0, 1.0]])  # texture px -> board mm
    Rt = np.column_stack([R_board[:, 0], R_board[:, 1], np.asarray(t_board_mm, float)])
    Hm = _super_matrix() @ cam.K @ Rt @ A  # texture px -> super-sampled image px
    w, h = image_size
    big = cv2.warpPerspective(tex, Hm, (w * SS, h * SS), flags=cv2.INTER_LINEAR, borderValue=110)
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    img += np.random.default_rng(seed).normal(0.0, noise_sigma, img.shape).astype(np.float32)
    return cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def chessboard_pairs(
    rig: SyntheticRig, board: tuple[int, int], square_mm: float, n: int, seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` stereo views of a chessboard at random poses fully visible in both cameras."""
    from stereo.calibration import board_points

    calib = rig.calibration()
    rng = np.random.default_rng(seed)
    obj = board_points(board, square_mm).astype(float)
    centre = obj.mean(0)
    w, h = rig.width, rig.height
    pairs = []
    while len(pairs) < n:
        rot = Rotation.from_euler("xyz", rng.uniform([-35, -35, -20], [35, 35, 20]), degrees=True).as_matrix()
        target = np.array([rig.baseline_mm / 2 + rng.uniform(-60, 60), rng.uniform(-50, 50), rng.uniform(450, 750)])
        t = target - rot @ centre  # board centre at target (rig frame)
        Xl = obj @ rot.T + t
        Xr = Xl @ calib.R.T + calib.T
        ok = True
        for X, K in ((Xl, calib.left.K), (Xr, calib.right.K)):
            uv = (X @ K.T)[:, :2] / X[:, 2:3]
            if X[:, 2].min() <= 0 or uv.min() < 30 or uv[:, 0].max() > w - 30 or uv[:, 1].max() > h - 30:
                ok = False
        if not ok:
            continue
        k = len(pairs)
        left = render_chessboard(calib.left, (w, h), rot, t, board, square_mm, seed=seed * 1000 + 2 * k)
        right = render_chessboard(calib.right, (w, h), calib.R @ rot, calib.R @ t + calib.T, board, square_mm,
                                  seed=seed * 1000 + 2 * k + 1)
        pairs.append((left, right))
    return pairs
