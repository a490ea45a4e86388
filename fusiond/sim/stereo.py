"""The visual controller: two rectified cameras triangulating the stylus tip's red marker.

Geometry: a rectified pair (left camera at ``C_L``, right camera ``B`` mm along the
left camera's x axis), focal length ``f = (W / 2) / tan(hfov / 2)`` px, principal
point at the image centre.  The rig sits ``distance`` mm from the workspace centre,
at ``elevation`` above the horizon and ``azimuth`` about the south (-y) side, looking
at the centre.  Camera axes: x right, y down, z forward (optical axis).

Each frame the marker is projected into both images, each centroid coordinate gets
N(0, sigma_u) noise, and the point is triangulated::

    d = u_L - u_R,   Z = f B / d,   X = (u_L - c_x) Z / f,   Y = ((v_L + v_R) / 2 - c_y) Z / f

which gives, to first order, depth noise ``sigma_Z = Z^2 / (f B) sigma_d`` with
``sigma_d = sqrt(2) sigma_u`` and lateral noise ``Z / f sigma_u`` per image (SENSORS);
near the rig's midline the triangulated point averages the two images, so its
lateral noise is ``Z / f sigma_u / sqrt(2)``.  The
reprojection error ``e`` is the rms residual of the two image points,
``|v_L - v_R| / 2`` px.  The calibration that maps the rig frame (and the marker) to
the fusion frame and the tip is taken as exact.

Occlusions (a hand over the marker, a tilt hiding it) are a Poisson process of gaps
with durations uniform in ``occlusion_s``; a frame inside a gap, or with the marker
out of either image, is sent with ``p = nil``.
"""

from __future__ import annotations

import math

import numpy as np

from fusiond.sim.config import StereoConfig, Workspace

DEG = math.pi / 180.0


