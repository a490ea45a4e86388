"""Rig calibration: cameras, stereo extrinsics, rig -> ENU transform, stylus layout, and its JSON file.

Frames and units
----------------
* Rig frame: the left camera's frame (x right, y down, z forward), mm.
* A point ``X_r`` in the right camera is ``X_r = R X_l + T`` (OpenCV's
  ``stereoCalibrate`` convention), ``T`` in mm.
* The fusion frame (ENU) is reached by the rigid transform
  ``p_enu = R_re p_rig + t_re`` stored under ``rig_to_enu``.

The JSON file (``version`` 1) holds everything the visual controller needs;
this module holds its parts (:class:`CameraModel`, :class:`RigToEnu`,
:class:`StylusGeometry`, :class:`StereoCalibration`), their file format and its
validation (errors name the file and the bad key).
:func:`stereo.calibrate.calibrate_stereo` makes the camera part from chessboard or
ChArUco image pairs (the boards: :mod:`stereo.board`) and
:func:`stereo.calibrate.fit_rig_to_enu` the rigid transform from tip positions
measured at known ENU points.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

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
