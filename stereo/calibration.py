"""Rig calibration: cameras, stereo extrinsics, rig -> ENU transform, stylus layout.

Frames and units
----------------
* Rig frame: the left camera's frame (x right, y down, z forward), mm.
* A point ``X_r`` in the right camera is ``X_r = R X_l + T`` (OpenCV's
  ``stereoCalibrate`` convention), ``T`` in mm.
* The fusion frame (ENU) is reached by the rigid transform
  ``p_enu = R_re p_rig + t_re`` stored under ``rig_to_enu``.

The JSON file (``version`` 1) holds everything the visual controller needs;
:func:`calibrate_stereo` makes the camera part from chessboard or ChArUco image pairs and
:func:`fit_rig_to_enu` the rigid transform from tip positions measured at
known ENU points.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

CALIB_VERSION = 1


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with OpenCV distortion.

    Parameters
    ----------
    K : numpy.ndarray
        3x3 intrinsic matrix, px.
    dist : numpy.ndarray
        Distortion coefficients ``(k1, k2, p1, p2[, k3, ...])``.
    """

    K: np.ndarray
    dist: np.ndarray

    def to_json(self) -> dict:
        return {"K": np.asarray(self.K).tolist(), "dist": np.asarray(self.dist).ravel().tolist()}

    @staticmethod
    def from_json(d: dict, where: str) -> "CameraModel":
        if not isinstance(d, dict):
            raise ValueError(f"{where} must be an object with K and dist, got {type(d).__name__}")
        K = _array(d, "K", (3, 3), where)
        if not (K[0, 0] > 0 and K[1, 1] > 0) or np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-9 or K[1, 0] != 0 or K[2, 0] != 0:
            raise ValueError(f"{where}.K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 px, got {K.tolist()}")
        try:
            dist = np.asarray(d.get("dist", [0.0] * 5), dtype=float).ravel()
        except (TypeError, ValueError):
            raise ValueError(f"{where}.dist must be a list of numbers") from None
        if dist.size not in (4, 5, 8, 12, 14):
            raise ValueError(f"{where}.dist: need 4, 5, 8, 12 or 14 coefficients, got {dist.size}")
        if not np.all(np.isfinite(dist)):
            raise ValueError(f"{where}.dist must be finite numbers")
        return CameraModel(K, dist)


