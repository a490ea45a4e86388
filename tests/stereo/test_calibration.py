import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stereo.calibration import (
    RigToEnu,
    StereoCalibration,
    StylusGeometry,
    calibrate_stereo,
    fit_rig_to_enu,
    parse_board,
)
from stereo.synthetic import chessboard_pairs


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
