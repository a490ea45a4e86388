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
    for k, (l, r) in enumerate(chessboard_pairs(rig, (9, 6), 20.0, n=2, seed=2)):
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


def _write_sequence(folder, images):
    folder.mkdir()
    for k, img in enumerate(images):
        cv2.imwrite(str(folder / f"{k:03d}.png"), img)
    return str(folder / "%03d.png")  # cv2.VideoCapture reads numbered image sequences like a camera


def test_run_command_sends_decodable_pos_datagrams_from_real_videocaptures(tmp_path, capsys):
    import socket

    from fusiond.protocol.codec import decode

    rig = SyntheticRig()
    calib = rig.calibration()
    calib.save(tmp_path / "calib.json")
    tips = [np.array([60.0 + 4 * k, 10.0, 420.0]) for k in range(4)]
    pairs = [render_markers(calib, stylus_points(t, [0.1, -1.0, 0.2], calib.stylus.marker_offsets_mm), seed=k,
                            visible_left=None if k != 3 else np.zeros(3, bool)) for k, t in enumerate(tips)]
    left = _write_sequence(tmp_path / "L", [p[0] for p in pairs])
    right = _write_sequence(tmp_path / "R", [p[1] for p in pairs])
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    try:
        host, port = rx.getsockname()
        rc = main(["stereo", "run", "--left", left, "--right", right, "--calib", str(tmp_path / "calib.json"),
                   "--to", f"{host}:{port}", "--dev", "4", "--frames", "4", "--rate", "50"])
        msgs = [decode(rx.recv(2048)) for _ in range(4)]
    finally:
        rx.close()
    assert rc == 0
    assert "frames 4 sent 4 seen 3 not_seen 1" in capsys.readouterr().out
    # the first pair is checked for its size and then sent like the others
    assert [m.seq for m in msgs] == [0, 1, 2, 3] and all(m.dev == 4 for m in msgs)
    for m, tip in zip(msgs[:3], tips[:3]):
        assert np.linalg.norm(np.array(m.p) - tip) < 1.0 and m.n == 3
    assert msgs[3].p is None


def test_run_command_refuses_frames_of_another_size(tmp_path, capsys):
    calib = SyntheticRig(width=320, height=240).calibration()
    calib.save(tmp_path / "calib.json")
    img = np.zeros((480, 640, 3), np.uint8)
    left = _write_sequence(tmp_path / "L", [img, img])
    right = _write_sequence(tmp_path / "R", [img, img])
    try:
        main(["stereo", "run", "--left", left, "--right", right, "--calib", str(tmp_path / "calib.json"),
              "--frames", "1"])
    except SystemExit as exc:
        assert "640x480 but the calibration is for 320x240" in str(exc)
    else:
        raise AssertionError("a size mismatch must stop the sender")


def test_capture_command_keeps_pairs_showing_the_board(tmp_path, capsys):
    rig = SyntheticRig()
    pairs = chessboard_pairs(rig, (9, 6), 20.0, n=3, seed=4)
    blank = np.full_like(pairs[0][0], 128)
    left = _write_sequence(tmp_path / "L", [pairs[0][0], blank, pairs[1][0], pairs[2][0]])
    right = _write_sequence(tmp_path / "R", [pairs[0][1], pairs[1][1], pairs[1][1], pairs[2][1]])
    rc = main(["stereo", "capture", "--left", left, "--right", right, "--out", str(tmp_path / "cap"),
               "--count", "3", "--every-s", "0"])
    assert rc == 0
    assert len(list((tmp_path / "cap" / "left").glob("*.png"))) == 3  # the pair with a blank view is skipped
    assert len(list((tmp_path / "cap" / "right").glob("*.png"))) == 3


def _camera_up(calib):
    from stereo.calibration import RigToEnu

    R = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # camera -y (up) -> ENU z
    return calib.with_rig_to_enu(RigToEnu(R, np.array([10.0, -400.0, 250.0])))


def _locate_output(tmp_path, capsys, calib, vis_left):
    tip = np.array([60.0, 10.0, 420.0])
    # leaning towards the cameras: an up hint taken as the rig's +z (forward) would pick the wrong end
    pts = stylus_points(tip, [0.2, -1.0, -0.4], calib.stylus.marker_offsets_mm)
    pairs = [render_markers(calib, pts, seed=20 + k, visible_left=vis) for k, vis in enumerate(vis_left)]
    left = _write_sequence(tmp_path / "L", [p[0] for p in pairs])
    right = _write_sequence(tmp_path / "R", [p[1] for p in pairs])
    calib.save(tmp_path / "calib.json")
    rc = main(["stereo", "locate", "--left", left, "--right", right, "--calib", str(tmp_path / "calib.json"),
               "--frames", str(len(pairs))])
    cap = capsys.readouterr()
    assert rc == 0, cap
    return tip, cap.out + cap.err


def test_locate_reports_the_rig_frame_tip_with_three_markers(tmp_path, capsys):
    calib = _camera_up(SyntheticRig().calibration())
    tip, out = _locate_output(tmp_path, capsys, calib, [None] * 3)
    located = np.array([float(x) for x in out.split()[0].split(",")])
    assert np.linalg.norm(located - tip) < 1.0
    assert "3 frames (0 with two markers)" in out


def test_locate_reports_the_rig_frame_tip_with_two_markers_under_the_enu_up_hint(tmp_path, capsys):
    calib = _camera_up(SyntheticRig().calibration())
    hide_far = np.array([True, True, False])  # only the 30 and 55 mm markers: the ends are ambiguous
    tip, out = _locate_output(tmp_path, capsys, calib, [None] + [hide_far] * 3)
    located = np.array([float(x) for x in out.split()[0].split(",")])
    assert "4 frames (3 with two markers)" in out
    assert np.linalg.norm(located - tip) < 1.0


