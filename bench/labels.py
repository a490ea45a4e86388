#!/usr/bin/env python3
"""How close each kind of position label is to the truth: 10-step increments, per axis.

For each simulated session (the training sessions' generator, 120 s, two
styluses) the stylus series is built with every ``WindowConfig.pos_spline``
(cubic spline through the stereo fixes, GCV smoothing spline, Kalman RTS
smoother) and the label's n-step increments ``L(e) - L(e - n)`` are scored
against the truth's over the samples where every kind is defined (the first
``--skip`` samples, the filter's start, left out).  No model is involved:
this is the ceiling each label kind puts on a cell trained on it.

Usage::

    .venv/bin/python bench/labels.py                 # seed 1000 (a training session)
    .venv/bin/python bench/labels.py --seeds 1000 1001 --n 10
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusiond.learn.labels import stylus_series  # noqa: E402
from fusiond.learn.windows import POS_LABELS, WindowConfig  # noqa: E402
from fusiond.recording import load_recording, write_session  # noqa: E402
from fusiond.sim import simulate  # noqa: E402


def label_errors(path: Path, n: int, skip: int) -> dict:
    """(dev, kind) -> MAE per axis (mm) of the n-step label increment against the truth's."""
    rec = load_recording(path)
    out = {}
    for dev in sorted(rec.imu):
        series = {k: stylus_series(rec, dev, WindowConfig(target="position", n=n, samples=None, pos_spline=k))
                  for k in POS_LABELS}
        truth = series[POS_LABELS[0]].truth
        ok = np.all(np.isfinite(truth), axis=1)
        for s in series.values():
            ok &= np.all(np.isfinite(s.label), axis=1)
        ok[:skip] = False
        e = np.arange(n, truth.shape[0])
        e = e[ok[e] & ok[e - n]]
        d_true = truth[e] - truth[e - n]
        for k, s in series.items():
            out[(dev, k)] = np.abs((s.label[e] - s.label[e - n]) - d_true).mean(axis=0)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000])
    ap.add_argument("--n", type=int, default=10, help="increment length, IMU steps (the position model's ratio)")
    ap.add_argument("--skip", type=int, default=2000, help="first samples left out (the filter's start), default 10 s")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="fusiond-labels-") as tmp:
        for seed in args.seeds:
            path = Path(tmp) / f"s{seed}.mcap"
            write_session(path, simulate(seed=seed, duration_s=120.0, styluses=2))
            for (dev, kind), mae in label_errors(path, args.n, args.skip).items():
                print(f"seed {seed} dev {dev}: {kind:<9} {args.n}-step increment MAE vs truth x / y / z "
                      f"{mae[0]:.4f} / {mae[1]:.4f} / {mae[2]:.4f} mm", flush=True)
    print(f"({time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
