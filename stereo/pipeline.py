"""One stereo frame pair -> one tip measurement (fusion frame, mm).

detect (each image) -> gated epipolar candidates (and marker size, when the
stylus file gives the diameter) -> candidate matchings -> rig -> ENU ->
stylus fit (most markers, lowest score) -> time gate -> reprojection error.
The choice among matchings is made by the stylus model, which resolves
markers that share an epipolar line.

False fixes
-----------
Any two red blobs whose distance equals one of the stylus's marker gaps fit
the two-marker model exactly, so geometry alone cannot tell two markers from
two red objects.  The controller therefore keeps a *track* (last accepted tip
and axis, and when):

* not tracking (start, or nothing accepted for ``timeout_s``): a fix needs
  ``acquire_min_markers`` markers (3: the unequal gaps of three collinear
  markers are not matched by chance); fewer is reported as ``"unconfirmed"``;
* tracking: a fit is accepted only when its tip lies within
  ``max_speed_mm_s * dt + margin_mm`` of the last tip and its axis turned by
  at most ``max_rate_deg_s * dt + margin_deg`` (``dt`` since the last accepted
  fix); anything else is a jump the stylus cannot make and is reported as
  ``"jump"``.  The last axis, not the up hint, settles the two-marker ends.

Search window
-------------
While tracking, the markers are looked for only in a window of each image:
the bounding box of the markers predicted at ``t`` (last tip moved by its last
velocity, last axis), padded by ``window_mm`` at the markers' depth.  When the
window gives no fix the whole frame is searched in the same call, so a fast
move costs time, never a fix.  Blobs cut by the window's edge are dropped by
the detector like blobs cut by the image edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stereo.calibration import StereoCalibration
from stereo.markers import Blob, MarkerDetectorConfig, detect_markers
from stereo.stylus import StylusFit, fit_stylus
from stereo.triangulate import TriangulationConfig, candidate_pairs, matchings, project


@dataclass(frozen=True)
class TrackingConfig:
    """Consistency in time of the accepted fixes (see the module docstring).

    Parameters
    ----------
    max_speed_mm_s : float
        Fastest tip speed accepted between two fixes, mm/s.
    margin_mm : float
        Added to the speed bound (measurement noise), mm.
    max_rate_deg_s : float
        Fastest turn of the stylus axis accepted, deg/s.
    margin_deg : float
        Added to the turn bound, deg.
    timeout_s : float
        With no accepted fix for this long the track is lost, s.
    acquire_min_markers : int
        Markers a fix needs when there is no track.
    frame_period_s : float
        Time between frame pairs assumed when :meth:`VisualController.process` gets no ``t_us``, s.
    """

    max_speed_mm_s: float = 1000.0
    margin_mm: float = 5.0
    max_rate_deg_s: float = 720.0
    margin_deg: float = 10.0
    timeout_s: float = 0.2
    acquire_min_markers: int = 3
    frame_period_s: float = 0.05

    def __post_init__(self) -> None:
        for key in ("max_speed_mm_s", "max_rate_deg_s", "timeout_s", "frame_period_s"):
            if not getattr(self, key) > 0:
                raise ValueError(f"TrackingConfig.{key} must be > 0, got {getattr(self, key)}")
        if self.acquire_min_markers < 2:
            raise ValueError(f"TrackingConfig.acquire_min_markers must be >= 2, got {self.acquire_min_markers}")


@dataclass(frozen=True)
class Track:
    """The last accepted fix: tip (ENU, mm), unit axis, controller time (µs)."""

    tip: np.ndarray
    axis: np.ndarray
    t_us: int
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # mm/s, from the last two fixes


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
    tracking : TrackingConfig or None
        Time-consistency gate; None makes every frame pair independent (no
        protection against two red objects spaced like two markers).
    size_tolerance : float
        With ``stylus.marker_diameter_mm`` set, a blob's radius ``sqrt(A / pi)``
        may differ from ``f d / (2 z)`` by this factor either way.
    window_mm : float or None
        Padding of the search window around the predicted markers, mm; None
        always searches the whole frame.
    """

    detector: MarkerDetectorConfig = field(default_factory=MarkerDetectorConfig)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    max_fit_rms_mm: float = 2.0
    hint_weight_mm: float = 1.0
    max_reprojection_px: float = 3.0
    min_markers: int = 2
    tracking: TrackingConfig | None = field(default_factory=TrackingConfig)
    size_tolerance: float = 1.6
    window_mm: float | None = 40.0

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
        ``"no_fit"``, ``"unconfirmed"``, ``"jump"``, ``"reprojection"``).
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
    tracked: bool = False
    windowed: bool = False


