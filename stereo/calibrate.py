"""Making a rig calibration from measurements: the stereo cameras from board image pairs, rig -> ENU from points.

:func:`calibrate_stereo` calibrates each camera and then the pair from views of
a chessboard or ChArUco board (:mod:`stereo.board`), with
:func:`load_image_pairs` reading the views from two folders;
:func:`fit_rig_to_enu` fits the rigid rig -> ENU transform to tip positions
measured at known ENU points.  The results are the parts of
:class:`stereo.calibration.StereoCalibration` (frames and units there: rig frame =
left camera, mm; image coordinates px).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from stereo.board import BoardSpec
from stereo.calibration import CameraModel, RigToEnu, StereoCalibration


@dataclass(frozen=True)
class CalibrationReport:
    """What :func:`calibrate_stereo` used and achieved."""

    pairs_total: int
    pairs_used: int
    rms_px: float
    rms_left_px: float
    rms_right_px: float


def calibrate_stereo(
    pairs: Sequence[tuple[np.ndarray, np.ndarray]],
    board: "tuple[int, int] | BoardSpec",
    square_mm: float | None = None,
    fix_k3: bool = True,
    min_pairs: int = 5,
) -> tuple[StereoCalibration, CalibrationReport]:
    """Calibrate a stereo rig from image pairs of a chessboard or ChArUco board.

    Each camera is first calibrated alone (``cv2.calibrateCamera``), then the
    extrinsics are refined jointly with ``cv2.stereoCalibrate`` starting from
    those intrinsics (``CALIB_USE_INTRINSIC_GUESS``).  A ChArUco view uses the
    corners seen in both images.

    Parameters
    ----------
    pairs : sequence of (left, right) images
        Same size; pairs where either side misses the board are skipped.
    board : (int, int) or BoardSpec
        Chessboard inner corners ``(cols, rows)`` (with ``square_mm``), or a board.
    square_mm : float
        Square side, mm, for a ``(cols, rows)`` board.
    fix_k3 : bool
        Fix the sixth-order radial term (advisable below ~90 deg field of view).
    min_pairs : int
        Fewer usable pairs is an error.

    Returns
    -------
    (StereoCalibration, CalibrationReport)
    """
    spec = board if isinstance(board, BoardSpec) else BoardSpec("chessboard", board[0], board[1], float(square_mm))
    allobj = spec.object_points()
    objs, lefts, rights = [], [], []
    size = None
    for i, (left, right) in enumerate(pairs):
        if left.shape[:2] != right.shape[:2]:
            raise ValueError(f"pair {i}: left {left.shape[:2]} and right {right.shape[:2]} differ in size")
        s = (left.shape[1], left.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise ValueError(f"pair {i}: size {s} differs from the first pair's {size}")
        dl, dr = spec.detect(left), spec.detect(right)
        if dl is None or dr is None:
            continue
        common, il, ir = np.intersect1d(dl[0], dr[0], return_indices=True)
        if len(common) < 6:
            continue
        objs.append(allobj[common])
        lefts.append(dl[1][il])
        rights.append(dr[1][ir])
    if len(objs) < min_pairs:
        hint = "it counts inner corners" if spec.kind == "chessboard" else "charuco counts squares; check --dict"
        raise ValueError(
            f"only {len(objs)} of {len(pairs)} image pairs show the {spec.label} board in both views; "
            f"need at least {min_pairs} (check --board: {hint})"
        )
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    rms_l, K1, D1, _, _ = cv2.calibrateCamera(objs, lefts, size, None, None, flags=flags)
    rms_r, K2, D2, _, _ = cv2.calibrateCamera(objs, rights, size, None, None, flags=flags)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        objs, lefts, rights, K1, D1, K2, D2, size, criteria=crit, flags=cv2.CALIB_USE_INTRINSIC_GUESS | flags
    )
    calib = StereoCalibration(
        image_size=(int(size[0]), int(size[1])),
        left=CameraModel(K1, D1.ravel()),
        right=CameraModel(K2, D2.ravel()),
        R=R,
        T=T.ravel(),
        rms_px=float(rms),
    )
    return calib, CalibrationReport(len(pairs), len(objs), float(rms), float(rms_l), float(rms_r))


def load_image_pairs(left_dir: str | Path, right_dir: str | Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Read image pairs matched by sorted file name from two folders (png, jpg, bmp, tif)."""
    exts = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
    files = []
    for d in (Path(left_dir), Path(right_dir)):
        if not d.is_dir():
            raise FileNotFoundError(f"{d}: not a folder of calibration images")
        files.append(sorted(p for p in d.iterdir() if p.suffix.lower() in exts))
    if len(files[0]) != len(files[1]) or not files[0]:
        raise ValueError(
            f"need the same non-zero number of images in {left_dir} ({len(files[0])}) and {right_dir} ({len(files[1])})"
        )
    pairs = []
    for fl, fr in zip(*files):
        il, ir = cv2.imread(str(fl)), cv2.imread(str(fr))
        if il is None or ir is None:
            raise ValueError(f"cannot read {fl if il is None else fr} as an image")
        pairs.append((il, ir))
    return pairs


def fit_rig_to_enu(p_rig: np.ndarray, p_enu: np.ndarray) -> tuple[RigToEnu, float]:
    """Least-squares rigid transform from point pairs (Kabsch / Umeyama without scale).

    Parameters
    ----------
    p_rig, p_enu : numpy.ndarray
        Nx3 corresponding points, mm (N >= 3, not collinear).

    Returns
    -------
    (RigToEnu, float)
        The transform and the RMS residual ``sqrt(mean |R p_rig + t - p_enu|^2)``, mm.
    """
    a, b = np.asarray(p_rig, float), np.asarray(p_enu, float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 3:
        raise ValueError(f"need two Nx3 arrays of corresponding points with N >= 3, got {a.shape} and {b.shape}")
    ca, cb = a.mean(0), b.mean(0)
    H = (a - ca).T @ (b - cb)  # cross-covariance
    U, S, Vt = np.linalg.svd(H)
    if S[1] < 1e-9 * max(S[0], 1e-12):
        raise ValueError("the reference points are collinear: use at least 3 points not on one line")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T  # R = V diag(1, 1, det(V U^T)) U^T
    t = cb - R @ ca  # t = mean(b) - R mean(a)
    resid = a @ R.T + t - b
    return RigToEnu(R, t), float(np.sqrt((resid**2).sum(1).mean()))
