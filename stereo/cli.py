"""``fusiond stereo ...``: capture and calibrate the rig, locate, register to ENU, measure stills, run the sender,
render synthetic pairs."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from fusiond.validate import hostport_arg


def _markers(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated mm distances like 30,55,100, got {text!r}") from None


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers like -0.08,0.02, got {text!r}") from None


def _skew(text: str) -> int | None:
    if text.lower() == "off":
        return None
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected microseconds >= 0 or 'off', got {text!r}")
    return int(text)


def _is_device(src: str) -> bool:
    """A camera (index or /dev/video*), as opposed to a file, an image sequence or a URL."""
    return src.isdigit() or src.startswith("/dev/")


def _vector(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not any(v):
        raise argparse.ArgumentTypeError(f"expected a non-zero vector X,Y,Z, got {text!r}")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    fmt = parser.formatter_class  # the actions show their defaults as the other commands do

    def board(p: argparse.ArgumentParser, square_required: bool) -> None:
        p.add_argument("--board", default="9x6",
                       help="chessboard inner corners COLSxROWS, or charuco:COLSxROWS (squares) for a ChArUco board")
        p.add_argument("--square-mm", type=float, required=square_required, default=None if square_required else 20.0,
                       help="board square side, mm")
        p.add_argument("--marker-mm", type=float, default=None, help="ChArUco marker side, mm (default 0.75 square)")
        p.add_argument("--dict", default="DICT_4X4_50", help="ChArUco ArUco dictionary (cv2.aruco name)")

    c = sub.add_parser("calibrate", formatter_class=fmt, help="stereo calibration from chessboard or ChArUco image pairs")
    c.add_argument("--left", required=True, help="folder of left images (paired by sorted name)")
    c.add_argument("--right", required=True, help="folder of right images")
    board(c, True)
    c.add_argument("--markers", type=_markers, default=None, help="stylus marker distances from the tip, mm")
    c.add_argument("--marker-diameter-mm", type=float, default=None,
                   help="stylus marker ball diameter, mm (enables the marker-size check)")
    c.add_argument("--out", required=True, help="calibration file to write (JSON)")

    def cams(p: argparse.ArgumentParser) -> None:
        p.add_argument("--left", default="0", help="left camera: index, device path, file or URL")
        p.add_argument("--right", default="1", help="right camera")
        p.add_argument("--width", type=int, default=None, help="requested capture width, px")
        p.add_argument("--height", type=int, default=None, help="requested capture height, px")
        p.add_argument("--calib", required=True, help="calibration file (JSON)")

    r = sub.add_parser("run", formatter_class=fmt, help="track the stylus and send pos datagrams")
    cams(r)
    r.add_argument("--to", type=hostport_arg, default="127.0.0.1:47800", help="daemon ingest HOST:PORT")
    r.add_argument("--dev", type=int, default=0, help="stylus id 0..255")
    r.add_argument("--rate", type=float, default=20.0, help="frame-pair rate, Hz")
    r.add_argument("--latency-us", type=int, default=0, help="exposure -> grab delay to subtract, µs")
    r.add_argument("--clock", choices=("monotonic", "realtime"), default="monotonic", help="controller clock")
    r.add_argument("--frames", type=int, default=None, help="stop after this many frame pairs")
    r.add_argument("--max-skew-us", type=_skew, default=5000,
                   help="drop a pair whose two frames are further apart, µs ('off': no check; off anyway for files)")
    r.add_argument("--stamps", choices=("grab", "driver"), default="grab",
                   help="frame capture times: when each grab returns, or the driver's buffer stamp (V4L2, "
                        "needs --clock monotonic)")
    r.add_argument("--reopen-s", type=float, default=1.0, help="wait before reopening cameras that stopped, s")
    r.add_argument("--max-reopens", type=int, default=None, help="give up after this many reopenings (default: never)")
    r.add_argument("--verbose", action="store_true", help="print one line per frame")

    lo = sub.add_parser("locate", formatter_class=fmt, help="average the tip in the rig frame (for 'register')")
    cams(lo)
    lo.add_argument("--frames", type=int, default=20, help="frame pairs to average")
    lo.add_argument("--up", type=_vector, default=(0.0, -1.0, 0.0),
                    help="tip -> markers direction in the rig frame, used only before 'register' (camera up)")

    g = sub.add_parser("register", formatter_class=fmt, help="fit the rig -> ENU transform from tip/reference point pairs")
    g.add_argument("--calib", required=True, help="calibration file to update")
    g.add_argument("--points", required=True, help="CSV with columns x_rig,y_rig,z_rig,x_enu,y_enu,z_enu (mm)")
    g.add_argument("--out", default=None, help="write here instead of updating --calib")

    cp = sub.add_parser("capture", formatter_class=fmt, help="save board image pairs for 'calibrate'")
    cp.add_argument("--left", default="0", help="left camera")
    cp.add_argument("--right", default="1", help="right camera")
    cp.add_argument("--width", type=int, default=None, help="requested capture width, px")
    cp.add_argument("--height", type=int, default=None, help="requested capture height, px")
    board(cp, False)
    cp.add_argument("--out", required=True, help="folder; pairs go to OUT/left and OUT/right")
    cp.add_argument("--count", type=int, default=20, help="pairs to keep")
    cp.add_argument("--every-s", type=float, default=1.5, help="least time between kept pairs (move the board)")

    rd = sub.add_parser("render", formatter_class=fmt,
                        help="render synthetic stereo pairs (stylus scenes or calibration boards) for dry runs")
    rd.add_argument("what", choices=("scene", "boards"), help="scene: a moving stylus; boards: calibration views")
    rd.add_argument("--out", required=True, help="folder; pairs go to OUT/left/NNN.png and OUT/right/NNN.png")
    rd.add_argument("--count", type=int, default=20, help="image pairs to render")
    rd.add_argument("--dist", type=_floats, default=(0.0, 0.0), help="lens distortion k1,k2 of both cameras (write --dist=-0.08,0.02)")
    rd.add_argument("--seed", type=int, default=0, help="random seed (poses, clutter, noise)")
    board(rd, False)
    rd.add_argument("--distractors", action="store_true", help="scene: add two red balls 45 mm apart")
    rd.add_argument("--skew-ms", type=float, default=0.0, help="scene: right frame this much after the left, ms")
    rd.add_argument("--speed-mm-s", type=float, default=100.0, help="scene: tip speed along x, mm/s")

    m = sub.add_parser("measure", formatter_class=fmt, help="measure the tip in one still image pair")
    m.add_argument("--calib", required=True)
    m.add_argument("--left", required=True, help="left image file")
    m.add_argument("--right", required=True, help="right image file")


def _open(src: str, width: int | None, height: int | None):
    import cv2

    cap = cv2.VideoCapture(int(src) if src.isdigit() else src)
    if not cap.isOpened():
        raise SystemExit(f"fusiond stereo: cannot open camera {src!r}")
    if width:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
    if height:
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
    cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # keep the newest frame, not a queue of old ones
    return cap


def _calibrate(args) -> int:
    from stereo.board import parse_board_spec
    from stereo.calibrate import calibrate_stereo, load_image_pairs
    from stereo.calibration import StylusGeometry

    spec = parse_board_spec(args.board, args.square_mm, args.marker_mm, args.dict)
    pairs = load_image_pairs(args.left, args.right)
    calib, rep = calibrate_stereo(pairs, spec)
    if args.markers or args.marker_diameter_mm is not None:
        base = StylusGeometry()
        calib = calib.with_stylus(StylusGeometry(args.markers or base.marker_offsets_mm, base.markers_up_hint,
                                                 args.marker_diameter_mm))
    calib.save(args.out)
    print(
        f"used {rep.pairs_used}/{rep.pairs_total} pairs; rms {rep.rms_px:.3f} px "
        f"(left {rep.rms_left_px:.3f}, right {rep.rms_right_px:.3f}); baseline {calib.baseline_mm:.2f} mm; "
        f"fx {calib.left.K[0, 0]:.1f} / {calib.right.K[0, 0]:.1f} px -> {args.out}"
    )
    return 0


def _check_size(calib, img, which: str) -> None:
    h, w = img.shape[:2]
    if (w, h) != tuple(calib.image_size):
        raise SystemExit(f"fusiond stereo: {which} frames are {w}x{h} but the calibration is for "
                         f"{calib.image_size[0]}x{calib.image_size[1]} (use --width/--height)")


def _run(args) -> int:
    import socket
    import time

    from stereo.calibration import StereoCalibration
    from stereo.pipeline import VisualController
    from stereo.sender import CLOCKS, DriverStamped, GrabError, SenderConfig, StereoSender

    calib = StereoCalibration.load(args.calib)
    if args.stamps == "driver" and args.clock != "monotonic":
        raise ValueError("--stamps driver needs --clock monotonic (V4L2 stamps frames on CLOCK_MONOTONIC)")
    skew = args.max_skew_us if (_is_device(args.left) and _is_device(args.right)) else None
    cfg = SenderConfig(dev=args.dev, rate_hz=args.rate, capture_latency_us=args.latency_us, max_skew_us=skew)
    def open_both():
        cams = _open(args.left, args.width, args.height), _open(args.right, args.width, args.height)
        return tuple(DriverStamped(c) for c in cams) if args.stamps == "driver" else cams

    left, right = open_both()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender = StereoSender(left, right, VisualController(calib), sock, args.to, cfg, CLOCKS[args.clock])
    sender.skew_rejected = False
    shot = None
    for _ in range(cfg.max_grab_failures):
        shot = sender.capture()
        if shot is not None:
            break
    if shot is None:
        raise SystemExit("fusiond stereo: the cameras gave no first frame pair")
    _check_size(calib, shot[1], "left")
    _check_size(calib, shot[2], "right")
    print(f"sending pos for dev {args.dev} to {args.to[0]}:{args.to[1]} at {args.rate:g} Hz (Ctrl-C stops)")
    if skew is None:
        print("fusiond stereo: skew check off (image files, or --max-skew-us off)", file=sys.stderr)

    def report() -> None:
        m = sender.last
        print(f"seq {sender.seq - 1} n {m.n} e {m.e if m.e is None else round(m.e, 3)} p "
              f"{None if m.p is None else np.round(m.p, 2).tolist()} ({m.reason})")

    sender.send(*shot)  # the first pair is a measurement like any other
    if args.verbose:
        report()
    reopens = 0
    try:
        while args.frames is None or sender.stats.frames < args.frames:
            try:
                if args.verbose:
                    before = sender.stats.frames
                    sender.run(max_frames=before + 1)
                    if sender.stats.frames > before:
                        report()
                else:
                    sender.run(max_frames=args.frames)
            except GrabError as exc:
                if args.max_reopens is not None and reopens >= args.max_reopens:
                    print(f"fusiond stereo: {exc}; gave up after {reopens} reopenings", file=sys.stderr)
                    return 1
                reopens += 1
                print(f"fusiond stereo: {exc}; reopening the cameras in {args.reopen_s:g} s "
                      f"(attempt {reopens})", file=sys.stderr)
                left.release()
                right.release()
                time.sleep(args.reopen_s)
                try:
                    left, right = open_both()
                except SystemExit as err:
                    print(err, file=sys.stderr)
                    left = right = _Closed()
                sender.left, sender.right = left, right
    except KeyboardInterrupt:
        pass
    finally:
        left.release()
        right.release()
    s = sender.stats
    print(f"frames {s.frames} sent {s.sent} seen {s.seen} not_seen {s.not_seen} "
          f"outside_workspace {s.outside_workspace} grab_failures {s.grab_failures} late {s.late_ticks} "
          f"skewed {s.skewed} max_skew_us {s.max_skew_us} reopened {reopens}")
    return 0


class _Closed:
    """A camera that could not be reopened: every grab fails (the next GrabError retries)."""

    def grab(self) -> bool:
        return False

    def retrieve(self):
        return False, None

    def release(self) -> None:
        pass


def _locate(args) -> int:
    from dataclasses import replace

    from stereo.calibration import StereoCalibration
    from stereo.pipeline import VisualController

    # The fit runs in ENU exactly as in 'run' (the up hint is an ENU direction); only the reported tip is
    # mapped back to the rig frame.  Replacing rig_to_enu by the identity would keep the ENU hint and pick
    # the wrong end whenever two markers are visible.
    calib = StereoCalibration.load(args.calib)
    if calib.rig_to_enu.is_identity:
        # not registered yet: ENU is the rig frame, where "up" is the camera's up unless told otherwise
        calib = calib.with_stylus(replace(calib.stylus, markers_up_hint=args.up))
        print(f"fusiond stereo locate: {args.calib} has no rig_to_enu yet; markers assumed towards "
              f"{list(args.up)} in the rig frame (--up)", file=sys.stderr)
    vc = VisualController(calib)
    left, right = _open(args.left, args.width, args.height), _open(args.right, args.width, args.height)
    tips, two = [], 0
    try:
        for _ in range(args.frames):
            if not (left.grab() and right.grab()):
                continue
            ok_l, il = left.retrieve()
            ok_r, ir = right.retrieve()
            if ok_l and ok_r:
                m = vc.process(il, ir)
                if m.p is not None:
                    tips.append(calib.rig_to_enu.to_rig(m.p))
                    two += m.n == 2
    finally:
        left.release()
        right.release()
    if not tips:
        print("fusiond stereo: the stylus was not seen in any frame", file=sys.stderr)
        return 1
    t = np.array(tips)
    mean, sd = t.mean(0), t.std(0)
    print(f"{mean[0]:.3f},{mean[1]:.3f},{mean[2]:.3f}   # rig frame mm, {len(t)} frames ({two} with two markers), "
          f"sd {np.round(sd, 3).tolist()}")
    return 0


def _register(args) -> int:
    from stereo.calibrate import fit_rig_to_enu
    from stereo.calibration import StereoCalibration

    calib = StereoCalibration.load(args.calib)
    cols = ("x_rig", "y_rig", "z_rig", "x_enu", "y_enu", "z_enu")
    with open(args.points, newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in cols if c not in (reader.fieldnames or [])]
        if missing:
            raise SystemExit(f"fusiond stereo: {args.points} lacks columns {missing} (need {','.join(cols)})")
        rows = np.array([[float(r[c]) for c in cols] for r in reader])
    transform, rms = fit_rig_to_enu(rows[:, :3], rows[:, 3:])
    out = Path(args.out or args.calib)
    calib.with_rig_to_enu(transform).save(out)
    print(f"rig -> ENU from {len(rows)} points: rms residual {rms:.3f} mm -> {out}")
    print(json.dumps(transform.to_json()))
    return 0


def _capture(args) -> int:
    import time

    import cv2

    from stereo.board import parse_board_spec

    spec = parse_board_spec(args.board, args.square_mm, args.marker_mm, args.dict)
    out_l, out_r = Path(args.out) / "left", Path(args.out) / "right"
    out_l.mkdir(parents=True, exist_ok=True)
    out_r.mkdir(parents=True, exist_ok=True)
    left, right = _open(args.left, args.width, args.height), _open(args.right, args.width, args.height)
    kept, last = 0, 0.0
    try:
        while kept < args.count:
            if not (left.grab() and right.grab()):
                raise SystemExit("fusiond stereo capture: a camera stopped delivering frames")
            _, il = left.retrieve()
            _, ir = right.retrieve()
            if time.monotonic() - last < args.every_s:
                continue
            if spec.detect(il) is None or spec.detect(ir) is None:
                continue
            cv2.imwrite(str(out_l / f"{kept:03d}.png"), il)
            cv2.imwrite(str(out_r / f"{kept:03d}.png"), ir)
            kept += 1
            last = time.monotonic()
            print(f"pair {kept}/{args.count} saved; move the board")
    finally:
        left.release()
        right.release()
    print(f"now: fusiond stereo calibrate --left {out_l} --right {out_r} --board {args.board} --square-mm S "
          f"--out calib.json")
    return 0


def _measure(args) -> int:
    import cv2

    from stereo.calibration import StereoCalibration
    from stereo.pipeline import VisualController

    calib = StereoCalibration.load(args.calib)
    il, ir = cv2.imread(args.left), cv2.imread(args.right)
    if il is None or ir is None:
        raise SystemExit(f"fusiond stereo: cannot read {args.left if il is None else args.right}")
    m = VisualController(calib).process(il, ir)
    print(json.dumps({"p": None if m.p is None else m.p.tolist(), "e": m.e, "n": m.n, "reason": m.reason,
                      "blobs_left": len(m.left), "blobs_right": len(m.right)}))
    return 0 if m.p is not None else 1


def _render(args) -> int:
    import cv2

    from stereo.board import parse_board_spec
    from stereo.synthetic import SyntheticRig, board_pairs, distractor_pair, render_markers

    if args.count < 1:
        raise ValueError(f"--count must be >= 1, got {args.count}")
    k = (tuple(args.dist) + (0.0,) * 5)[:5]
    rig = SyntheticRig(dist=(k[0], k[1], 0.0, 0.0, 0.0))
    calib = rig.calibration()
    out = Path(args.out)
    (out / "left").mkdir(parents=True, exist_ok=True)
    (out / "right").mkdir(parents=True, exist_ok=True)
    if args.what == "boards":
        spec = parse_board_spec(args.board, args.square_mm, args.marker_mm, args.dict)
        pairs = board_pairs(rig, spec, args.count, seed=args.seed)
    else:
        rng = np.random.default_rng(args.seed)
        balls = distractor_pair(rng, 45.0, [75.0, 10.0, 420.0]) if args.distractors else np.zeros((0, 3))
        axis = np.array([0.15, -1.0, 0.2]) / np.linalg.norm([0.15, -1.0, 0.2])
        pairs, rows = [], []
        for i in range(args.count):
            t = i / 20.0
            at = lambda t: (np.array([20.0 + args.speed_mm_s * t, 20.0, 420.0]) +
                            np.outer(calib.stylus.marker_offsets_mm, axis))
            tr = t + args.skew_ms * 1e-3
            pairs.append(render_markers(calib, np.vstack([at(t), balls]), seed=args.seed * 1000 + i,
                                        points_right=np.vstack([at(tr), balls])))
            rows.append((i, t, *(np.array([20.0 + args.speed_mm_s * t, 20.0, 420.0]))))
        with open(out / "truth.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "t_s", "x_rig", "y_rig", "z_rig"])
            w.writerows(rows)
    for i, (left, right) in enumerate(pairs):
        cv2.imwrite(str(out / "left" / f"{i:03d}.png"), left)
        cv2.imwrite(str(out / "right" / f"{i:03d}.png"), right)
    calib.save(out / "calib.json")
    print(f"{len(pairs)} {args.what} pairs -> {out}/left, {out}/right; the exact calibration -> {out}/calib.json")
    if args.what == "scene":
        print(f"try: fusiond stereo run --left {out}/left/%03d.png --right {out}/right/%03d.png "
              f"--calib {out}/calib.json --frames {len(pairs)} --verbose")
    else:
        print(f"try: fusiond stereo calibrate --left {out}/left --right {out}/right --board {args.board} "
              f"--square-mm {args.square_mm:g} --out {out}/estimated.json")
    return 0


def main(args: argparse.Namespace) -> int:
    try:
        return {"calibrate": _calibrate, "run": _run, "locate": _locate, "register": _register,
                "measure": _measure, "capture": _capture, "render": _render}[args.action](args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"fusiond stereo {args.action}: {exc}", file=sys.stderr)
        return 2
