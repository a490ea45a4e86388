import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import cv2

from stereo.board import BoardSpec, parse_board, parse_board_spec
from stereo.calibrate import calibrate_stereo, fit_rig_to_enu
from stereo.calibration import RigToEnu, StereoCalibration, StylusGeometry
from stereo.synthetic import board_pairs as render_board_pairs, chessboard_pairs


@pytest.fixture(scope="module")
def board_pairs(rig):
    return chessboard_pairs(rig.__class__(), (9, 6), 20.0, n=12, seed=0)  # undistorted rig


def test_chessboard_renders_calibrate_to_known_intrinsics_and_baseline(board_pairs, rig):
    truth = rig.__class__().calibration()
    calib, rep = calibrate_stereo(board_pairs, (9, 6), 20.0)
    assert rep.pairs_used == 12 and rep.rms_px < 0.3
    for cam in (calib.left, calib.right):
        assert cam.K[0, 0] == pytest.approx(truth.left.K[0, 0], rel=5e-3)
        assert cam.K[1, 1] == pytest.approx(truth.left.K[1, 1], rel=5e-3)
        assert cam.K[0, 2] == pytest.approx(truth.left.K[0, 2], abs=2.0)
        assert cam.K[1, 2] == pytest.approx(truth.left.K[1, 2], abs=2.0)
    assert calib.baseline_mm == pytest.approx(truth.baseline_mm, rel=5e-3)
    dR = Rotation.from_matrix(calib.R @ truth.R.T).magnitude()
    assert np.degrees(dR) < 0.2
    assert np.linalg.norm(calib.T - truth.T) < 1.5  # mm


def _heldout_reprojection_px(calib, spec, pairs):
    """RMS reprojection error on views not used for calibrating: board pose by PnP in the left camera, the right
    camera's view through R, T (gauge-free: a camera frame rotated with the rig would not change it)."""
    obj = spec.object_points().astype(float)
    sq = []
    for left, right in pairs:
        (il, cl), (ir, cr) = spec.detect(left), spec.detect(right)
        _, rv, tv = cv2.solvePnP(obj[il], cl, calib.left.K, calib.left.dist)
        Rb = cv2.Rodrigues(rv)[0]
        pl = cv2.projectPoints(obj[il], rv, tv, calib.left.K, calib.left.dist)[0].reshape(-1, 2)
        pr = cv2.projectPoints(obj[ir], cv2.Rodrigues(calib.R @ Rb)[0], calib.R @ tv.ravel() + calib.T,
                               calib.right.K, calib.right.dist)[0].reshape(-1, 2)
        sq += list(((pl - cl.reshape(-1, 2)) ** 2).sum(1)) + list(((pr - cr.reshape(-1, 2)) ** 2).sum(1))
    return float(np.sqrt(np.mean(sq)))


@pytest.mark.parametrize("spec, bound_px", [(BoardSpec("chessboard", 9, 6, 20.0), 0.1),
                                             (BoardSpec("charuco", 10, 7, 20.0), 0.2)])
def test_distorted_boards_calibrate_to_the_reprojection_error_of_the_true_model(rig, spec, bound_px):
    truth = rig.calibration()  # k1 -0.08, k2 0.02: the boards are rendered through this distortion
    calib, rep = calibrate_stereo(render_board_pairs(rig, spec, 12, seed=0), spec)
    assert rep.pairs_used == 12
    held_out = render_board_pairs(rig, spec, 5, seed=9)
    est, best = _heldout_reprojection_px(calib, spec, held_out), _heldout_reprojection_px(truth, spec, held_out)
    assert est < bound_px and est < best + 0.02  # as good as the exact model on views it has not seen
    for cam in (calib.left, calib.right):
        assert abs(cam.dist[0] - (-0.08)) < 0.01 and abs(cam.dist[1] - 0.02) < 0.015
    assert calib.baseline_mm == pytest.approx(150.0, abs=0.5)


def test_charuco_board_spec_parses_and_refuses_a_bad_dictionary():
    spec = parse_board_spec("charuco:10x7", 20.0, 15.0)
    assert (spec.kind, spec.cols, spec.rows, spec.marker_side_mm) == ("charuco", 10, 7, 15.0)
    assert spec.object_points().shape == (54, 3)
    assert parse_board_spec("9x6", 20.0).kind == "chessboard"
    with pytest.raises(ValueError, match="no dictionary 'DICT_9X9'"):
        parse_board_spec("charuco:10x7", 20.0, dictionary="DICT_9X9")
    with pytest.raises(ValueError, match="--marker-mm must be between 0 and the square"):
        parse_board_spec("charuco:10x7", 20.0, 25.0)
    with pytest.raises(ValueError, match="charuco:10x7"):
        parse_board_spec("charuco:ten", 20.0)


def test_too_few_board_views_is_an_error_naming_the_board(board_pairs):
    blank = [(np.zeros_like(a), np.zeros_like(b)) for a, b in board_pairs[:6]]
    with pytest.raises(ValueError, match="9x6 board"):
        calibrate_stereo(blank + board_pairs[:2], (9, 6), 20.0)