def _detect_in(img: np.ndarray, box: tuple[int, int, int, int], det: MarkerDetectorConfig) -> list[Blob]:
    """Blobs found in ``img[y0:y1, x0:x1]``, in full-image px."""
    x0, y0, x1, y1 = box
    return detect_markers(img[y0:y1, x0:x1], det, origin=(x0, y0))


class VisualController:
    """Frame-pair pipeline over a :class:`StereoCalibration`, with the track that gates fixes in time."""

    def __init__(self, calib: StereoCalibration, cfg: VisualControllerConfig = VisualControllerConfig()) -> None:
        self.calib = calib
        self.cfg = cfg
        self.track: Track | None = None
        self._t_us = 0  # synthetic clock when process() gets no time
        self._F = calib.fundamental()
        self._offsets = np.asarray(calib.stylus.marker_offsets_mm, float)
        self._fx = (float(calib.left.K[0, 0]), float(calib.right.K[0, 0]))

    def reset(self) -> None:
        """Forget the track (the next fix must be acquired again)."""
        self.track = None

    def _tracking(self, t_us: int) -> Track | None:
        tc = self.cfg.tracking
        if tc is None or self.track is None:
            return None
        if t_us - self.track.t_us > tc.timeout_s * 1e6 or t_us < self.track.t_us:
            self.track = None  # lost (or the clock went back)
        return self.track

    def _size_ok(self, cands, bl: list[Blob], br: list[Blob]) -> np.ndarray:
        """Per candidate pair: do both blobs have the size a marker has at that depth?"""
        dia = self.calib.stylus.marker_diameter_mm
        X = cands.points
        if dia is None or len(X) == 0:
            return np.ones(len(X), bool)
        z_l = X[:, 2]
        z_r = X @ self.calib.R[2] + self.calib.T[2]
        al = np.array([bl[i].area for i, _ in cands.pairs])
        ar = np.array([br[j].area for _, j in cands.pairs])
        tol = self.cfg.size_tolerance
        ok = np.ones(len(X), bool)
        for area, z, K in ((al, z_l, self.calib.left.K), (ar, z_r, self.calib.right.K)):
            expect = K[0, 0] * dia / (2.0 * z)  # r = f d / (2 z), px
            seen = np.sqrt(area / math.pi)  # r = sqrt(A / pi), px
            ok &= (seen <= tol * expect) & (seen * tol >= expect)
        return ok

    def process(self, left: np.ndarray, right: np.ndarray, t_us: int | None = None) -> Measurement:
        """Measure the tip in one frame pair (BGR uint8 images).

        Parameters
        ----------
        left, right : numpy.ndarray
            The two images, taken at (nearly) the same instant.
        t_us : int, optional
            Their capture time on the controller clock, µs; without it frames
            are taken to be ``tracking.frame_period_s`` apart.
        """
        cfg, calib = self.cfg, self.calib
        if t_us is None:
            t_us = self._t_us + int(round((cfg.tracking.frame_period_s if cfg.tracking else 0.05) * 1e6))
        self._t_us = t_us
        track = self._tracking(t_us)
        m = None
        windows = self._windows(track, t_us, left.shape) if track is not None and cfg.window_mm else None
        if windows is not None:
            bl = _detect_in(left, windows[0], cfg.detector)
            br = _detect_in(right, windows[1], cfg.detector)
            m = self._measure(bl, br, track, t_us, windowed=True)
            if m.p is None:
                m = None  # lost in the window: search the whole frame
        if m is None:
            bl, br = detect_markers(left, cfg.detector), detect_markers(right, cfg.detector)
            m = self._measure(bl, br, track, t_us)
        if m.p is not None and cfg.tracking is not None:
            v = np.zeros(3)
            if track is not None and t_us > track.t_us:
                v = (m.p - track.tip) / ((t_us - track.t_us) * 1e-6)  # v = (p - p_last) / dt
            self.track = Track(m.p.copy(), m.fit.axis.copy(), t_us, v)
        return m

    def _windows(self, track: Track, t_us: int, shape: tuple) -> tuple[tuple, tuple] | None:
        """Search boxes ``(x0, y0, x1, y1)`` in px for both images, or None for the whole frames."""
        calib = self.calib
        dt = (t_us - track.t_us) * 1e-6
        tip = track.tip + track.velocity * dt  # predicted tip, ENU mm
        X = calib.rig_to_enu.to_rig(tip + self._offsets[:, None] * track.axis)  # predicted markers, rig mm
        z_r = X @ calib.R[2] + calib.T[2]
        zmin = (float(X[:, 2].min()), float(z_r.min()))
        if min(zmin) <= 1.0:
            return None
        h, w = shape[:2]
        out = []
        for cam, p, depth in zip((calib.left, calib.right), project(calib, X), zmin):
            pad = self._fx[cam is calib.right] * self.cfg.window_mm / depth + 4.0  # px = f mm / z
            u, v = p[:, 0].tolist(), p[:, 1].tolist()
            x0, y0 = max(math.floor(min(u) - pad), 0), max(math.floor(min(v) - pad), 0)
            x1, y1 = min(math.ceil(max(u) + pad), w), min(math.ceil(max(v) + pad), h)
            if x1 - x0 < 8 or y1 - y0 < 8:
                return None  # predicted out of view
            out.append((x0, y0, x1, y1))
        if sum((b[2] - b[0]) * (b[3] - b[1]) for b in out) > 1.2 * w * h:
            return None  # windows cover most of the frames anyway
        return out[0], out[1]

    def _gate(self, track: Track | None, t_us: int, refused: list[int]):
        tc = self.cfg.tracking
        if tc is None:
            return None
        if track is None:
            def acquire(fit: StylusFit) -> bool:
                ok = len(fit.used) >= tc.acquire_min_markers
                refused[0] += not ok
                return ok
            return acquire
        dt = (t_us - track.t_us) * 1e-6
        reach = tc.max_speed_mm_s * dt + tc.margin_mm  # |p - p_last| <= v_max dt + margin
        turn = math.radians(tc.max_rate_deg_s * dt + tc.margin_deg)
        cos_turn = math.cos(min(turn, math.pi))

        def follow(fit: StylusFit) -> bool:
            dp = fit.tip - track.tip
            ok = float(dp @ dp) <= reach * reach and float(fit.axis @ track.axis) >= cos_turn  # |dp| <= reach
            refused[1] += not ok
            return ok
        return follow

    def _measure(
        self, bl: list[Blob], br: list[Blob], track: Track | None, t_us: int, windowed: bool = False
    ) -> Measurement:
        cfg, calib = self.cfg, self.calib
        tracked = track is not None
        if len(bl) < cfg.min_markers or len(br) < cfg.min_markers:
            return Measurement(None, None, 0, "no_blobs", bl, br, tracked=tracked)
        uvl = np.array([[b.u, b.v] for b in bl])
        uvr = np.array([[b.u, b.v] for b in br])
        cands = candidate_pairs(calib, uvl, uvr, cfg.triangulation, F=self._F)
        size_ok = self._size_ok(cands, bl, br)
        if not size_ok.all():
            keep = np.nonzero(size_ok)[0]
            cands = type(cands)([cands.pairs[k] for k in keep], cands.points[keep], cands.dist_px[keep])
        sets = matchings(cands, cfg.triangulation.max_matchings)
        if not sets or len(sets[0]) < cfg.min_markers:
            return Measurement(None, None, 0, "no_match", bl, br, tracked=tracked)
        pts_enu = calib.rig_to_enu.apply(cands.points)
        refused = [0, 0]  # [too few markers to acquire, jumps]
        accept = self._gate(track, t_us, refused)
        hint = None if track is None else track.axis
        best: tuple[StylusFit, list[int]] | None = None
        for ks in sets:
            if len(ks) < cfg.min_markers or (best is not None and len(ks) < len(best[0].used)):
                continue
            fit = fit_stylus(pts_enu[ks], calib.stylus, cfg.max_fit_rms_mm, cfg.hint_weight_mm, hint, accept)
            if fit is None or len(fit.used) < cfg.min_markers:
                continue
            if best is None or len(fit.used) > len(best[0].used) or (
                len(fit.used) == len(best[0].used) and fit.score < best[0].score
            ):
                best = (fit, ks)
        if best is None:
            reason = "jump" if refused[1] else "unconfirmed" if refused[0] else "no_fit"
            return Measurement(None, None, 0, reason, bl, br, tracked=tracked)
        fit, ks = best
        used_pairs = [cands.pairs[ks[i]] for i in fit.used]
        # reproject the model markers (on the fitted line) into both images
        X_enu = fit.marker_positions(calib.stylus)
        X_rig = calib.rig_to_enu.to_rig(X_enu)  # p_rig = R^T (p_enu - t)
        pl, pr = project(calib, X_rig)
        ss = 0.0
        for (i, j), (ul, vl), (ur, vr) in zip(used_pairs, pl.tolist(), pr.tolist()):
            ss += (ul - bl[i].u) ** 2 + (vl - bl[i].v) ** 2 + (ur - br[j].u) ** 2 + (vr - br[j].v) ** 2
        e = math.sqrt(ss / (2 * len(used_pairs)))  # RMS over the 2n points
        if e > cfg.max_reprojection_px:
            return Measurement(None, e, 0, "reprojection", bl, br, fit, tracked)
        return Measurement(fit.tip.copy(), e, len(fit.used), "ok", bl, br, fit, tracked, windowed)
