"""Learned residual cells inside the physics-first filter (``FusionConfig(residual_cells=True)``).

The paper's theta-increment learning, turned to what the strapdown increment misses: per IMU
tick the filter propagates its mean by strapdown, then two shared LSTM cells (ONNX, one per
target) read the last ``m`` rows of

    [lin_e, lin_n, lin_u, w_e, w_n, w_u, sd_0, sd_1, sd_2]

(the filter's own gravity-free ENU acceleration m/s^2 and ENU rate rad/s, after its bias and
correction estimates, and the strapdown increment of the tick: the body rotation vector in deg
for the orientation cell, the tip displacement in mm for the position cell) and predict the
residual of this one step: ``label increment - strapdown increment``.  The filter adds it
(:meth:`~fusiond.core.estimator.Estimator.apply_correction`) before the tick's fixes.  The
cells were trained (``tools/train_residual.py``, :mod:`fusiond.learn.residual`) as cascades of
``n`` such steps against the n-step residual of the labels (the Kalman smoother's tip, the
DMP's lag-corrected orientation) over the filter's own strapdown, on the motion families the
sidecar lists (``training_families``).  Their correction is applied once, in the forward pass
of a tick; a rewind re-runs the tick with the same stored correction.

Sidecars: ``residual-orientation.json`` / ``residual-position.json`` beside the other cells,
``kind: "residual"``, ``target`` orientation or position.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from fusiond.core.cells import ModelNotFoundError, _as_input, _load_sidecar, _rate, _session

__all__ = ["ResidualCell", "load_residual_cells", "residual_row", "RESIDUAL_FILES"]

RESIDUAL_FILES = {"orientation": "residual-orientation.json", "position": "residual-position.json"}
_DEG = 180.0 / math.pi
_HINT = "train them with `python tools/train_residual.py --out {dir}` (about 15 minutes), or run without them"


class ResidualCell:
    """One residual cell: ``predict(windows [B, m, 9]) -> [B, 3]`` one-step residual (deg or mm).

    Attributes
    ----------
    target : str
        ``"orientation"`` (rotation vector, deg, body) or ``"position"`` (mm, ENU).
    m, n : int
        Window and the ratio it was trained at.
    training_families : list of str
        Motion families of its training sessions.
    """

    def __init__(self, sidecar: str | os.PathLike) -> None:
        sc = _load_sidecar(Path(sidecar), "residual")
        meta = sc.meta
        self.name: str = meta["name"]
        self.target: str = meta["target"]
        self.m: int = int(meta["m"])
        self.n: int = int(meta["n"])
        self.training_families: list = list(meta.get("training_families", []))
        self.imu_rate_hz: float | None = _rate(meta)
        self.metrics: dict = meta.get("metrics", {})
        self.sha256: str = meta["sha256"]["cell"]
        self._sess = _session(sc.graph("cell"))
        self._out = [self._sess.get_outputs()[0].name]
        self._feeds: dict[str, np.ndarray] = {}

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """One-step residual ``float32 [B, 3]`` from raw windows ``[B, m, 9]``."""
        self._feeds["x"] = _as_input(windows, (self.m, 9), "windows")
        return self._sess.run(self._out, self._feeds)[0]


def load_residual_cells(model_dir: str | os.PathLike) -> tuple[ResidualCell, ResidualCell]:
    """The orientation and position residual cells of ``model_dir``.

    Raises
    ------
    ModelNotFoundError
        Either is missing; the message says how to train them.
    """
    d = Path(model_dir)
    cells = []
    for target, fname in RESIDUAL_FILES.items():
        p = d / fname
        if not p.exists():
            raise ModelNotFoundError(f"no residual {target} cell ({fname}) in {d}; " + _HINT.format(dir=d))
        cell = ResidualCell(p)
        if cell.target != target:
            raise ValueError(f"{p}: a residual {cell.target} cell where the {target} one was expected")
        cells.append(cell)
    return cells[0], cells[1]


def residual_row(est, out_o: np.ndarray, out_p: np.ndarray) -> None:
    """The tick's input rows of both residual cells from the filter ``est`` just propagated (in place).

    ``out_o`` / ``out_p`` (float32 [9]) get ``[R f_C - G e_z (m/s^2), R w (rad/s), sd]`` with ``sd``
    the strapdown increment of the tick: the body rotation vector ``w dt`` in deg (orientation),
    the tip's displacement ``dp + R (w dt x r)`` in mm (position).
    """
    a, R, w = est.a_prev, est.R, est.w_end
    lin = (a[0] * 1e-3, a[1] * 1e-3, a[2] * 1e-3)  # mm/s^2 -> m/s^2
    we = (R[0] * w[0] + R[1] * w[1] + R[2] * w[2], R[3] * w[0] + R[4] * w[1] + R[5] * w[2],
          R[6] * w[0] + R[7] * w[1] + R[8] * w[2])
    th = est.step_rot
    dp = est.step_dp
    r = est.m[11:14]  # the lever arm (estimator.M_LEVER)
    c = (th[1] * r[2] - th[2] * r[1], th[2] * r[0] - th[0] * r[2], th[0] * r[1] - th[1] * r[0])  # w dt x r
    tip = (dp[0] + R[0] * c[0] + R[1] * c[1] + R[2] * c[2], dp[1] + R[3] * c[0] + R[4] * c[1] + R[5] * c[2],
           dp[2] + R[6] * c[0] + R[7] * c[1] + R[8] * c[2])
    out_o[:6] = out_p[:6] = lin + we
    out_o[6:] = (th[0] * _DEG, th[1] * _DEG, th[2] * _DEG)
    out_p[6:] = tip
