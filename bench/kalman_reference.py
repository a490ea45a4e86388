#!/usr/bin/env python3
"""What a classical filter reaches under the daemon's latency: a reference for the accuracy targets.

The daemon's position target (MAE <= 0.3 mm against the truth, >= 3x better than
holding the newest fix, stereo latency 35 ms, occlusions on) is judged through
the learned cells (``bench/accuracy.py``).  This script asks whether the
simulated sensors allow it at all, by running the loosely-coupled Kalman filter
of :mod:`fusiond.learn.kalman` (IMU prediction; DMP and stereo updates;
accelerometer bias, IMU-to-DMP misalignment and lever arm estimated) on the
same sessions with the same information a real-time pose has:

* the filter runs over the whole stream with every measurement applied at its
  sample instant (``run_kalman``; DMP stamps moved back by the offline lag
  estimate, as the shipped cell's training labels were);
* the estimate at IMU sample ``i`` (arrived at ``a_i``) is the filter's state
  after the newest stereo fix that had *arrived* by ``a_i`` (sampled at ``s``,
  the first IMU sample at or after ``s`` is ``j``), propagated open-loop with
  the IMU from ``j`` to ``i`` (:func:`~fusiond.learn.kalman.open_loop_increments`).
  DMP fixes arrive within ~1-3 ms and are taken as in the filter.

It prints, per session and as medians: the filter's position MAE against the
truth, holding the newest fix (the same baseline as ``bench/accuracy.py``), and
their ratio, over all poses and over the poses in vision (newest fix at most
100 ms old: the filter has no coasting rule, so occlusions let it drift); run ``bench/accuracy.py`` for the daemon's own figures on the
same seeds; the daemon's own poses (shipped models, default ``FusionConfig``,
replayed) are scored on the same poses beside it.  The filter is tuned once (``KalmanConfig()``), not per session.

Usage::

    .venv/bin/python bench/kalman_reference.py                 # seeds 2000-2004
    .venv/bin/python bench/kalman_reference.py --seeds 2000 --duration 30
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from accuracy import EVAL_SEEDS, TARGET_POS_MM, TARGET_RATIO, make_session  # noqa: E402

VISION_STEPS = 20  # poses at most this many IMU steps past the newest fix count as "in vision"


def kalman_estimates(rec, dev: int = 0) -> dict:
    """The latency-aware Kalman reference's tip estimate at every IMU sample of a recording.

    Returns
    -------
    dict
        ``imu_seq`` (K,) and ``p`` (K, 3) mm (NaN where it has no estimate yet), ``steps`` (K,)
        IMU steps past the newest fix that had arrived (-1 where none had), ``lever_mm`` the
        filter's final lever-arm estimate.
    """
    from fusiond.learn.kalman import open_loop_increments, run_kalman
    from fusiond.learn.labels import _map_stream, stylus_series
    from fusiond.learn.lag import shift_dmp_stamps
    from fusiond.learn.windows import WindowConfig

    shift_dmp_stamps(rec)
    series = stylus_series(rec, dev, WindowConfig(target="orientation", m=10, n=2))
    dmp, pos = rec.dmp[dev], rec.pos[dev]
    t_pos = _map_stream(pos)
    track = run_kalman(series.t, series.imu, _map_stream(dmp), dmp["q"], t_pos, pos["p"])

    # arrival of each IMU sample of the series (the pose's instant)
    imu = rec.imu[dev]
    arrival_by_seq = dict(zip(imu["seq"].tolist(), imu["arrival"].tolist()))
    a_imu = np.array([arrival_by_seq[int(s)] for s in series.imu_seq], dtype=np.int64)

    # newest valid stereo fix arrived by each pose: its sample instant -> IMU index j
    ok = np.all(np.isfinite(pos["p"]), axis=1)
    order = np.argsort(pos["arrival"][ok], kind="stable")
    arr_fix, t_fix = pos["arrival"][ok][order], t_pos[ok][order]
    newest_t = np.maximum.accumulate(t_fix)  # fixes arrive in order; guard anyway
    idx = np.searchsorted(arr_fix, a_imu, side="right") - 1
    have = idx >= 0
    j = np.full(series.t.size, -1)
    j[have] = np.searchsorted(series.t, newest_t[idx[have]], side="left")
    i = np.arange(series.t.size)
    use = have & (j >= 0) & (j <= i) & np.isfinite(track.x[np.maximum(j, 0), 0])
    est = np.full((series.t.size, 3), np.nan)
    est[use & (j == i)] = track.p[i[use & (j == i)]]
    for n in np.unique(i[use] - j[use]):
        if n == 0:
            continue
        sel = use & (i - j == n)
        ends = i[sel]
        est[sel] = track.p[ends - n] + open_loop_increments(track, series.t, series.imu, ends, int(n), "position")
    steps = np.where(use, i - j, -1)
    return {"imu_seq": np.asarray(series.imu_seq, dtype=np.int64), "p": est, "steps": steps,
            "lever_mm": track.lever[-1].tolist()}


def latency_aware_kalman(path: Path, dev: int = 0, daemon: bool = True) -> dict:
    """Position MAE (mm) of the latency-aware Kalman estimate and of holding the newest fix, against the truth."""
    from fusiond.metrics import hold_newest
    from fusiond.recording import load_recording

    rec = load_recording(path)
    k = kalman_estimates(rec, dev)
    truth = rec.truth[dev]
    truth_by_seq = {int(s): n for n, s in enumerate(truth["imu_seq"])}
    k_truth = np.array([truth_by_seq.get(int(s), -1) for s in k["imu_seq"]])
    imu = rec.imu[dev]
    arrival_by_seq = dict(zip(imu["seq"].tolist(), imu["arrival"].tolist()))
    a_imu = np.array([arrival_by_seq[int(s)] for s in k["imu_seq"]], dtype=np.int64)
    good = (k_truth >= 0) & np.all(np.isfinite(k["p"]), axis=1)
    tp = truth["p"][k_truth[good]]
    e_kf = np.abs(k["p"][good] - tp).mean(axis=1)
    hp, vp = hold_newest(a_imu[good], rec.pos[dev]["arrival"], rec.pos[dev]["p"])
    e_hold = np.abs(hp - tp).mean(axis=1)
    vis = k["steps"][good] <= VISION_STEPS  # the newest fix at most 100 ms (200 Hz) old: no occlusion
    out = {"kalman_mm": float(e_kf.mean()), "hold_mm": float(e_hold[vp].mean()), "poses": int(good.sum()),
           "kalman_vis_mm": float(e_kf[vis].mean()), "hold_vis_mm": float(e_hold[vis & vp].mean()),
           "vision_share": float(vis.mean())}
    if daemon:
        # the daemon's poses (shipped models, default FusionConfig) on the same poses
        from fusiond.replay import replay

        res = replay(path)
        mine = {pe.imu_seq: pe.p for pe in res.poses if pe.dev == dev}
        seqs = k["imu_seq"][good]
        has = np.array([int(q) in mine for q in seqs])
        dp = np.array([mine[int(q)] for q in seqs[has]])
        e_d = np.abs(dp - tp[has]).mean(axis=1)
        out["daemon_mm"] = float(e_d.mean())
        out["daemon_vis_mm"] = float(e_d[vis[has]].mean())
    out["steps_ahead_median"] = float(np.median(k["steps"][good]))
    out["lever_mm"] = k["lever_mm"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(EVAL_SEEDS))
    ap.add_argument("--duration", type=float, default=60.0, help="session length, s")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    rows = []
    with tempfile.TemporaryDirectory(prefix="fusiond-kf-") as tmp:
        for seed in args.seeds:
            path = Path(tmp) / f"s{seed}.mcap"
            make_session(seed, args.duration, path)
            r = latency_aware_kalman(path)
            rows.append(r)
            print(f"seed {seed}: Kalman through the latency {r['kalman_mm']:.3f} mm, hold newest fix "
                  f"{r['hold_mm']:.3f} mm ({r['hold_mm'] / r['kalman_mm']:.1f}x), {r['poses']} poses, "
                  f"{r['steps_ahead_median']:.0f} IMU steps past the newest fix (median); in vision "
                  f"({100 * r['vision_share']:.0f} % of poses) {r['kalman_vis_mm']:.3f} vs hold {r['hold_vis_mm']:.3f} mm"
                  + (f"; the daemon {r['daemon_mm']:.3f} mm, in vision {r['daemon_vis_mm']:.3f}" if "daemon_mm" in r else ""),
                  flush=True)
    kf = statistics.median(r["kalman_mm"] for r in rows)
    hold = statistics.median(r["hold_mm"] for r in rows)
    ratio = statistics.median(r["hold_mm"] / r["kalman_mm"] for r in rows)
    print(f"\nmedian over {len(rows)} sessions: Kalman {kf:.3f} mm, hold {hold:.3f} mm, ratio {ratio:.1f}x; "
          f"in vision Kalman {statistics.median(r['kalman_vis_mm'] for r in rows):.3f} mm, hold "
          f"{statistics.median(r['hold_vis_mm'] for r in rows):.3f} mm"
          + (f"; the daemon {statistics.median(r['daemon_mm'] for r in rows):.3f} mm, in vision "
             f"{statistics.median(r['daemon_vis_mm'] for r in rows):.3f} mm" if "daemon_mm" in rows[0] else ""))
    print(f"  {'MET    ' if kf <= TARGET_POS_MM else 'NOT MET'}  a classical filter reaches <= {TARGET_POS_MM} mm")
    print(f"  {'MET    ' if ratio >= TARGET_RATIO else 'NOT MET'}  a classical filter is >= {TARGET_RATIO:g}x better "
          "than holding the newest fix")
    print(f"({time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
