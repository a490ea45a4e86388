"""Accuracy of the whole daemon core on simulated sessions the shipped models never saw.

Each session (60 s, one stylus, stereo latency fixed at 35 ms, occlusions on
at the simulator's nominal 3 per minute, every other parameter drawn from its
randomisation range) is written to an MCAP recording and replayed through
:func:`fusiond.replay.replay`: the same ``Fusion`` the live daemon drives,
fed the same datagrams with the same arrival times, so the poses are the
daemon's (deterministic).  Scored against the truth channel
(:func:`fusiond.replay.accuracy_against_truth`):

* position MAE (mm, mean |e| over x, y, z) and orientation MAE (deg, angle of
  the relative rotation after removing the constant offset between the DMP
  frame and the truth frame), for the fused poses and for holding the newest
  fix that had arrived;
* the same with ``rewind=False`` (fixes applied on arrival), for the gain of
  placing fixes by sample time.

Targets (medians over sessions): position <= 0.3 mm, orientation <= 0.05 deg,
each at least 3x better than holding the newest fix.

Usage::

    .venv/bin/python bench/accuracy.py                     # shipped models, seeds 2000-2004
    .venv/bin/python bench/accuracy.py --model /tmp/m --set velocity_feedback=0.5
    .venv/bin/python bench/accuracy.py --seeds 2000 2001 --no-arrival
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusiond.core.fusion import FusionConfig  # noqa: E402

EVAL_SEEDS = (2000, 2001, 2002, 2003, 2004)  # disjoint from tools/train_shipped.py TRAIN_SEEDS (1000-1005)
TARGET_POS_MM = 0.3
TARGET_ORI_DEG = 0.05
TARGET_RATIO = 3.0


def eval_sim_config(stereo_latency_ms: float = 35.0, occlusions_per_min: float = 3.0):
    """The simulator configuration of the accuracy sessions (fixed stereo latency, occlusions on)."""
    from fusiond.sim.config import SimConfig, fixed

    base = SimConfig()
    stereo = dataclasses.replace(base.stereo, latency_ms=fixed(stereo_latency_ms),
                                 occlusions_per_min=fixed(occlusions_per_min))
    return dataclasses.replace(base, stereo=stereo)


def make_session(seed: int, duration_s: float, path: Path, sim_config=None) -> dict:
    """Simulate one single-stylus session into ``path``; returns the drawn parameters of interest."""
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    sess = simulate(seed=seed, duration_s=duration_s, styluses=1, config=sim_config or eval_sim_config())
    write_session(path, sess)
    p = sess.params[0]
    return {"dmp_latency_ms": p["dmp"].get("latency_ms"), "dmp_misalignment_deg": p["dmp"].get("misalignment_deg")}


def ori_mae_two_sided(ts, q_est, ref_ts, ref_p, ref_q) -> float:
    """Orientation MAE (deg) after removing a constant world-frame *and* a constant body-frame rotation.

    ``R_est ~= C_w R_ref C_b`` (:func:`fusiond.metrics.two_sided_offsets`): the DMP reports its
    own frame, offset from the truth in heading (world side) and by its mounting misalignment
    to the raw IMU (body side); both are constant.
    """
    from fusiond.metrics import interpolate_reference, orientation_error_deg

    _, rq, valid = interpolate_reference(ref_ts, ref_p, ref_q, ts)
    return float(orientation_error_deg(np.asarray(q_est)[valid], rq[valid], align="both").mean())


def score(path: Path, model_dir, config: FusionConfig, two_sided: bool = True) -> dict:
    """Replay ``path`` through the core with ``config``; fused and hold-newest errors, cases, wall time."""
    from fusiond.recording import load_recording
    from fusiond.replay import accuracy_against_truth, poses_to_arrays, replay

    res = replay(path, model_dir, fusion_config=config)
    acc = accuracy_against_truth(path, res.poses)[0]
    st = res.status["styluses"]["0"]
    out = {"fused": acc["fused"], "hold": acc.get("hold_newest_fix", {}), "poses": len(res.poses),
           "cases": st["cases"], "wall_s": res.wall_s, "us_per_pose": 1e6 * res.wall_s / max(len(res.poses), 1),
           "dmp_lag_est_ms": st.get("dmp_lag_ms")}
    if two_sided:
        tr = load_recording(path).truth[0]
        c = poses_to_arrays(res.poses)
        out["fused"]["ori_mae2_deg"] = ori_mae_two_sided(c["ts"], c["q"], tr["ts"], tr["p"], tr["q"])
    return out


def parse_set(items) -> dict:
    """``key=value`` FusionConfig overrides (values parsed as JSON, else kept as strings)."""
    out = {}
    for it in items or []:
        k, _, v = it.partition("=")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def run(seeds, duration_s: float, model_dir, config: FusionConfig, arrival: bool = True, log=print) -> dict:
    """Score every session (rewind, and optionally apply-on-arrival); returns rows and medians."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            path = Path(tmp) / f"acc-{seed}.mcap"
            drawn = make_session(seed, duration_s, path)
            r = score(path, model_dir, config)
            row = {"seed": seed, **drawn, **r}
            if arrival:
                row["arrival"] = score(path, model_dir, dataclasses.replace(config, rewind=False), False)["fused"]
            rows.append(row)
            f, h = r["fused"], r["hold"]
            log(f"seed {seed}: pos {f['pos_mae_mm']:.3f} mm (hold {h.get('pos_mae_mm', float('nan')):.3f})  "
                f"ori {f['ori_mae_deg']:.4f} deg (hold {h.get('ori_mae_deg', float('nan')):.4f})  "
                + (f"on arrival pos {row['arrival']['pos_mae_mm']:.3f} ori {row['arrival']['ori_mae_deg']:.4f}  "
                   if arrival else "")
                + f"ori(world+mount offsets) {f['ori_mae2_deg']:.4f}  "
                + f"[DMP lag {drawn['dmp_latency_ms']:.1f} ms, est {r['dmp_lag_est_ms']} + gyro delay, "
                  f"mount {drawn['dmp_misalignment_deg']:.1f} deg]  {r['us_per_pose']:.0f} us/pose")

    def med(get):
        return float(np.median([get(r) for r in rows]))

    summary = {
        "pos_mm": med(lambda r: r["fused"]["pos_mae_mm"]),
        "ori_deg": med(lambda r: r["fused"]["ori_mae_deg"]),
        "hold_pos_mm": med(lambda r: r["hold"]["pos_mae_mm"]),
        "hold_ori_deg": med(lambda r: r["hold"]["ori_mae_deg"]),
        "ori2_deg": med(lambda r: r["fused"]["ori_mae2_deg"]),
        "pos_p99_mm": med(lambda r: r["fused"]["pos_p99_mm"]),
        "ori_p99_deg": med(lambda r: r["fused"]["ori_p99_deg"]),
        "us_per_pose": med(lambda r: r["us_per_pose"]),
    }
    if arrival:
        summary["arrival_pos_mm"] = med(lambda r: r["arrival"]["pos_mae_mm"])
        summary["arrival_ori_deg"] = med(lambda r: r["arrival"]["ori_mae_deg"])
    return {"rows": rows, "median": summary}


