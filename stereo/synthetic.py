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


_MAPS: dict = {}


def _ideal_coords(cam: CameraModel, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel centre of a *distorted* image, its ideal (pinhole) image coordinates, px.

    Inverts OpenCV's distortion model by its own fixed-point iteration
    ``x <- (x_d - delta(x)) / radial(x)`` on normalised coordinates (cached per camera).
    """
    dist = np.zeros(5) if cam.dist is None else np.asarray(cam.dist, float).ravel()
    key = (np.asarray(cam.K).tobytes(), dist.tobytes(), tuple(image_size))
    if key in _MAPS:
        return _MAPS[key]
    w, h = image_size
    K = np.asarray(cam.K, float)
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    yd = (yy - K[1, 2]) / K[1, 1]
    xd = (xx - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    k = np.zeros(8)
    k[: min(len(dist), 8)] = dist[:8]
    k1, k2, p1, p2, k3, k4, k5, k6 = k
    x, y = xd.copy(), yd.copy()
    for _ in range(20 if np.any(dist) else 0):
        r2 = x * x + y * y
        icdist = (1 + ((k6 * r2 + k5) * r2 + k4) * r2) / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x = (xd - dx) * icdist
        y = (yd - dy) * icdist
    out = (K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2])
    if len(_MAPS) > 8:
        _MAPS.clear()
    _MAPS[key] = out
    return out


def _render_plane(
    cam: CameraModel,
    image_size: tuple[int, int],
    R_board: np.ndarray,
    t_board_mm: np.ndarray,
    tex: np.ndarray,
    A: np.ndarray,
    seed: int,
    noise_sigma: float,
) -> np.ndarray:
    """A planar texture seen by ``cam`` *with its lens distortion* (BGR uint8).

    ``A`` maps texture px -> board mm; ``X_cam = R_board X_board + t_board``.
    Each distorted pixel centre looks up the texture through the inverse
    distortion and the inverse plane homography; that map, smooth at the
    pixel scale, is resized to the super-sampled grid (``cv2.resize`` aligns
    pixel centres exactly as ``x_s = SS x + (SS - 1) / 2``), the texture is
    sampled there and the image area-averaged down.
    """
    Rt = np.column_stack([R_board[:, 0], R_board[:, 1], np.asarray(t_board_mm, float)])
    Hi = np.linalg.inv(cam.K @ Rt @ A)  # ideal image px -> texture px
    u, v = _ideal_coords(cam, image_size)
    den = Hi[2, 0] * u + Hi[2, 1] * v + Hi[2, 2]
    mx = ((Hi[0, 0] * u + Hi[0, 1] * v + Hi[0, 2]) / den).astype(np.float32)
    my = ((Hi[1, 0] * u + Hi[1, 1] * v + Hi[1, 2]) / den).astype(np.float32)
    w, h = image_size
    mx = cv2.resize(mx, (w * SS, h * SS), interpolation=cv2.INTER_LINEAR)
    my = cv2.resize(my, (w * SS, h * SS), interpolation=cv2.INTER_LINEAR)
    big = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=110)
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    img += np.random.default_rng(seed).normal(0.0, noise_sigma, img.shape).astype(np.float32)
    return cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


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
    """Render a planar chessboard seen by ``cam``, lens distortion included (BGR uint8).

    The board frame has inner corner (0, 0) at its origin, x along the
    ``cols`` corners, z = 0 on the board; ``X_cam = R_board X_board + t_board``.
    """
    px_per_mm = 4.0
    tex, off = _board_texture(board, px_per_mm, square_mm)
    # texture pixel u covers [u - 1/2, u + 1/2]: board mm x = (u + 1/2) / px_per_mm - off
    A = np.array([[1 / px_per_mm, 0, 0.5 / px_per_mm - off], [0, 1 / px_per_mm, 0.5 / px_per_mm - off], [0, 0, 1.0]])
    return _render_plane(cam, image_size, R_board, t_board_mm, tex, A, seed, noise_sigma)


def render_charuco(
    cam: CameraModel,
    image_size: tuple[int, int],
    R_board: np.ndarray,
    t_board_mm: np.ndarray,
    spec,
    seed: int = 0,
    noise_sigma: float = 2.0,
) -> np.ndarray:
    """Render a ChArUco board (:class:`stereo.board.BoardSpec`) seen by ``cam``, distortion included.

    The board frame is OpenCV's: origin at the outer top-left corner, x along
    the columns, z = 0 on the board.
    """
    ppm = 4.0
    margin = int(round(spec.square_mm * ppm / 2))  # white quiet zone of half a square
    size = (int(round(spec.cols * spec.square_mm * ppm)) + 2 * margin, int(round(spec.rows * spec.square_mm * ppm)) + 2 * margin)
    tex = spec.charuco().generateImage(size, marginSize=margin, borderBits=1)
    # generateImage puts board mm x at texture px u = margin + ppm x - 1/2 (pixel centres at integers)
    A = np.array([[1 / ppm, 0, (0.5 - margin) / ppm], [0, 1 / ppm, (0.5 - margin) / ppm], [0, 0, 1.0]])
    return _render_plane(cam, image_size, R_board, t_board_mm, tex, A, seed, noise_sigma)


def board_pairs(rig: SyntheticRig, spec, n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` stereo views of a board (:class:`stereo.board.BoardSpec`) at random poses, fully visible in both
    cameras, rendered with the rig's lens distortion."""
    import cv2 as _cv2

    calib = rig.calibration()
    rng = np.random.default_rng(seed)
    obj = spec.object_points().astype(float)
    centre = obj.mean(0)
    w, h = rig.width, rig.height
    pairs = []
    while len(pairs) < n:
        rot = Rotation.from_euler("xyz", rng.uniform([-35, -35, -20], [35, 35, 20]), degrees=True).as_matrix()
        # aim the board centre at a random pixel of the left image, so the views cover its corners too
        z = rng.uniform(380, 700)
        px = rng.uniform([0, 0], [w, h])
        target = np.array([(px[0] - calib.left.K[0, 2]) * z / calib.left.K[0, 0],
                           (px[1] - calib.left.K[1, 2]) * z / calib.left.K[1, 1], z])
        t = target - rot @ centre  # board centre at target (rig frame)
        Xl = obj @ rot.T + t
        ok = True
        for cam, rv, tv in ((calib.left, np.zeros(3), np.zeros(3)), (calib.right, _cv2.Rodrigues(calib.R)[0], calib.T)):
            Xc = Xl if cam is calib.left else Xl @ calib.R.T + calib.T
            uv = _cv2.projectPoints(Xl, rv, np.asarray(tv, float), cam.K, cam.dist)[0].reshape(-1, 2)
            if Xc[:, 2].min() <= 0 or uv.min() < 30 or uv[:, 0].max() > w - 30 or uv[:, 1].max() > h - 30:
                ok = False
        if not ok:
            continue
        k = len(pairs)
        render = (lambda cam, R_, t_, sd: render_chessboard(cam, (w, h), R_, t_, (spec.cols, spec.rows), spec.square_mm, sd)) \
            if spec.kind == "chessboard" else (lambda cam, R_, t_, sd: render_charuco(cam, (w, h), R_, t_, spec, sd))
        left = render(calib.left, rot, t, seed * 1000 + 2 * k)
        right = render(calib.right, calib.R @ rot, calib.R @ t + calib.T, seed * 1000 + 2 * k + 1)
        pairs.append((left, right))
    return pairs


def chessboard_pairs(
    rig: SyntheticRig, board: tuple[int, int], square_mm: float, n: int, seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` stereo views of a chessboard (inner corners ``board``) at random poses fully visible in both cameras."""
    from stereo.board import BoardSpec

    return board_pairs(rig, BoardSpec("chessboard", board[0], board[1], square_mm), n, seed)
