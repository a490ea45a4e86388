"""End-to-end: synthetic stereo pairs of red markers -> tip position."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stereo.calibration import RigToEnu, StylusGeometry
from stereo.pipeline import VisualController, VisualControllerConfig
from stereo.synthetic import distractor_pair, render_markers
from stereo.triangulate import project

from .conftest import stylus_points

TIP_BOUND_MM = 1.0  # 640x480, f 554 px, B 150 mm, tip at 300-500 mm, markers 30/55/100 mm from the tip


def _random_pose(rng, calib):
    """A tip at 300-500 mm with the markers above it, all markers well inside both images."""
    w, h = calib.image_size
    while True:
        tip_rig = np.array([75.0, 20.0, 400.0]) + rng.uniform([-60, -40, -100], [60, 40, 100])
        axis_rig = rng.normal(size=3)
        axis_rig[1] = -abs(axis_rig[1]) - 1.0  # markers above the tip: -y is up in the camera
        axis_rig /= np.linalg.norm(axis_rig)
        uv = np.vstack(project(calib, stylus_points(tip_rig, axis_rig, calib.stylus.marker_offsets_mm)))
        if uv.min() > 20 and uv[:, 0].max() < w - 20 and uv[:, 1].max() < h - 20:
            return tip_rig, axis_rig


def _camera_up_calib(rig):
    # rig frame -> ENU: camera x -> east, camera z (forward) -> north, camera -y -> up
    R = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    return rig.calibration().with_rig_to_enu(RigToEnu(R, np.array([10.0, -400.0, 250.0])))


def test_tip_from_cluttered_synthetic_pairs_is_within_bound(rig):
    calib = _camera_up_calib(rig)
    rng = np.random.default_rng(7)
    errors = []
    for k in range(8):
        tip_rig, axis = _random_pose(rng, calib)
        left, right = render_markers(calib, stylus_points(tip_rig, axis, calib.stylus.marker_offsets_mm), seed=k)
        m = VisualController(calib).process(left, right)  # independent poses: no track between them
        assert m.reason == "ok" and m.n == 3
        assert 0.0 <= m.e < 0.5  # px
        errors.append(np.linalg.norm(m.p - calib.rig_to_enu.apply(tip_rig)))
    assert max(errors) < TIP_BOUND_MM
    assert np.median(errors) < 0.5 * TIP_BOUND_MM


def test_tip_is_reported_in_the_fusion_frame(rig):
    R = Rotation.from_euler("zyx", [30, -10, 5], degrees=True).as_matrix()
    t = np.array([100.0, -50.0, 20.0])
    base = rig.calibration()
    tip_rig, axis = np.array([70.0, 10.0, 380.0]), np.array([0.2, -1.0, -0.1])
    pts = stylus_points(tip_rig, axis, base.stylus.marker_offsets_mm)
    left, right = render_markers(base, pts, seed=1)
    hint = tuple(R @ (-np.array([0.0, 1.0, 0.0])))  # camera up, expressed in ENU
    calib = base.with_rig_to_enu(RigToEnu(R, t)).with_stylus(StylusGeometry(base.stylus.marker_offsets_mm, hint))
    m = VisualController(calib).process(left, right)
    assert np.linalg.norm(m.p - (R @ tip_rig + t)) < TIP_BOUND_MM


def test_markers_on_one_epipolar_line_are_matched_by_the_stylus_model(rig):
    calib = _camera_up_calib(rig)
    tip_rig = np.array([20.0, 0.0, 420.0])
    axis = np.array([1.0, 0.0, 0.0])  # parallel to the baseline: all three markers on one image row
    pts = stylus_points(tip_rig, axis, calib.stylus.marker_offsets_mm)
    left, right = render_markers(calib, pts, seed=2)
    uvl, uvr = project(calib, pts)
    assert np.ptp(uvl[:, 1]) < 3.0 and np.ptp(uvr[:, 1]) < 3.0  # the ambiguity is real
    m = VisualController(calib).process(left, right)
    assert m.n == 3
    assert np.linalg.norm(m.p - calib.rig_to_enu.apply(tip_rig)) < TIP_BOUND_MM


def test_unequal_spacing_finds_the_tip_even_against_the_up_hint(rig):
    calib = _camera_up_calib(rig)
    tip_rig = np.array([60.0, -60.0, 420.0])
    axis = np.array([0.1, 1.0, 0.2])  # held upside down: markers below the tip
    left, right = render_markers(calib, stylus_points(tip_rig, axis, calib.stylus.marker_offsets_mm), seed=3)
    m = VisualController(calib).process(left, right)
    assert m.n == 3
    assert np.linalg.norm(m.p - calib.rig_to_enu.apply(tip_rig)) < TIP_BOUND_MM


def test_one_occluded_marker_leaves_a_two_marker_fix_once_tracking(rig):
    calib = _camera_up_calib(rig)
    tip_rig, axis = np.array([80.0, 30.0, 400.0]), np.array([0.3, -1.0, 0.2])
    pts = stylus_points(tip_rig, axis, calib.stylus.marker_offsets_mm)
    vc = VisualController(calib)
    assert vc.process(*render_markers(calib, pts, seed=3)).n == 3  # acquired with three markers
    left, right = render_markers(calib, pts + [2.0, 0, 0], seed=4, visible_left=np.array([True, False, True]))
    m = vc.process(left, right)
    assert m.n == 2 and m.tracked
    assert np.linalg.norm(m.p - calib.rig_to_enu.apply(tip_rig + [2.0, 0, 0])) < 2 * TIP_BOUND_MM


def test_two_markers_without_a_track_are_not_a_fix(rig):
    calib = _camera_up_calib(rig)
    pts = stylus_points(np.array([80.0, 30.0, 400.0]), np.array([0.3, -1.0, 0.2]), calib.stylus.marker_offsets_mm)
    left, right = render_markers(calib, pts, seed=4, visible_left=np.array([True, False, True]))
    m = VisualController(calib).process(left, right)
    assert m.p is None and m.reason == "unconfirmed"


@pytest.mark.parametrize(
    "vis_left, vis_right",
    [([False, False, False], [True, True, True]), ([True, True, True], [False, False, True]),
     ([True, False, False], [False, True, False])],
)
def test_occluded_markers_give_no_position(rig, vis_left, vis_right):
    calib = _camera_up_calib(rig)
    pts = stylus_points(np.array([80.0, 30.0, 400.0]), np.array([0.3, -1.0, 0.2]), calib.stylus.marker_offsets_mm)
    left, right = render_markers(calib, pts, seed=5, visible_left=np.array(vis_left), visible_right=np.array(vis_right))
    m = VisualController(calib).process(left, right)
    assert m.p is None and m.n == 0
    assert m.reason in ("no_blobs", "no_match", "no_fit", "unconfirmed")


def test_unrelated_red_blobs_do_not_fake_a_stylus(rig):
    calib = _camera_up_calib(rig)
    # three markers at spacings the stylus model cannot explain (15 mm and 135 mm apart)
    pts = np.array([[40.0, 0.0, 400.0], [55.0, 0.0, 400.0], [190.0, 0.0, 400.0]])
    left, right = render_markers(calib, pts, seed=6)
    m = VisualController(calib).process(left, right)
    assert m.p is None and m.reason == "no_fit"


# -- false fixes: red objects spaced like stylus markers -----------------------------------------


def _stylus_frame(calib, tip_rig, seed, extra=None, extra_radius=5.0):
    pts = stylus_points(tip_rig, np.array([0.2, -1.0, 0.1]), calib.stylus.marker_offsets_mm)
    if extra is None:
        return render_markers(calib, pts, seed=seed)
    allp = np.vstack([pts, extra])
    radii = np.r_[np.full(len(pts), 5.0), np.full(len(extra), extra_radius)]
    return render_markers(calib, allp, seed=seed, radii_mm=radii)


@pytest.mark.parametrize("gap", [25.0, 45.0, 70.0])  # every gap of the 30/55/100 mm layout
def test_two_red_balls_spaced_like_two_markers_never_give_a_position(rig, gap):
    calib = _camera_up_calib(rig)
    balls = distractor_pair(np.random.default_rng(int(gap)), gap, [75.0, 10.0, 420.0])
    vc = VisualController(calib)
    reasons = set()
    for k in range(4):  # a static scene over several frames: still never confirmed
        m = vc.process(*render_markers(calib, balls, seed=40 + k))
        assert m.p is None
        reasons.add(m.reason)
    assert "unconfirmed" in reasons  # the pair was seen and fits two markers: refused for want of a third


def test_a_distractor_pair_out_of_reach_of_the_track_is_a_jump(rig):
    calib = _camera_up_calib(rig)
    vc = VisualController(calib)
    tip = np.array([40.0, 20.0, 420.0])
    for k in range(2):
        assert vc.process(*_stylus_frame(calib, tip + [3.0 * k, 0, 0], seed=50 + k)).n == 3
    # the stylus leaves the view; 50 ms later two balls 45 mm apart appear 120 mm away
    balls = np.array([[160.0, 0.0, 420.0], [160.0, -45.0, 420.0]])
    m = vc.process(*render_markers(calib, balls, seed=52))
    assert m.p is None and m.reason == "jump"


def test_the_stylus_is_found_beside_a_distractor_pair(rig):
    calib = _camera_up_calib(rig)
    tip = np.array([20.0, 20.0, 420.0])
    balls = np.array([[150.0, 0.0, 400.0], [150.0, -45.0, 400.0]])
    m = VisualController(calib).process(*_stylus_frame(calib, tip, seed=53, extra=balls))
    assert m.n == 3 and np.linalg.norm(m.p - calib.rig_to_enu.apply(tip)) < TIP_BOUND_MM


def test_balls_of_the_wrong_size_within_reach_are_refused_when_the_diameter_is_known(rig):
    base = _camera_up_calib(rig)
    tip = np.array([40.0, 20.0, 420.0])
    balls = np.array([[70.0, 0.0, 420.0], [70.0, -45.0, 420.0]])  # 30 mm from the tip: within reach
    results = {}
    for dia in (None, 10.0):
        calib = base.with_stylus(StylusGeometry(base.stylus.marker_offsets_mm, base.stylus.markers_up_hint, dia))
        vc = VisualController(calib)
        assert vc.process(*_stylus_frame(calib, tip, seed=54)).n == 3
        results[dia] = vc.process(*render_markers(calib, balls, seed=55, radii_mm=np.array([9.0, 9.0])))
    assert results[None].p is not None  # without the size, geometry and time alone accept it
    assert results[10.0].p is None


def test_marker_size_check_keeps_real_markers(rig):
    base = _camera_up_calib(rig)
    calib = base.with_stylus(StylusGeometry(base.stylus.marker_offsets_mm, base.stylus.markers_up_hint, 10.0))
    rng = np.random.default_rng(8)
    for k in range(4):
        tip_rig, axis = _random_pose(rng, calib)
        m = VisualController(calib).process(
            *render_markers(calib, stylus_points(tip_rig, axis, calib.stylus.marker_offsets_mm), seed=60 + k))
        assert m.n == 3


# -- search window ---------------------------------------------------------------------------------


def test_a_tracked_stylus_is_found_in_the_window_with_the_whole_frame_result(rig):
    calib = _camera_up_calib(rig)
    tips = [np.array([30.0 + 6.0 * k, 20.0, 420.0]) for k in range(3)]
    frames = [_stylus_frame(calib, t, seed=70 + k) for k, t in enumerate(tips)]
    vc = VisualController(calib)
    ms = [vc.process(*f) for f in frames]
    assert [m.windowed for m in ms] == [False, True, True]
    full = VisualController(calib, VisualControllerConfig(window_mm=None))
    for f in frames[:2]:
        ref = full.process(*f)
    np.testing.assert_allclose(ms[1].p, ref.p, atol=1e-9)
    for m, t in zip(ms, tips):
        assert np.linalg.norm(m.p - calib.rig_to_enu.apply(t)) < TIP_BOUND_MM


def test_a_move_out_of_the_window_falls_back_to_the_whole_frame(rig):
    calib = _camera_up_calib(rig)
    cfg = VisualControllerConfig(window_mm=5.0)  # a tight window the next move leaves
    vc = VisualController(calib, cfg)
    tip = np.array([30.0, 20.0, 420.0])
    assert vc.process(*_stylus_frame(calib, tip, seed=73)).n == 3
    m = vc.process(*_stylus_frame(calib, tip + [40.0, 0, 0], seed=74))  # 40 mm in 50 ms: reachable, out of window
    assert m.n == 3 and not m.windowed
    assert np.linalg.norm(m.p - calib.rig_to_enu.apply(tip + [40.0, 0, 0])) < TIP_BOUND_MM
