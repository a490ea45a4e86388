"""One stereo frame pair -> one tip measurement (fusion frame, mm).

detect (each image) -> gated epipolar candidates -> candidate matchings ->
rig -> ENU -> stylus fit (most markers, lowest score) -> reprojection error.
The choice among matchings is made by the stylus model, which resolves
markers that share an epipolar line.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stereo.calibration import StereoCalibration
from stereo.markers import Blob, MarkerDetectorConfig, detect_markers
from stereo.stylus import StylusFit, fit_stylus
from stereo.triangulate import TriangulationConfig, candidate_pairs, matchings, project


@dataclass(frozen=True)
class VisualControllerConfig:
    """Parameters of the frame pipeline.

    Parameters
    ----------
    detector : MarkerDetectorConfig
        Blob detection thresholds.
    triangulation : TriangulationConfig
        Epipolar gate and depth range.
    max_fit_rms_mm : float
        Stylus line-fit residual gate, mm.
    hint_weight_mm : float
        Weight of the up hint when the ends are ambiguous, mm.
    max_reprojection_px : float
        A fit whose RMS reprojection error exceeds this is reported as not seen, px.
    min_markers : int
        Fewer markers fitted means "not seen" (at least 2: two points fix an axis).
    """

    detector: MarkerDetectorConfig = field(default_factory=MarkerDetectorConfig)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    max_fit_rms_mm: float = 2.0
    hint_weight_mm: float = 1.0
    max_reprojection_px: float = 3.0
    min_markers: int = 2

    def __post_init__(self) -> None:
        if self.min_markers < 2:
            raise ValueError(f"VisualControllerConfig.min_markers must be >= 2 (two markers fix the axis), got {self.min_markers}")


@dataclass(frozen=True)
class Measurement:
    """Result of one frame pair.

    Parameters
    ----------
    p : numpy.ndarray or None
        Tip in the fusion frame (ENU), mm; None when not seen.
    e : float or None
        RMS reprojection error of the fitted markers over both images, px.
    n : int
        Markers used (0 when not seen).
    reason : str
        ``"ok"`` or why there is no position (``"no_blobs"``, ``"no_match"``,
        ``"no_fit"``, ``"reprojection"``).
    left, right : list of Blob
        Detections (for display and debugging).
    fit : StylusFit or None
        The stylus fit (ENU).
    """

    p: np.ndarray | None
    e: float | None
    n: int
    reason: str
    left: list[Blob]
    right: list[Blob]
    fit: StylusFit | None = None


class VisualController:
    """Stateless per-frame pipeline over a :class:`StereoCalibration`."""

    def __init__(self, calib: StereoCalibration, cfg: VisualControllerConfig = VisualControllerConfig()) -> None:
        self.calib = calib
        self.cfg = cfg

    def process(self, left: np.ndarray, right: np.ndarray) -> Measurement:
        """Measure the tip in one synchronised frame pair (BGR uint8 images)."""
        cfg, calib = self.cfg, self.calib
        bl, br = detect_markers(left, cfg.detector), detect_markers(right, cfg.detector)
        if len(bl) < cfg.min_markers or len(br) < cfg.min_markers:
            return Measurement(None, None, 0, "no_blobs", bl, br)
        uvl = np.array([[b.u, b.v] for b in bl])
        uvr = np.array([[b.u, b.v] for b in br])
        cands = candidate_pairs(calib, uvl, uvr, cfg.triangulation)
        sets = matchings(cands, cfg.triangulation.max_matchings)
        if not sets or len(sets[0]) < cfg.min_markers:
            return Measurement(None, None, 0, "no_match", bl, br)
        pts_enu = calib.rig_to_enu.apply(cands.points)
        best: tuple[StylusFit, list[int]] | None = None
        for ks in sets:
            if len(ks) < cfg.min_markers or (best is not None and len(ks) < len(best[0].used)):
                continue
            fit = fit_stylus(pts_enu[ks], calib.stylus, cfg.max_fit_rms_mm, cfg.hint_weight_mm)
            if fit is None or len(fit.used) < cfg.min_markers:
                continue
            if best is None or len(fit.used) > len(best[0].used) or (
                len(fit.used) == len(best[0].used) and fit.score < best[0].score
            ):
                best = (fit, ks)
        if best is None:
            return Measurement(None, None, 0, "no_fit", bl, br)
        fit, ks = best
        used_pairs = [cands.pairs[ks[i]] for i in fit.used]
        # reproject the model markers (on the fitted line) into both images
        X_enu = fit.marker_positions(calib.stylus)
        X_rig = (X_enu - calib.rig_to_enu.t_mm) @ calib.rig_to_enu.R  # p_rig = R^T (p_enu - t)
        pl, pr = project(calib, X_rig)
        dl = pl - uvl[[i for i, _ in used_pairs]]
        dr = pr - uvr[[j for _, j in used_pairs]]
        e = float(np.sqrt(np.concatenate([(dl**2).sum(1), (dr**2).sum(1)]).mean()))  # RMS over 2n points
        if e > cfg.max_reprojection_px:
            return Measurement(None, e, 0, "reprojection", bl, br, fit)
        return Measurement(fit.tip.copy(), e, len(fit.used), "ok", bl, br, fit)
