"""Red marker detection in one BGR image.

Red sits at both ends of OpenCV's hue circle (H in 0..179), so the mask is the
union of two ranges, ``H <= 10`` and ``H >= 170``, with saturation and value
above about 100 to reject skin, wood and grey clutter.  The mask is opened
(removes specks) and closed (fills highlights), its outer contours are
filtered by area and circularity ``4 pi A / P^2`` (1 for a disc), and each
kept blob's centroid is the first-order image moment of the *unfiltered* mask
inside the contour, which keeps the anti-aliased edge pixels and gives
sub-pixel precision (typically 0.05-0.2 px for a disc of radius 5-15 px).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class MarkerDetectorConfig:
    """Thresholds of the red-marker detector.

    Parameters
    ----------
    hue_low_max : int
        Upper end of the low red hue range ``[0, hue_low_max]`` (OpenCV H, 0..179).
    hue_high_min : int
        Lower end of the high red hue range ``[hue_high_min, 179]``.
    sat_min, val_min : int
        Minimum saturation and value (0..255).
    open_px, close_px : int
        Sizes of the elliptical opening and closing kernels, px (0 disables).
    min_area_px, max_area_px : float
        Accepted blob area, px^2.
    min_circularity : float
        Minimum ``4 pi A / P^2`` (a disc is 1, a 4:1 bar about 0.5).
    max_blobs : int
        At most this many blobs are returned (largest first).
    border_px : int
        Blobs whose bounding box comes this close to the image edge are
        dropped: a disc cut by the edge has a biased centroid.
    """

    hue_low_max: int = 10
    hue_high_min: int = 170
    sat_min: int = 100
    val_min: int = 100
    open_px: int = 3
    close_px: int = 5
    min_area_px: float = 12.0
    max_area_px: float = 40000.0
    min_circularity: float = 0.65
    max_blobs: int = 12
    border_px: int = 1

    def __post_init__(self) -> None:
        if not 0 <= self.hue_low_max < self.hue_high_min <= 179:
            raise ValueError(
                f"MarkerDetectorConfig: need 0 <= hue_low_max < hue_high_min <= 179, "
                f"got {self.hue_low_max}, {self.hue_high_min}"
            )
        if not 0.0 < self.min_circularity <= 1.0:
            raise ValueError(f"MarkerDetectorConfig.min_circularity must be in (0, 1], got {self.min_circularity}")
        if self.min_area_px <= 0 or self.max_area_px <= self.min_area_px:
            raise ValueError("MarkerDetectorConfig: need 0 < min_area_px < max_area_px")


@dataclass(frozen=True)
class Blob:
    """One detected marker.

    Parameters
    ----------
    u, v : float
        Sub-pixel centroid, px (u right, v down; pixel centres at integers).
    area : float
        Contour area, px^2.
    circularity : float
        ``4 pi A / P^2``.
    """

    u: float
    v: float
    area: float
    circularity: float


def red_mask(bgr: np.ndarray, cfg: MarkerDetectorConfig = MarkerDetectorConfig()) -> np.ndarray:
    """Binary mask (uint8 0/255) of red pixels: ``H in [0, h1] or [h2, 179]``, ``S >= s0``, ``V >= v0``."""
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"detect_markers needs an HxWx3 uint8 BGR image, got {bgr.shape} {bgr.dtype}")
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    lo1, hi1, lo2, hi2 = _bounds(cfg.hue_low_max, cfg.hue_high_min, cfg.sat_min, cfg.val_min)
    return cv2.bitwise_or(cv2.inRange(hsv, lo1, hi1), cv2.inRange(hsv, lo2, hi2))


@functools.lru_cache(maxsize=8)
def _bounds(h1: int, h2: int, s0: int, v0: int) -> tuple[np.ndarray, ...]:
    u8 = lambda *x: np.array(x, np.uint8)  # noqa: E731
    return u8(0, s0, v0), u8(h1, 255, 255), u8(h2, s0, v0), u8(179, 255, 255)


@functools.lru_cache(maxsize=8)
def _kernel(size: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def detect_markers(
    bgr: np.ndarray, cfg: MarkerDetectorConfig = MarkerDetectorConfig(), origin: tuple[int, int] = (0, 0)
) -> list[Blob]:
    """Find red, roughly circular blobs in a BGR image.

    Parameters
    ----------
    bgr : numpy.ndarray
        HxWx3 uint8 image in OpenCV's BGR order (a view into a larger image is fine).
    cfg : MarkerDetectorConfig
        Thresholds.
    origin : tuple of int
        ``(x0, y0)``, px: where ``bgr``'s pixel (0, 0) sits in the full image
        (a search window); added to the returned centroids.

    Returns
    -------
    list of Blob
        Largest first, at most ``cfg.max_blobs``; centroids in full-image px.

    Notes
    -----
    The result is that of the whole-image recipe in the module docstring, computed
    with less work: the opening and closing run only on the red pixels' bounding
    box padded by ``pad = open_px + close_px + 2`` px (beyond the morphology's reach,
    ``open_px // 2 + 2 (close_px // 2)`` px, so nothing outside the box can change
    inside it), and the centroid regions of all kept blobs are drawn and dilated on
    one canvas.  A blob whose region box meets another kept blob's box gets its
    own canvas, as before, so a neighbour never enters its centroid.
    """
    raw = red_mask(bgr, cfg)
    h, w = raw.shape
    rx, ry, rw, rh = cv2.boundingRect(raw)  # bounding box of the red pixels
    if rw == 0:
        return []
    pad = cfg.open_px + cfg.close_px + 2
    cx0, cy0 = max(rx - pad, 0), max(ry - pad, 0)
    cx1, cy1 = min(rx + rw + pad, w), min(ry + rh + pad, h)
    raw_c = raw[cy0:cy1, cx0:cx1]
    mask = raw_c
    if cfg.open_px > 0:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _kernel(cfg.open_px))
    if cfg.close_px > 0:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _kernel(cfg.close_px))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)  # crop coordinates
    kept = []  # (contour, area, circularity, region box in crop px)
    b = cfg.border_px
    for c in contours:
        area = cv2.contourArea(c)
        if area < cfg.min_area_px or area > cfg.max_area_px:
            continue
        perim = cv2.arcLength(c, True)
        if perim <= 0.0:
            continue
        circ = 4.0 * math.pi * area / (perim * perim)  # 4 pi A / P^2
        if circ < cfg.min_circularity:
            continue
        x, y, bw, bh = cv2.boundingRect(c)
        x += cx0
        y += cy0  # image (window) px
        if x < b or y < b or x + bw > w - b or y + bh > h - b:
            continue
        # one pixel of margin keeps the anti-aliased rim the opening may have eaten
        box = (max(x - 1, 0) - cx0, max(y - 1, 0) - cy0, min(x + bw + 1, w) - cx0, min(y + bh + 1, h) - cy0)
        kept.append((c, area, circ, box))
    if not kept:
        return []
    canvas = np.zeros_like(raw_c)
    cv2.drawContours(canvas, [k[0] for k in kept], -1, 255, thickness=cv2.FILLED)
    roi_all = cv2.bitwise_and(raw_c, cv2.dilate(canvas, _kernel(3)))
    ox, oy = origin[0] + cx0, origin[1] + cy0
    blobs: list[Blob] = []
    for n, (c, area, circ, (x0, y0, x1, y1)) in enumerate(kept):
        alone = all(
            x1 <= q[0] or q[2] <= x0 or y1 <= q[1] or q[3] <= y0 for m, (_, _, _, q) in enumerate(kept) if m != n
        )
        if alone:
            roi = roi_all[y0:y1, x0:x1]
        else:  # a neighbour's region reaches into this box: this blob's region alone
            region = np.zeros((y1 - y0, x1 - x0), np.uint8)
            cv2.drawContours(region, [c], -1, 255, thickness=cv2.FILLED, offset=(-x0, -y0))
            roi = cv2.bitwise_and(raw_c[y0:y1, x0:x1], cv2.dilate(region, _kernel(3)))
        m = cv2.moments(roi, binaryImage=True)
        if m["m00"] <= 0.0:
            continue
        u = ox + x0 + m["m10"] / m["m00"]  # u = sum(x) / N
        v = oy + y0 + m["m01"] / m["m00"]  # v = sum(y) / N
        blobs.append(Blob(float(u), float(v), float(area), float(min(circ, 1.0))))
    blobs.sort(key=lambda b: -b.area)
    return blobs[: cfg.max_blobs]
