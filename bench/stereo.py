"""Benchmark of the visual controller: tip error and time per 640x480 frame pair, on rendered scenes.

Run: ``.venv/bin/python bench/stereo.py [--frames N] [--runs R]``.

Scenes (stereo/synthetic.py; 640x480, f 554 px, B 150 mm, 5 deg toe-in, cluttered background with red specks
and bars, noise sigma 2 grey levels; the tip follows a smooth path at 300-500 mm, up to ~200 mm/s, 20 Hz):

* ``clean``: no lens distortion, the exact calibration;
* ``distorted``: k1 -0.08, k2 0.02; the calibration is *estimated* from 12 rendered distorted chessboards, and
  the error is taken after the rigid fit a ``register`` would make (Kabsch over all tips);
* ``distractor``: two red balls 45 mm apart (a gap of the 30/55/100 mm layout) always in view, and one frame in
  four without the stylus; "wrong" counts positions more than 5 mm from the tip (the target is none);
* ``skewed``: free-running cameras, the right frame 0-33 ms after the left (uniform), the pair's truth at the mean
  of the two instants; shown for every pair (no check) and for the pairs the sender keeps (|skew| <= 5 ms).

Each run processes the whole sequence with a fresh controller and times every ``process()`` call with
``time.perf_counter``; the figure is the median over runs of the per-run median (and of the per-run 90th
percentile), on one OpenCV thread (``cv2.setNumThreads(1)``); "cpu ms" is the median CPU time of the thread
(``time.thread_time_ns``), which leaves out the time other work on a shared machine held the core.  "window" is the default pipeline (the search window
while tracking), "full" always searches the whole frame.  The machine is shared: the load average is printed
before and after, and the figures are only as quiet as it was.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

# this script is called stereo.py: keep its folder off the path so that "stereo" is the package
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from stereo.calibrate import calibrate_stereo  # noqa: E402
from stereo.pipeline import VisualController, VisualControllerConfig  # noqa: E402
from stereo.synthetic import SyntheticRig, chessboard_pairs, render_markers  # noqa: E402

TARGET_MS = 3.0
WRONG_MM = 5.0
MAX_SKEW_US = 5000


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def path(t: float) -> tuple[np.ndarray, np.ndarray]:
    """Tip (rig frame, mm) and unit axis at time t, s: a Lissajous path, at most ~200 mm/s."""
    tip = np.array([75.0, 20.0, 420.0]) + [50 * np.sin(2 * np.pi * 0.4 * t), 30 * np.sin(2 * np.pi * 0.5 * t + 1),
                                            60 * np.sin(2 * np.pi * 0.3 * t)]
    axis = np.array([0.25 * np.sin(2 * np.pi * 0.2 * t), -1.0, 0.2 * np.cos(2 * np.pi * 0.25 * t)])
    return tip, axis / np.linalg.norm(axis)


def markers(calib, t: float) -> np.ndarray:
    tip, axis = path(t)
    return tip + np.outer(calib.stylus.marker_offsets_mm, axis)


def build(frames: int) -> dict:
    """Rendered scenes: name -> (calibration used, [(left, right, truth tip or None, skew_us)], rig frame -> truth)."""
    rng = np.random.default_rng(0)
    dt = 0.05
    scenes = {}
    clean = SyntheticRig().calibration()
    seq = []
    for k in range(frames):
        left, right = render_markers(clean, markers(clean, k * dt), seed=k)
        seq.append((left, right, path(k * dt)[0], 0))
    scenes["clean"] = (clean, seq)

    rig_d = SyntheticRig(dist=(-0.08, 0.02, 0.0, 0.0, 0.0))
    true_d = rig_d.calibration()
    est, rep = calibrate_stereo(chessboard_pairs(rig_d, (9, 6), 20.0, n=12, seed=0), (9, 6), 20.0)
    seq = []
    for k in range(frames):
        left, right = render_markers(true_d, markers(true_d, k * dt), seed=100 + k)
        seq.append((left, right, path(k * dt)[0], 0))
    scenes["distorted"] = (est, seq)
    print(f"distorted: calibrated from 12 rendered boards, rms {rep.rms_px:.3f} px, "
          f"k1 {est.left.dist[0]:.4f} k2 {est.left.dist[1]:.4f} (true -0.08, 0.02)")

    balls = np.array([[150.0, 40.0, 380.0], [150.0, -5.0, 380.0]])  # 45 mm apart, beside the path
    seq = []
    for k in range(frames):
        hidden = k % 4 == 3
        pts = balls if hidden else np.vstack([markers(clean, k * dt), balls])
        left, right = render_markers(clean, pts, seed=200 + k)
        seq.append((left, right, None if hidden else path(k * dt)[0], 0))
    scenes["distractor"] = (clean, seq)

    seq = []
    for k in range(frames):
        skew = float(rng.uniform(0.0, 0.033))
        t = k * dt
        left, right = render_markers(clean, markers(clean, t), seed=300 + k, points_right=markers(clean, t + skew))
        seq.append((left, right, path(t + skew / 2)[0], int(skew * 1e6)))
    scenes["skewed"] = (clean, seq)
    return scenes


def kabsch_residuals(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """|R p + t - q| after the least-squares rigid fit of p onto q (mm)."""
    cp, cq = p.mean(0), q.mean(0)
    U, _, Vt = np.linalg.svd((p - cp).T @ (q - cq))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return np.linalg.norm((p - cp) @ R.T + cq - q, axis=1)


def run(calib, seq, cfg: VisualControllerConfig, runs: int):
    med, p90, cpu, results = [], [], [], None
    for _ in range(runs):
        vc = VisualController(calib, cfg)
        times, cpus, out = [], [], []
        for k, (left, right, _, _) in enumerate(seq):
            c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
            m = vc.process(left, right, 1_000_000 + 50_000 * k)
            times.append((time.perf_counter_ns() - t0) * 1e-6)
            cpus.append((time.thread_time_ns() - c0) * 1e-6)
            out.append(m)
        med.append(statistics.median(times))
        p90.append(float(np.percentile(times, 90)))
        cpu.append(statistics.median(cpus))
        results = out
    return statistics.median(med), statistics.median(p90), statistics.median(cpu), results


def errors(name, seq, results, keep=None):
    keep = keep or (lambda k: True)
    pairs = [(m.p, truth) for k, ((_, _, truth, _), m) in enumerate(zip(seq, results)) if keep(k)]
    got = [(p, tr) for p, tr in pairs if p is not None and tr is not None]
    wrong_nil_truth = sum(p is not None and tr is None for p, tr in pairs)
    if not got:
        return float("nan"), float("nan"), 0, len(pairs), wrong_nil_truth
    p = np.array([g[0] for g in got])
    q = np.array([g[1] for g in got])
    e = kabsch_residuals(p, q) if name == "distorted" else np.linalg.norm(p - q, axis=1)
    wrong = int((e > WRONG_MM).sum()) + wrong_nil_truth
    return float(np.sqrt(np.mean(e**2))), float(np.percentile(e, 95)), len(got), len(pairs), wrong


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=24, help="frame pairs per scene")
    ap.add_argument("--runs", type=int, default=3, help="timed runs per scene")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"CPU: {cpu_name()} ({os.cpu_count()} logical), Python {platform.python_version()}, OpenCV {cv2.__version__}, "
          f"1 OpenCV thread; load average before {os.getloadavg()[0]:.2f}")
    scenes = build(args.frames)
    # the scenes are rendered in the rig frame and the calibrations keep rig_to_enu = identity, so ENU = rig
    print(f"{'scene':<18}{'search':<8}{'ms median':>10}{'ms p90':>8}{'cpu ms':>8}{'rms mm':>8}{'p95 mm':>8}"
          f"{'fixes':>8}{'wrong':>7}")
    for name, (calib, seq) in scenes.items():
        for label, cfg in (("window", VisualControllerConfig()), ("full", VisualControllerConfig(window_mm=None))):
            med, p90, cpu, res = run(calib, seq, cfg, args.runs)
            rows = [(name, None)]
            if name == "skewed":
                rows = [("skewed, no check", None),
                        (f"skewed, kept", lambda k, s=seq: s[k][3] <= MAX_SKEW_US)]
            for row_name, keep in rows:
                rms, p95, n, total, wrong = errors(name, seq, res, keep)
                print(f"{row_name:<18}{label:<8}{med:>10.2f}{p90:>8.2f}{cpu:>8.2f}{rms:>8.3f}{p95:>8.3f}"
                      f"{f'{n}/{total}':>8}{wrong:>7}")
    print(f"target: median <= {TARGET_MS:g} ms per pair with the window; 'wrong' = positions > {WRONG_MM:g} mm off "
          f"(or given where the stylus is hidden), target 0; load average after {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