def report(result: dict, log=print) -> bool:
    """Print the table and MET / NOT MET per target; True when all are met."""
    s = result["median"]
    log("")
    log(f"{'median over ' + str(len(result['rows'])) + ' sessions':<34}{'fused':>10}{'hold fix':>10}{'ratio':>8}"
        + (f"{'on arrival':>12}" if "arrival_pos_mm" in s else ""))
    for key, name, unit in (("pos", "position MAE", "mm"), ("ori", "orientation MAE (offset removed)", "deg")):
        f, h = s[f"{key}_{unit}"], s[f"hold_{key}_{unit}"]
        line = f"{name + ' ' + unit:<34}{f:>10.4f}{h:>10.4f}{h / f:>7.1f}x"
        if f"arrival_{key}_{unit}" in s:
            line += f"{s[f'arrival_{key}_{unit}']:>12.4f}"
        log(line)
    log(f"orientation MAE with the mounting offset removed too (informative): {s['ori2_deg']:.4f} deg")
    log(f"p99 error: position {s['pos_p99_mm']:.3f} mm, orientation {s['ori_p99_deg']:.4f} deg; "
        f"replay {s['us_per_pose']:.0f} us per pose")
    checks = [
        (f"position MAE <= {TARGET_POS_MM} mm", s["pos_mm"] <= TARGET_POS_MM),
        (f"orientation MAE <= {TARGET_ORI_DEG} deg", s["ori_deg"] <= TARGET_ORI_DEG),
        (f"position >= {TARGET_RATIO:g}x better than holding the newest fix", s["hold_pos_mm"] >= TARGET_RATIO * s["pos_mm"]),
        (f"orientation >= {TARGET_RATIO:g}x better than holding the newest fix",
         s["hold_ori_deg"] >= TARGET_RATIO * s["ori_deg"]),
    ]
    if "arrival_pos_mm" in s:
        log(f"rewind gain over applying fixes on arrival: position {s['arrival_pos_mm'] / s['pos_mm']:.2f}x, "
            f"orientation {s['arrival_ori_deg'] / s['ori_deg']:.2f}x")
    for name, ok in checks:
        log(f"  {'MET    ' if ok else 'NOT MET'}  {name}")
    return all(ok for _, ok in checks)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=None, help="model directory (default: the shipped models/)")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(EVAL_SEEDS))
    ap.add_argument("--duration", type=float, default=60.0, help="session length, s")
    ap.add_argument("--set", nargs="*", metavar="KEY=VALUE", help="FusionConfig overrides, e.g. velocity_feedback=0.5")
    ap.add_argument("--no-arrival", action="store_true", help="skip the apply-on-arrival comparison")
    ap.add_argument("--json", help="also write the result as JSON to this file")
    args = ap.parse_args(argv)
    config = FusionConfig(**parse_set(args.set))
    t0 = time.monotonic()
    print(f"FusionConfig overrides: {parse_set(args.set) or 'none'}")
    result = run(args.seeds, args.duration, args.model, config, arrival=not args.no_arrival)
    report(result)
    print(f"({time.monotonic() - t0:.0f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps({"config": config.to_dict(), **result}, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