class StereoRig:
    """One stylus' visual controller with its drawn geometry and noise.

    Parameters
    ----------
    cfg : StereoConfig
        Parameters and ranges.
    workspace : Workspace
        The rig looks at its centre.
    rng : numpy.random.Generator
        Draws the session's parameters, then every noise sample and occlusion.
    randomize : bool
        Draw from the ranges (else nominal).
    """

    def __init__(self, cfg: StereoConfig, workspace: Workspace, rng: np.random.Generator, randomize: bool) -> None:
        self.cfg, self.rng = cfg, rng
        hfov = cfg.hfov_deg.draw(rng, randomize)
        self.f = 0.5 * cfg.width_px / math.tan(0.5 * hfov * DEG)  # f = (W/2) / tan(hfov/2), px
        self.cx, self.cy = 0.5 * cfg.width_px, 0.5 * cfg.height_px
        self.B = cfg.baseline_mm.draw(rng, randomize)
        dist = cfg.distance_mm.draw(rng, randomize)
        el = cfg.elevation_deg.draw(rng, randomize) * DEG
        az = cfg.azimuth_deg.draw(rng, randomize) * DEG
        self.sigma_u = cfg.centroid_px.draw(rng, randomize) if cfg.noise else 0.0
        self.latency_s = cfg.latency_ms.draw(rng, randomize) * 1e-3
        self.jitter_s = cfg.latency_jitter_ms * 1e-3
        self.occ_rate_hz = cfg.occlusions_per_min.draw(rng, randomize) / 60.0
        target = np.asarray(workspace.center, dtype=float)
        back = np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
        mid = target + dist * back
        z = -back  # optical axis, towards the workspace centre
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)  # image down
        self.R_wc = np.stack([x, y, z], axis=1)  # camera -> world (columns are the camera axes)
        self.C_L = mid - 0.5 * self.B * x
        self._gaps: list[tuple[float, float]] = []
        self._gap_horizon = 0.0
        self.params = {"f_px": self.f, "hfov_deg": hfov, "baseline_mm": self.B, "distance_mm": dist,
                       "elevation_deg": el / DEG, "azimuth_deg": az / DEG, "centroid_px": self.sigma_u,
                       "latency_ms": self.latency_s * 1e3, "occlusions_per_min": self.occ_rate_hz * 60.0,
                       "R_wc": self.R_wc.tolist(), "C_L_mm": self.C_L.tolist()}

    def depth_sigma_mm(self, Z_mm: float) -> float:
        """First-order depth noise ``Z^2 / (f B) sqrt(2) sigma_u`` (mm) at depth ``Z`` mm."""
        return Z_mm * Z_mm / (self.f * self.B) * math.sqrt(2.0) * self.sigma_u

    def lateral_sigma_mm(self, Z_mm: float) -> float:
        """First-order single-image lateral noise ``Z / f sigma_u`` (mm) at depth ``Z`` mm."""
        return Z_mm / self.f * self.sigma_u

    def to_camera(self, p_w: np.ndarray) -> np.ndarray:
        """Left-camera coordinates (mm) of world points ``p_w`` [K, 3]."""
        return (p_w - self.C_L) @ self.R_wc  # R_cw (p - C_L)

    def occluded(self, t: np.ndarray) -> np.ndarray:
        """Whether each instant ``t`` (s) lies in an occlusion gap (gaps drawn lazily, in order)."""
        t = np.asarray(t, dtype=float)
        t_max = float(t.max(initial=0.0))
        lo, hi = self.cfg.occlusion_s
        while self.occ_rate_hz > 0 and self._gap_horizon <= t_max:
            start = self._gap_horizon + self.rng.exponential(1.0 / self.occ_rate_hz)
            end = start + self.rng.uniform(lo, hi)
            self._gaps.append((start, end))
            self._gap_horizon = end
        t_min = float(t.min(initial=0.0))
        self._gaps = [g for g in self._gaps if g[1] >= t_min - 5.0] or self._gaps[-1:]
        occ = np.zeros(len(t), dtype=bool)
        for a, b in self._gaps:
            occ |= (t >= a) & (t < b)
        return occ

    def measure(self, t: np.ndarray, p_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Triangulated tip positions for frames at ``t`` (s).

        Returns
        -------
        p : ndarray [K, 3]
            Position, mm, fusion frame; NaN rows where the marker is not seen.
        e : ndarray [K]
            Reprojection error, px (NaN where not seen).
        """
        K = len(t)
        pc = self.to_camera(p_true)
        X, Y, Z = pc[:, 0], pc[:, 1], pc[:, 2]
        f, B = self.f, self.B
        uL = f * X / Z + self.cx  # u = f X / Z + c_x
        vL = f * Y / Z + self.cy
        uR = f * (X - B) / Z + self.cx  # right camera at +B along x
        vR = vL.copy()
        n = self.rng.normal(0.0, 1.0, (K, 4)) * self.sigma_u
        uL, vL, uR, vR = uL + n[:, 0], vL + n[:, 1], uR + n[:, 2], vR + n[:, 3]
        W, H = self.cfg.width_px, self.cfg.height_px
        seen = (Z > 0) & (uL >= 0) & (uL < W) & (uR >= 0) & (uR < W) & (vL >= 0) & (vL < H) & (vR >= 0) & (vR < H)
        seen &= ~self.occluded(t)
        d = uL - uR
        seen &= d > 0
        Zm = f * B / np.where(seen, d, 1.0)  # Z = f B / d
        Xm = (uL - self.cx) * Zm / f
        Ym = (0.5 * (vL + vR) - self.cy) * Zm / f
        pw = np.stack([Xm, Ym, Zm], axis=1) @ self.R_wc.T + self.C_L  # p_w = R_wc p_c + C_L
        e = 0.5 * np.abs(vL - vR)  # rms reprojection residual over the two image points, px
        pw[~seen] = np.nan
        e = np.where(seen, e, np.nan)
        return pw, e

    def latencies(self, K: int) -> np.ndarray:
        """Exposure -> send delays (s) for ``K`` frames: N(latency, jitter), at least half the mean."""
        return np.maximum(0.5 * self.latency_s, self.latency_s + self.rng.normal(0.0, self.jitter_s, K))
