import cv2
import numpy as np
import pytest

from stereo.markers import MarkerDetectorConfig, detect_markers, red_mask
from stereo.synthetic import SS


def _disc_image(centres, radius, hsv_color, size=(240, 320)):
    """Super-sampled anti-aliased discs of one HSV colour on grey, area-averaged down."""
    h, w = size
    big = np.full((h * SS, w * SS, 3), 90, np.uint8)
    bgr = cv2.cvtColor(np.uint8([[hsv_color]]), cv2.COLOR_HSV2BGR)[0, 0].tolist()
    for u, v in centres:
        c = (int(round((u * SS + (SS - 1) / 2) * 16)), int(round((v * SS + (SS - 1) / 2) * 16)))
        cv2.circle(big, c, int(round(radius * SS * 16)), bgr, -1, cv2.LINE_AA, shift=4)
    return cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)


def test_disc_centroid_is_subpixel_accurate():
    rng = np.random.default_rng(3)
    centres = rng.uniform([30, 30], [290, 210], size=(20, 2))
    errs = []
    for c in centres:
        blobs = detect_markers(_disc_image([c], 6.0, (178, 230, 220)))
        assert len(blobs) == 1
        errs.append(np.hypot(blobs[0].u - c[0], blobs[0].v - c[1]))
    assert max(errs) < 0.1  # px


@pytest.mark.parametrize("hue", [0, 5, 10, 170, 175, 179])
def test_both_red_hue_ranges_are_detected(hue):
    blobs = detect_markers(_disc_image([(100.3, 80.7)], 8.0, (hue, 220, 220)))
    assert len(blobs) == 1
    assert blobs[0].circularity > 0.85


@pytest.mark.parametrize("hsv", [(20, 220, 220), (90, 220, 220), (160, 220, 220), (0, 60, 220), (175, 220, 60)])
def test_orange_green_magenta_pale_and_dark_reds_are_not_markers(hsv):
    assert detect_markers(_disc_image([(100.0, 80.0)], 8.0, hsv)) == []


def test_specks_and_bars_are_rejected_by_area_and_circularity():
    img = np.full((240, 320, 3), 90, np.uint8)
    cv2.circle(img, (50, 50), 1, (20, 20, 230), -1)  # speck, area < 12 px^2
    cv2.line(img, (100, 100), (160, 110), (20, 20, 230), 4)  # bar, circularity ~0.2
    cv2.circle(img, (250, 180), 9, (20, 20, 230), -1, cv2.LINE_AA)  # the one marker
    blobs = detect_markers(img)
    assert len(blobs) == 1
    assert abs(blobs[0].u - 250) < 0.3 and abs(blobs[0].v - 180) < 0.3


def test_red_mask_union_covers_the_hue_wraparound():
    hsv = np.uint8([[[0, 200, 200], [10, 200, 200], [11, 200, 200], [169, 200, 200], [170, 200, 200], [179, 200, 200]]])
    mask = red_mask(cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR))
    assert mask[0].tolist() == [255, 255, 0, 0, 255, 255]


def test_bad_detector_config_names_the_fields():
    with pytest.raises(ValueError, match="hue_low_max"):
        MarkerDetectorConfig(hue_low_max=175)
    with pytest.raises(ValueError, match="needs an HxWx3 uint8"):
        detect_markers(np.zeros((10, 10), np.uint8))


def test_disc_cut_by_the_image_edge_is_dropped():
    img = _disc_image([(2.0, 120.0), (160.0, 120.0)], 8.0, (178, 230, 220))
    blobs = detect_markers(img)
    assert len(blobs) == 1 and abs(blobs[0].u - 160.0) < 0.1


def _whole_image_recipe(bgr, cfg=MarkerDetectorConfig()):
    """The module docstring's recipe done the plain way: morphology on the whole image, one canvas per blob."""
    import math

    raw = red_mask(bgr, cfg)
    k = lambda n: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (n, n))  # noqa: E731
    mask = cv2.morphologyEx(cv2.morphologyEx(raw, cv2.MORPH_OPEN, k(cfg.open_px)), cv2.MORPH_CLOSE, k(cfg.close_px))
    h, w = raw.shape
    out = []
    for c in cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0]:
        area, perim = cv2.contourArea(c), cv2.arcLength(c, True)
        if not cfg.min_area_px <= area <= cfg.max_area_px or perim <= 0:
            continue
        circ = 4 * math.pi * area / perim**2
        x, y, bw, bh = cv2.boundingRect(c)
        b = cfg.border_px
        if circ < cfg.min_circularity or x < b or y < b or x + bw > w - b or y + bh > h - b:
            continue
        x0, y0, x1, y1 = max(x - 1, 0), max(y - 1, 0), min(x + bw + 1, w), min(y + bh + 1, h)
        region = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.drawContours(region, [c - np.array([x0, y0])], -1, 255, thickness=cv2.FILLED)
        m = cv2.moments(cv2.bitwise_and(raw[y0:y1, x0:x1], cv2.dilate(region, k(3))), binaryImage=True)
        out.append((x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"], area, min(circ, 1.0)))
    return sorted(out, key=lambda t: -t[2])[: cfg.max_blobs]


def test_detector_equals_the_whole_image_recipe_with_clutter_and_touching_blobs():
    rng = np.random.default_rng(11)
    for trial in range(6):
        centres = rng.uniform([20, 20], [300, 220], size=(6, 2))
        # a diagonal pair 17 px apart: not merged by the closing, but their region boxes overlap
        img = _disc_image(list(centres) + [(centres[0][0] + 12.0, centres[0][1] + 12.0)], 6.0, (178, 230, 220))
        specks = rng.uniform([0, 0], [320, 240], size=(40, 2)).astype(int)  # single red pixels and 3x3 dots
        for k, (u, v) in enumerate(specks):
            img[v:v + 1 + 2 * (k % 2), u:u + 1 + 2 * (k % 2)] = (0, 0, 230)
        want = _whole_image_recipe(img)
        got = [(b.u, b.v, b.area, b.circularity) for b in detect_markers(img)]
        assert len(got) == len(want) >= 3, trial
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_a_window_finds_the_blobs_inside_it_in_full_image_px():
    img = _disc_image([(60.3, 50.2), (150.7, 130.1), (250.2, 200.6)], 7.0, (178, 230, 220))
    whole = detect_markers(img)
    x0, y0, x1, y1 = 120, 90, 200, 170
    win = detect_markers(img[y0:y1, x0:x1], origin=(x0, y0))
    assert len(win) == 1
    inside = [b for b in whole if x0 < b.u < x1 and y0 < b.v < y1]
    assert len(inside) == 1
    assert abs(win[0].u - inside[0].u) < 1e-9 and abs(win[0].v - inside[0].v) < 1e-9