@dataclass(frozen=True)
class RigToEnu:
    """Rigid transform ``p_enu = R p_rig + t`` (mm)."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def apply(self, p_rig: np.ndarray) -> np.ndarray:
        """Map Nx3 (or 3,) rig points, mm, to ENU, mm."""
        return np.asarray(p_rig, float) @ self.R.T + self.t_mm  # p_enu = R p + t

    def to_rig(self, p_enu: np.ndarray) -> np.ndarray:
        """Map Nx3 (or 3,) ENU points, mm, back to the rig frame, mm."""
        return (np.asarray(p_enu, float) - self.t_mm) @ self.R  # p_rig = R^T (p_enu - t)

    @property
    def is_identity(self) -> bool:
        """True for the default transform (a calibration not registered yet)."""
        return bool(np.array_equal(self.R, np.eye(3)) and not np.any(self.t_mm))

    def to_json(self) -> dict:
        return {"R": self.R.tolist(), "t_mm": self.t_mm.tolist()}

    @staticmethod
    def from_json(d: dict, where: str) -> "RigToEnu":
        if not isinstance(d, dict):
            raise ValueError(f"{where} must be an object with R and t_mm, got {type(d).__name__}")
        return RigToEnu(_rotation(d, "R", where), _array(d, "t_mm", (3,), where))


@dataclass(frozen=True)
class StylusGeometry:
    """Markers along the stylus axis.

    Parameters
    ----------
    marker_offsets_mm : tuple of float
        Distance of each marker's centre from the tip along the axis, mm,
        strictly increasing.  Unequal gaps let three or more markers fix which
        end is the tip.
    markers_up_hint : tuple of float
        ENU direction the tip -> markers axis usually points to (the stylus is
        held tip-down: ``(0, 0, 1)``); it only breaks ties when the visible
        markers cannot tell the two ends apart (e.g. two markers).
    marker_diameter_mm : float or None
        Diameter of the marker spheres, mm.  When given, a left/right blob pair
        whose apparent size disagrees with its triangulated depth (by more than
        the pipeline's ``size_tolerance``) is not a marker.  None skips the check.
    """

    marker_offsets_mm: tuple[float, ...] = (30.0, 55.0, 100.0)
    markers_up_hint: tuple[float, float, float] = (0.0, 0.0, 1.0)
    marker_diameter_mm: float | None = None

    def __post_init__(self) -> None:
        d = self.marker_offsets_mm
        if len(d) < 2 or any(b <= a for a, b in zip(d, d[1:])):
            raise ValueError(f"stylus.marker_offsets_mm must hold >= 2 strictly increasing distances, got {d}")
        if np.linalg.norm(self.markers_up_hint) == 0.0:
            raise ValueError("stylus.markers_up_hint must be a non-zero vector")
        if len(self.markers_up_hint) != 3:
            raise ValueError(f"stylus.markers_up_hint must be 3 numbers, got {self.markers_up_hint}")
        if self.marker_diameter_mm is not None and not self.marker_diameter_mm > 0:
            raise ValueError(f"stylus.marker_diameter_mm must be > 0 mm (or absent), got {self.marker_diameter_mm}")

    def to_json(self) -> dict:
        d = {"marker_offsets_mm": list(self.marker_offsets_mm), "markers_up_hint": list(self.markers_up_hint)}
        if self.marker_diameter_mm is not None:
            d["marker_diameter_mm"] = self.marker_diameter_mm
        return d

    @staticmethod
    def from_json(d: dict) -> "StylusGeometry":
        if not isinstance(d, dict):
            raise ValueError(f"calibration.stylus must be an object, got {type(d).__name__}")
        base = StylusGeometry()
        out = []
        for key, default in (("marker_offsets_mm", base.marker_offsets_mm), ("markers_up_hint", base.markers_up_hint)):
            try:
                out.append(tuple(float(x) for x in d.get(key, default)))
            except (TypeError, ValueError):
                raise ValueError(f"calibration.stylus.{key} must be a list of numbers, got {d.get(key)!r}") from None
        dia = d.get("marker_diameter_mm")
        if dia is not None and (isinstance(dia, bool) or not isinstance(dia, (int, float))):
            raise ValueError(f"calibration.stylus.marker_diameter_mm must be a number, mm, got {dia!r}")
        return StylusGeometry(out[0], out[1], None if dia is None else float(dia))


@dataclass(frozen=True)
class StereoCalibration:
    """Everything the visual controller needs, as stored in ``calib.json``.

    Parameters
    ----------
    image_size : tuple of int
        ``(width, height)``, px.
    left, right : CameraModel
        Intrinsics.
    R : numpy.ndarray
        3x3 rotation, left camera -> right camera.
    T : numpy.ndarray
        Translation, mm (``X_r = R X_l + T``); ``|T|`` is the baseline.
    rms_px : float
        RMS reprojection error of the calibration, px (nan if unknown).
    rig_to_enu : RigToEnu
        Rig (left camera) frame -> fusion frame.
    stylus : StylusGeometry
        Marker layout.
    """

    image_size: tuple[int, int]
    left: CameraModel
    right: CameraModel
    R: np.ndarray
    T: np.ndarray
    rms_px: float = math.nan
    rig_to_enu: RigToEnu = field(default_factory=RigToEnu)
    stylus: StylusGeometry = field(default_factory=StylusGeometry)

    @property
    def baseline_mm(self) -> float:
        """``|T|``, mm."""
        return float(np.linalg.norm(self.T))

    @functools.cached_property
    def _projection(self) -> tuple[np.ndarray, np.ndarray]:
        return self.projection_matrices()

    @functools.cached_property
    def _lens(self) -> tuple | None:
        """``((left, right), (R, T))`` for :func:`stereo.triangulate.project` (cached), or None.

        Each camera is ``(fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6)`` (px; missing
        coefficients 0), ``R`` and ``T`` (mm) nested lists, all Python floats.  None when a
        camera has the thin-prism or tilt terms (12 or 14 coefficients), which only OpenCV
        projects.
        """
        cams = []
        for c in (self.left, self.right):
            d = np.asarray(c.dist, np.float64).ravel()
            if d.size > 8:
                return None
            k = np.zeros(8)
            k[: d.size] = d
            K = np.asarray(c.K, np.float64)
            cams.append(tuple(float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2], *k)))
        R = np.asarray(self.R, np.float64)
        return (cams[0], cams[1]), (R.tolist(), np.asarray(self.T, np.float64).ravel().tolist())

    @functools.cached_property
    def rvec(self) -> np.ndarray:
        """``R`` as a Rodrigues vector (cached: the calibration is frozen)."""
        return cv2.Rodrigues(np.asarray(self.R, np.float64))[0]

    def projection_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """``P1 = K1 [I | 0]``, ``P2 = K2 [R | T]`` (3x4, px and mm)."""
        P1 = self.left.K @ np.hstack([np.eye(3), np.zeros((3, 1))])
        P2 = self.right.K @ np.hstack([self.R, self.T.reshape(3, 1)])
        return P1, P2

    def fundamental(self) -> np.ndarray:
        """``F = K2^-T [T]x R K1^-1``, so that ``x2^T F x1 = 0`` for undistorted px."""
        t = self.T.ravel()
        tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
        F = np.linalg.inv(self.right.K).T @ tx @ self.R @ np.linalg.inv(self.left.K)
        return F / np.linalg.norm(F)

    def rectification(self) -> dict:
        """``cv2.stereoRectify`` outputs (R1, R2, P1, P2, Q) for display and dense work."""
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            self.left.K, self.left.dist, self.right.K, self.right.dist, tuple(self.image_size), self.R, self.T.reshape(3, 1).astype(np.float64),
            alpha=0,
        )
        return {"R1": R1.tolist(), "R2": R2.tolist(), "P1": P1.tolist(), "P2": P2.tolist(), "Q": Q.tolist()}

    def with_rig_to_enu(self, rig_to_enu: RigToEnu) -> "StereoCalibration":
        return replace(self, rig_to_enu=rig_to_enu)

    def with_stylus(self, stylus: StylusGeometry) -> "StereoCalibration":
        return replace(self, stylus=stylus)

    # -- file ---------------------------------------------------------------
    def to_json(self) -> dict:
        return {
            "version": CALIB_VERSION,
            "units": "mm, px",
            "image_size": list(self.image_size),
            "left": self.left.to_json(),
            "right": self.right.to_json(),
            "R": self.R.tolist(),
            "T_mm": self.T.ravel().tolist(),
            "baseline_mm": self.baseline_mm,
            "rms_px": None if math.isnan(self.rms_px) else self.rms_px,
            "rectify": self.rectification(),
            "rig_to_enu": self.rig_to_enu.to_json(),
            "stylus": self.stylus.to_json(),
        }

    def save(self, path: str | Path) -> None:
        """Write the calibration as JSON (atomically: temp file then rename)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=2) + "\n")
        tmp.replace(path)

    @staticmethod
    def from_json(d: dict) -> "StereoCalibration":
        if not isinstance(d, dict):
            raise ValueError(f"the file must hold a JSON object (with version, image_size, left, right, R, T_mm), "
                             f"got a JSON {type(d).__name__}")
        if d.get("version") != CALIB_VERSION:
            raise ValueError(f"calibration: version must be {CALIB_VERSION}, got {d.get('version')!r}")
        size = d.get("image_size")
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(x, int) and x > 0 for x in size)):
            raise ValueError(f"calibration.image_size must be [width, height] in px, got {size!r}")
        for key in ("left", "right"):
            if not isinstance(d.get(key), dict):
                raise ValueError(f"calibration.{key} is missing or not an object (needs K and dist)")
        R = _rotation(d, "R", "calibration")
        T = _array(d, "T_mm", (3,), "calibration")
        if not np.linalg.norm(T) > 1.0:
            raise ValueError(f"calibration.T_mm is the baseline between the cameras and must be longer than 1 mm, "
                             f"got {T.tolist()}")
        rms = d.get("rms_px")
        if rms is not None and (isinstance(rms, bool) or not isinstance(rms, (int, float))):
            raise ValueError(f"calibration.rms_px must be a number (px) or null, got {rms!r}")
        return StereoCalibration(
            image_size=(size[0], size[1]),
            left=CameraModel.from_json(d["left"], "calibration.left"),
            right=CameraModel.from_json(d["right"], "calibration.right"),
            R=R,
            T=T,
            rms_px=math.nan if rms is None else float(rms),
            rig_to_enu=RigToEnu.from_json(d["rig_to_enu"], "calibration.rig_to_enu") if "rig_to_enu" in d
            else RigToEnu(),
            stylus=StylusGeometry.from_json(d.get("stylus", {})),
        )

    @staticmethod
    def load(path: str | Path) -> "StereoCalibration":
        """Read a calibration file; errors name the file and the bad key."""
        path = Path(path)
        try:
            d = json.loads(path.read_bytes().decode("utf-8"))
        except IsADirectoryError:
            raise ValueError(f"{path}: is a folder, not a calibration file") from None
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path}: not a calibration file (not UTF-8 text: byte {exc.start} is invalid)") from None
        except FileNotFoundError:
            raise FileNotFoundError(
                f"{path}: no calibration file; make one with 'fusiond stereo calibrate --left DIR --right DIR "
                f"--board 9x6 --square-mm 20 --out {path}'"
            ) from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not JSON ({exc})") from None
        try:
            return StereoCalibration.from_json(d)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None