def test_calibration_file_round_trips(tmp_path, rig):
    R = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    calib = (rig.calibration().with_rig_to_enu(RigToEnu(R, np.array([1.0, 2.0, 3.0])))
             .with_stylus(StylusGeometry((20.0, 45.0, 90.0, 130.0))))
    calib.save(tmp_path / "calib.json")
    back = StereoCalibration.load(tmp_path / "calib.json")
    assert back.image_size == calib.image_size
    np.testing.assert_allclose(back.left.K, calib.left.K)
    np.testing.assert_allclose(back.right.dist, calib.right.dist)
    np.testing.assert_allclose(back.R, calib.R)
    np.testing.assert_allclose(back.T, calib.T)
    np.testing.assert_allclose(back.rig_to_enu.R, R)
    assert back.stylus.marker_offsets_mm == (20.0, 45.0, 90.0, 130.0)
    doc = json.loads((tmp_path / "calib.json").read_text())
    assert set(doc["rectify"]) == {"R1", "R2", "P1", "P2", "Q"}
    assert doc["baseline_mm"] == pytest.approx(150.0)


@pytest.mark.parametrize(
    "edit, message",
    [(lambda d: d.pop("T_mm"), "T_mm is missing"),
     (lambda d: d.update(version=7), "version must be 1"),
     (lambda d: d["rig_to_enu"].update(R=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "rig_to_enu.R is not a rotation"),
     (lambda d: d["left"].update(K=[[1, 0], [0, 1]]), "left.K must be finite numbers of shape"),
     (lambda d: d["stylus"].update(marker_offsets_mm=[50, 20]), "strictly increasing"),
     (lambda d: d["left"].update(K=[[0, 0, 0], [0, 0, 0], [0, 0, 0]]), r"calibration.left.K must be \[\[fx"),
     (lambda d: d["right"].update(K=[[554, 0, 320], [0, 554, 240], [0, 0, 0]]), r"calibration.right.K must be"),
     (lambda d: d.update(R=[[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]), r"calibration.R is not a rotation matrix \(need R\^T R = I"),
     (lambda d: d["rig_to_enu"].update(R=[[1, 0.2, 0], [0, 1, 0], [0, 0, 1]]), "rig_to_enu.R is not a rotation"),
     (lambda d: d.update(T_mm=[0, 0, 0]), "T_mm is the baseline"),
     (lambda d: d.update(left=[1, 2]), "calibration.left is missing"),
     (lambda d: d.update(rig_to_enu=[]), "calibration.rig_to_enu must be an object"),
     (lambda d: d.update(stylus="30,55"), "calibration.stylus must be an object"),
     (lambda d: d["stylus"].update(marker_diameter_mm=-3), "marker_diameter_mm must be > 0"),
     (lambda d: d["left"].update(dist=["a", 0, 0, 0, 0]), "left.dist must be a list of numbers")],
)
def test_bad_calibration_file_names_the_key(tmp_path, rig, edit, message):
    doc = rig.calibration().to_json()
    edit(doc)
    (tmp_path / "c.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=message) as info:
        StereoCalibration.load(tmp_path / "c.json")
    assert str(info.value).startswith(str(tmp_path / "c.json"))  # the error names the file


@pytest.mark.parametrize(
    "content, message",
    [(b"[]", "must hold a JSON object"), (b"null", "must hold a JSON object"),
     (bytes(np.random.default_rng(0).integers(128, 256, 64, dtype=np.uint8)), "not UTF-8 text"),
     (b"{\"version\": 1,", "not JSON")],
)
def test_a_file_that_is_not_a_calibration_gives_one_line_naming_it(tmp_path, content, message):
    (tmp_path / "c.json").write_bytes(content)
    with pytest.raises(ValueError, match=message) as info:
        StereoCalibration.load(tmp_path / "c.json")
    assert str(info.value).startswith(str(tmp_path / "c.json"))


def test_the_cli_reports_a_bad_calibration_file_without_a_traceback(tmp_path, capsys):
    from fusiond.cli import main

    (tmp_path / "c.json").write_text("[]")
    img = tmp_path / "x.png"
    import cv2

    cv2.imwrite(str(img), np.zeros((8, 8, 3), np.uint8))
    assert main(["stereo", "measure", "--calib", str(tmp_path / "c.json"), "--left", str(img), "--right", str(img)]) == 2
    err = capsys.readouterr().err
    assert "c.json: the file must hold a JSON object" in err and "Traceback" not in err


def test_missing_calibration_file_says_how_to_make_one(tmp_path):
    with pytest.raises(FileNotFoundError, match="fusiond stereo calibrate"):
        StereoCalibration.load(tmp_path / "nope.json")


def test_rig_to_enu_fit_recovers_a_rigid_transform_from_noisy_points():
    rng = np.random.default_rng(0)
    R = Rotation.from_euler("xyz", [80, -20, 145], degrees=True).as_matrix()
    t = np.array([-120.0, 330.0, 55.0])
    p_rig = rng.uniform(-100, 100, size=(8, 3)) + [0, 0, 400]
    p_enu = p_rig @ R.T + t + rng.normal(0, 0.2, size=(8, 3))
    fit, rms = fit_rig_to_enu(p_rig, p_enu)
    assert np.degrees(Rotation.from_matrix(fit.R @ R.T).magnitude()) < 0.2
    assert np.linalg.norm(fit.t_mm - t) < 1.0
    assert 0.05 < rms < 0.4
    assert np.linalg.det(fit.R) == pytest.approx(1.0)


def test_collinear_reference_points_are_refused():
    p = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    with pytest.raises(ValueError, match="collinear"):
        fit_rig_to_enu(p, p + 5)


def test_board_argument_parses_inner_corners():
    assert parse_board("9x6") == (9, 6)
    with pytest.raises(ValueError, match="inner corners"):
        parse_board("nine by six")
