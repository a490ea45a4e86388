"""``fusiond stereo`` sub-commands on files written to a temp folder."""

import csv
import json

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from fusiond.cli import main
from stereo.calibration import StereoCalibration
from stereo.synthetic import SyntheticRig, chessboard_pairs, render_markers

from .conftest import stylus_points


def test_calibrate_command_writes_a_usable_calibration(tmp_path, capsys):
    rig = SyntheticRig()
    for side in ("L", "R"):
        (tmp_path / side).mkdir()
    for k, (l, r) in enumerate(chessboard_pairs(rig, (9, 6), 20.0, n=8, seed=1)):
        cv2.imwrite(str(tmp_path / "L" / f"{k:02d}.png"), l)
        cv2.imwrite(str(tmp_path / "R" / f"{k:02d}.png"), r)
    out = tmp_path / "calib.json"
    rc = main(["stereo", "calibrate", "--left", str(tmp_path / "L"), "--right", str(tmp_path / "R"),
               "--board", "9x6", "--square-mm", "20", "--markers", "30,55,100", "--out", str(out)])
    assert rc == 0
    assert "used 8/8 pairs" in capsys.readouterr().out
    calib = StereoCalibration.load(out)
    assert abs(calib.baseline_mm - 150.0) < 1.0
    assert calib.stylus.marker_offsets_mm == (30.0, 55.0, 100.0)


def test_calibrate_command_reports_a_wrong_board_size(tmp_path, capsys):
    rig = SyntheticRig()
    for side in ("L", "R"):
        (tmp_path / side).mkdir()
    for k, (l, r) in enumerate(chessboard_pairs(rig, (9, 6), 20.0, n=5, seed=2)):
        cv2.imwrite(str(tmp_path / "L" / f"{k}.png"), l)
        cv2.imwrite(str(tmp_path / "R" / f"{k}.png"), r)
    rc = main(["stereo", "calibrate", "--left", str(tmp_path / "L"), "--right", str(tmp_path / "R"),
               "--board", "7x5", "--square-mm", "20", "--out", str(tmp_path / "c.json")])
    assert rc == 2
    assert "counts inner corners" in capsys.readouterr().err


def test_register_then_measure_reports_the_tip_in_enu(tmp_path, capsys):
    rig = SyntheticRig()
    base = rig.calibration()
    base.save(tmp_path / "calib.json")
    R = Rotation.from_euler("x", -90, degrees=True).as_matrix()  # camera -y (up) -> ENU z
    t = np.array([0.0, -400.0, 200.0])
    rng = np.random.default_rng(0)
    p_rig = rng.uniform(-80, 80, size=(5, 3)) + [75, 0, 400]
    with open(tmp_path / "pairs.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["x_rig", "y_rig", "z_rig", "x_enu", "y_enu", "z_enu"])
        for p in p_rig:
            w.writerow([*p, *(R @ p + t)])
    assert main(["stereo", "register", "--calib", str(tmp_path / "calib.json"),
                 "--points", str(tmp_path / "pairs.csv")]) == 0
    assert "rms residual 0.000 mm" in capsys.readouterr().out
    tip = np.array([60.0, 10.0, 420.0])
    left, right = render_markers(base, stylus_points(tip, [0.1, -1.0, 0.2], base.stylus.marker_offsets_mm), seed=3)
    cv2.imwrite(str(tmp_path / "l.png"), left)
    cv2.imwrite(str(tmp_path / "r.png"), right)
    assert main(["stereo", "measure", "--calib", str(tmp_path / "calib.json"),
                 "--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png")]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["n"] == 3
    assert np.linalg.norm(np.array(res["p"]) - (R @ tip + t)) < 1.0