def _rotation(d: dict, key: str, where: str) -> np.ndarray:
    R = _array(d, key, (3, 3), where)
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-6 or abs(np.linalg.det(R) - 1.0) > 1e-6:
        raise ValueError(f"{where}.{key} is not a rotation matrix (need R^T R = I and det R = +1; "
                         f"|R^T R - I| is {err:.3g}, det R {np.linalg.det(R):.6g})")
    return R


def _array(d: dict, key: str, shape: tuple, where: str) -> np.ndarray:
    if key not in d:
        raise ValueError(f"{where}.{key} is missing")
    try:
        a = np.asarray(d[key], dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}.{key} must be numbers of shape {shape}") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{where}.{key} must be finite numbers of shape {shape}, got shape {a.shape}")
    return a


# ----------------------------------------------------------------------------
# chessboard stereo calibration


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` -> ``(9, 6)``: inner corners per row and per column."""
    try:
        cols, rows = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--board must look like 9x6 (inner corners), got {text!r}") from None
    if cols < 2 or rows < 2:
        raise ValueError(f"--board needs at least 2x2 inner corners, got {text!r}")
    return cols, rows


def board_points(board: tuple[int, int], square_mm: float) -> np.ndarray:
    """Inner-corner coordinates on the board plane (z = 0), mm, OpenCV's row-major order."""
    cols, rows = board
    g = np.zeros((rows * cols, 3), np.float32)
    g[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_mm  # (i * s, j * s, 0)
    return g


def find_corners(image: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners of a chessboard (Nx1x2 float32), or None if not found."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, corners = cv2.findChessboardCorners(gray, board, flags)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    return cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), crit)


@dataclass(frozen=True)
class BoardSpec:
    """A calibration target.

    Parameters
    ----------
    kind : str
        ``"chessboard"`` or ``"charuco"`` (a chessboard with ArUco markers in
        its white squares: every corner is identified, so a board partly out
        of view or partly occluded still counts).
    cols, rows : int
        Chessboard: inner corners per row and column (``9x6``).  ChArUco:
        squares per row and column (``10x7`` has 9x6 inner corners).
    square_mm : float
        Square side, mm (sets the unit of ``T``).
    marker_mm : float or None
        ChArUco marker side, mm (default 0.75 of the square).
    dictionary : str
        ChArUco's ArUco dictionary, a ``cv2.aruco`` name (``DICT_4X4_50``).
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float | None = None
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        if self.kind not in ("chessboard", "charuco"):
            raise ValueError(f"--board: kind must be chessboard or charuco, got {self.kind!r}")
        if not self.square_mm > 0:
            raise ValueError(f"--square-mm must be > 0, got {self.square_mm}")
        if self.kind == "charuco":
            if self.cols < 3 or self.rows < 3:
                raise ValueError(f"--board charuco needs at least 3x3 squares, got {self.cols}x{self.rows}")
            if not hasattr(cv2.aruco, self.dictionary):
                raise ValueError(f"--dict: cv2.aruco has no dictionary {self.dictionary!r} (e.g. DICT_4X4_50)")
            if not 0 < self.marker_side_mm < self.square_mm:
                raise ValueError(f"--marker-mm must be between 0 and the square ({self.square_mm} mm), "
                                 f"got {self.marker_side_mm}")

    @property
    def marker_side_mm(self) -> float:
        return 0.75 * self.square_mm if self.marker_mm is None else self.marker_mm

    @property
    def label(self) -> str:
        return f"{self.cols}x{self.rows}" if self.kind == "chessboard" else f"charuco:{self.cols}x{self.rows}"

    def charuco(self):
        """The ``cv2.aruco.CharucoBoard`` (board frame: origin at the outer top-left corner, mm)."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_side_mm, d)

    def object_points(self) -> np.ndarray:
        """Every corner on the board plane (z = 0), mm, in id order (Nx3 float32)."""
        if self.kind == "chessboard":
            return board_points((self.cols, self.rows), self.square_mm)
        return np.asarray(self.charuco().getChessboardCorners(), np.float32).reshape(-1, 3)

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Corner ids (N,) and sub-pixel corners (Nx1x2 float32) found in an image, or None."""
        if self.kind == "chessboard":
            c = find_corners(image, (self.cols, self.rows))
            return None if c is None else (np.arange(len(c)), c)
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _, _ = cv2.aruco.CharucoDetector(self.charuco()).detectBoard(gray)
        if ids is None or len(ids) < 6:
            return None
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
        corners = cv2.cornerSubPix(gray, corners.astype(np.float32).reshape(-1, 1, 2), (5, 5), (-1, -1), crit)
        return ids.ravel().astype(int), corners


def parse_board_spec(text: str, square_mm: float, marker_mm: float | None = None,
                     dictionary: str = "DICT_4X4_50") -> BoardSpec:
    """``"9x6"`` / ``"chessboard:9x6"`` (inner corners) or ``"charuco:10x7"`` (squares) -> :class:`BoardSpec`."""
    kind, _, size = text.rpartition(":")
    kind = kind.lower() or "chessboard"
    if kind not in ("chessboard", "charuco"):
        raise ValueError(f"--board must be COLSxROWS, chessboard:COLSxROWS or charuco:COLSxROWS, got {text!r}")
    try:
        cols, rows = (int(x) for x in size.lower().split("x"))
    except ValueError:
        what = "inner corners" if kind == "chessboard" else "squares"
        raise ValueError(f"--board must look like {'9x6' if kind == 'chessboard' else 'charuco:10x7'} "
                         f"({what}), got {text!r}") from None
    if kind == "chessboard":
        parse_board(size)  # the 2x2 minimum and its message
    return BoardSpec(kind, cols, rows, float(square_mm), marker_mm, dictionary)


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


# ----------------------------------------------------------------------------
# rig -> ENU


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
