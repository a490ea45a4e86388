"""Calibration boards: chessboard and ChArUco targets, their corner layout and their detection in an image.

A board is a :class:`BoardSpec` (parsed from the command line's ``--board`` by
:func:`parse_board_spec`); its corners on the board plane (z = 0) are in mm, in
OpenCV's order (row-major for a chessboard, id order for ChArUco), and the
corners found in an image are sub-pixel, px.  :mod:`stereo.calibrate` calibrates
a rig from them; :mod:`stereo.synthetic` renders them for the tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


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