def test_locate_before_register_uses_the_camera_up_in_the_rig_frame(tmp_path, capsys):
    calib = SyntheticRig().calibration()  # rig_to_enu not registered yet
    hide_far = np.array([True, True, False])
    tip, out = _locate_output(tmp_path, capsys, calib, [None] + [hide_far] * 3)
    located = np.array([float(x) for x in out.split()[0].split(",")])
    assert np.linalg.norm(located - tip) < 1.0
    assert "no rig_to_enu yet" in out


def test_calibrate_command_takes_a_charuco_board(tmp_path, capsys):
    from stereo.board import BoardSpec
    from stereo.synthetic import board_pairs

    rig = SyntheticRig(dist=(-0.08, 0.02, 0.0, 0.0, 0.0))
    for side in ("L", "R"):
        (tmp_path / side).mkdir()
    for k, (l, r) in enumerate(board_pairs(rig, BoardSpec("charuco", 10, 7, 20.0, 15.0), 8, seed=3)):
        cv2.imwrite(str(tmp_path / "L" / f"{k:02d}.png"), l)
        cv2.imwrite(str(tmp_path / "R" / f"{k:02d}.png"), r)
    out = tmp_path / "calib.json"
    rc = main(["stereo", "calibrate", "--left", str(tmp_path / "L"), "--right", str(tmp_path / "R"),
               "--board", "charuco:10x7", "--square-mm", "20", "--marker-mm", "15", "--marker-diameter-mm", "10",
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert "used 8/8 pairs" in capsys.readouterr().out
    calib = StereoCalibration.load(out)
    assert abs(calib.baseline_mm - 150.0) < 1.0 and abs(calib.left.dist[0] + 0.08) < 0.015
    assert calib.stylus.marker_diameter_mm == 10.0


def test_run_command_reopens_cameras_that_stop_delivering(tmp_path, capsys):
    import socket

    calib = SyntheticRig().calibration()
    calib.save(tmp_path / "calib.json")
    pairs = [render_markers(calib, stylus_points(np.array([60.0 + k, 10.0, 420.0]), [0.1, -1.0, 0.2],
                                                 calib.stylus.marker_offsets_mm), seed=k) for k in range(2)]
    left = _write_sequence(tmp_path / "L", [p[0] for p in pairs])  # two pairs, then the "camera" stops
    right = _write_sequence(tmp_path / "R", [p[1] for p in pairs])
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    try:
        host, port = rx.getsockname()
        rc = main(["stereo", "run", "--left", left, "--right", right, "--calib", str(tmp_path / "calib.json"),
                   "--to", f"{host}:{port}", "--frames", "4", "--rate", "200", "--reopen-s", "0"])
    finally:
        rx.close()
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "frames 4 sent 4" in cap.out and "reopened 1" in cap.out
    assert "reopening the cameras" in cap.err


def test_run_command_gives_up_after_max_reopens(tmp_path, capsys):
    calib = SyntheticRig().calibration()
    calib.save(tmp_path / "calib.json")
    img = render_markers(calib, stylus_points(np.array([60.0, 10.0, 420.0]), [0.1, -1.0, 0.2],
                                              calib.stylus.marker_offsets_mm), seed=0)
    left = _write_sequence(tmp_path / "L", [img[0]])
    right = _write_sequence(tmp_path / "R", [img[1]])
    rc = main(["stereo", "run", "--left", left, "--right", right, "--calib", str(tmp_path / "calib.json"),
               "--to", "127.0.0.1:9", "--frames", "5", "--rate", "200", "--reopen-s", "0", "--max-reopens", "0"])
    assert rc == 1
    assert "gave up after 0 reopenings" in capsys.readouterr().err


def test_render_scene_then_run_on_the_rendered_pairs(tmp_path, capsys):
    import socket

    from fusiond.protocol.codec import decode

    assert main(["stereo", "render", "scene", "--out", str(tmp_path / "s"), "--count", "3", "--distractors"]) == 0
    assert "3 scene pairs" in capsys.readouterr().out
    truth = list(csv.DictReader(open(tmp_path / "s" / "truth.csv")))
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    try:
        host, port = rx.getsockname()
        assert main(["stereo", "run", "--left", str(tmp_path / "s" / "left" / "%03d.png"),
                     "--right", str(tmp_path / "s" / "right" / "%03d.png"), "--calib", str(tmp_path / "s" / "calib.json"),
                     "--to", f"{host}:{port}", "--frames", "3", "--rate", "50"]) == 0
        msgs = [decode(rx.recv(2048)) for _ in range(3)]
    finally:
        rx.close()
    for m, row in zip(msgs, truth):
        assert np.linalg.norm(np.array(m.p) - [float(row[c]) for c in ("x_rig", "y_rig", "z_rig")]) < 1.0


def test_render_boards_writes_pairs_calibrate_accepts(tmp_path, capsys):
    assert main(["stereo", "render", "boards", "--out", str(tmp_path / "b"), "--count", "6",
                 "--board", "charuco:10x7", "--dist=-0.08,0.02"]) == 0
    capsys.readouterr()
    assert main(["stereo", "calibrate", "--left", str(tmp_path / "b" / "left"), "--right", str(tmp_path / "b" / "right"),
                 "--board", "charuco:10x7", "--square-mm", "20", "--out", str(tmp_path / "c.json")]) == 0
    assert "used 6/6 pairs" in capsys.readouterr().out
