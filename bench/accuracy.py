#!/usr/bin/env python3
"""Accuracy of the whole daemon core on sessions no model trained on, per motion family, beside the baselines.

Every session (60 s, one stylus, "lab timing": stereo 35 ms late, occlusions 3 per minute
of 0.1-2 s, each controller on its own clock, every other parameter drawn from its range)
is simulated in one of the motion families (``fusiond.sim.FAMILIES``), written to MCAP and
replayed through :func:`fusiond.replay.replay`: the daemon's own ``Fusion``, fed the same
datagrams at the same arrival times, so the poses are the daemon's.  Fusion variants:

``paper``     ``FusionConfig.paper()``: the paper's cascade fusion;
``cascade``   ``FusionConfig(estimator="cascade")``: the cells with the measured deviations (the
              default until this change);
``filter``    ``FusionConfig()``: the physics-first strapdown Kalman filter (the default);
``filter+cells``  ``FusionConfig(residual_cells=True)``: the filter with the learned residual cells
              (when the model set has them: ``tools/train_residual.py``).

Baselines, on the same poses: ``hold`` (the newest fix that had arrived), ``cv`` (constant
velocity from the last two fixes that had arrived), ``kalman`` (``bench/kalman_reference.py``:
the offline loosely-coupled filter of ``fusiond.learn.kalman``, its state after the newest
fix that had arrived propagated open-loop to the pose).  Scored against the truth channel at
each pose's instant:

* position MAE (mm, mean |e| over x, y, z), overall and "in vision" (the newest fix that had
  arrived sampled at most 100 ms before the pose);
* drift inside occlusions: the median error (mean |e| over x, y, z, mm; the error norm beside it) of
  the poses 1.0-1.1 s after the newest fix;
* orientation MAE (deg) against the truth in the DMP chip's frame: both constant rotations
  (world-side heading, body-side mounting) fitted out (:func:`fusiond.metrics.two_sided_offsets`);
* the 2-sigma coverage of the poses' own ``ps`` / ``qs`` (share of error components within
  2 sigma, in vision and in occlusions);
* CPU per pose of each variant's replay (``time.process_time``, the same run, side by side).

The families the shipped cells were trained on come from their sidecar (``training_families``,
else ``general``); ``tilt`` is never trained on.  The generalization table puts each variant's
never-trained family beside its trained ones.

Usage::

    .venv/bin/python bench/accuracy.py                           # 4 families x seeds 2000-2002, ~10 min
    .venv/bin/python bench/accuracy.py --families general tilt --seeds 2000 --duration 30
    .venv/bin/python bench/accuracy.py --variants filter --set gate_chi2=25 --json out/acc.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from fusiond.core.fusion import FusionConfig  # noqa: E402

EVAL_SEEDS = (2000, 2001, 2002)  # disjoint from every training seed (tools/train_shipped.py: 1000-1005)
FAMILIES = ("general", "palpation", "reach", "tilt")
NEVER_TRAINED = "tilt"
VISION_MS = 100.0  # a pose whose newest arrived fix was sampled at most this long before it is "in vision"
DRIFT_S = (1.0, 1.1)  # poses this long after the newest fix: "1 s into an occlusion"

# targets (issue 9), judged on the default variant
TARGET_VIS_MM = 0.25
TARGET_ALL_MM = 0.4
TARGET_CV_RATIO = 1.5
TARGET_GENERALIZE = 1.3
TARGET_ORI_DEG = 0.03
TARGET_DRIFT_MM = 3.0
TARGET_COVERAGE = (0.90, 0.98)
# kept for the other benches
TARGET_POS_MM = 0.3
TARGET_RATIO = 3.0


def variants(model_dir=None) -> dict:
    """The fusion variants compared, by name (``filter+cells`` when the model set has residual cells)."""
    from fusiond.core.cells import default_model_dir
    from fusiond.core.residual import RESIDUAL_FILES

    out = {"paper": FusionConfig.paper(), "cascade": FusionConfig(estimator="cascade"), "filter": FusionConfig()}
    d = Path(model_dir) if model_dir else default_model_dir()
    if all((d / f).exists() for f in RESIDUAL_FILES.values()):
        out["filter+cells"] = FusionConfig(residual_cells=True)
    return out


def eval_sim_config(stereo_latency_ms: float = 35.0, occlusions_per_min: float = 3.0, family: str = "general"):
    """The simulator configuration of the accuracy sessions (fixed stereo latency, occlusions on)."""
    from fusiond.sim.config import SimConfig, family_config, fixed

    base = SimConfig()
    stereo = dataclasses.replace(base.stereo, latency_ms=fixed(stereo_latency_ms),
                                 occlusions_per_min=fixed(occlusions_per_min))
    return family_config(family, dataclasses.replace(base, stereo=stereo))


def make_session(seed: int, duration_s: float, path: Path, sim_config=None) -> dict:
    """Simulate one single-stylus session into ``path``; returns the drawn parameters of interest."""
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    sess = simulate(seed=seed, duration_s=duration_s, styluses=1, config=sim_config or eval_sim_config())
    write_session(path, sess)
    p = sess.params[0]
    return {"dmp_latency_ms": p["dmp"].get("latency_ms"), "dmp_misalignment_deg": p["dmp"].get("misalignment_deg"),
            "lever_mm": float(np.linalg.norm(p["imu"]["lever_arm_mm"])), "stereo_px": p["stereo"]["centroid_px"]}


def ori_mae_two_sided(ts, q_est, ref_ts, ref_p, ref_q) -> float:
    """Orientation MAE (deg) after removing a constant world-frame *and* a constant body-frame rotation."""
    from fusiond.metrics import interpolate_reference, orientation_error_deg

    _, rq, valid = interpolate_reference(ref_ts, ref_p, ref_q, ts)
    return float(orientation_error_deg(np.asarray(q_est)[valid], rq[valid], align="both").mean())


def parse_set(items) -> dict:
    """``key=value`` FusionConfig overrides (values parsed as JSON, else kept as strings)."""
    out = {}
    for it in items or []:
        k, _, v = it.partition("=")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
        if isinstance(out[k], list):
            out[k] = tuple(out[k])
    return out


# ----------------------------------------------------------------------------
# one session


def _scores(e: np.ndarray, vis: np.ndarray, drift: np.ndarray) -> dict:
    ae = np.abs(e).mean(axis=1)  # a pose's error: mean |e| over x, y, z (as every position MAE here)
    norm = np.linalg.norm(e, axis=1)
    return {"all": float(ae.mean()), "vis": float(ae[vis].mean()) if vis.any() else float("nan"),
            "occ": float(ae[~vis].mean()) if (~vis).any() else float("nan"),
            "drift": float(np.median(ae[drift])) if drift.any() else float("nan"),
            "drift_norm": float(np.median(norm[drift])) if drift.any() else float("nan"), "n_drift": int(drift.sum())}


def _cov_counts(err: np.ndarray, sigma: np.ndarray) -> list[int]:
    """Error components within 2 sigma and all components (to pool the share over sessions)."""
    from fusiond.metrics import sigma_coverage

    n = int(np.size(err))
    return [int(round(sigma_coverage(err, sigma) * n)) if n else 0, n]


def _pooled(counts) -> float:
    counts = list(counts)
    inside = sum(c[0] for c in counts)
    total = sum(c[1] for c in counts)
    return inside / total if total else float("nan")


def score_session(path: Path, configs: dict, cells, with_kalman: bool = True) -> dict:
    """Replay ``path`` with every variant and score it and the baselines on the poses they share."""
    from fusiond.learn.labels import arrived_fixes, newest_fix_age_ms
    from fusiond.metrics import (constant_velocity, heading_detrended_error_deg, hold_newest, interpolate_reference,
                                 rotations, two_sided_offsets)
    from fusiond.recording import load_recording
    from fusiond.replay import replay

    rec = load_recording(path)
    truth = rec.truth[0]
    out = {"variants": {}}
    per = {}
    for name, cfg in configs.items():
        t0 = time.process_time()
        res = replay(path, cells=cells, fusion_config=cfg)
        cpu = time.process_time() - t0
        per[name] = {p.imu_seq: p for p in res.poses if p.dev == 0}
        out["variants"][name] = {"cpu_us_per_pose": 1e6 * cpu / max(len(res.poses), 1)}
    ref_name = "filter" if "filter" in per else next(iter(per))
    seqs = set(per[ref_name])
    for d in per.values():
        seqs &= set(d)
    kal = None
    if with_kalman:
        from kalman_reference import kalman_estimates

        kal = kalman_estimates(load_recording(path))
        kp = {int(s): p for s, p in zip(kal["imu_seq"], kal["p"]) if np.all(np.isfinite(p))}
        seqs &= set(kp)
    seqs = np.array(sorted(seqs), dtype=np.int64)
    ref = per[ref_name]
    ts = np.array([ref[s].ts_us for s in seqs], dtype=np.int64)
    arr = np.array([ref[s].arrival_us for s in seqs], dtype=np.int64)
    tp, tq, valid = interpolate_reference(truth["ts"], truth["p"], truth["q"], ts)
    seqs, ts, arr, tp, tq = seqs[valid], ts[valid], arr[valid], tp[valid], tq[valid]
    # the newest valid fix that had arrived at each pose, and how long before the pose it was sampled
    fx = arrived_fixes(rec.pos[0])
    age_ms = newest_fix_age_ms(fx, arr, ts)
    vis = age_ms <= VISION_MS
    drift = (age_ms >= DRIFT_S[0] * 1000) & (age_ms < DRIFT_S[1] * 1000)
    out.update(n=int(len(seqs)), vision_share=float(vis.mean()))
    for name, poses in per.items():
        P = np.array([poses[s].p for s in seqs])
        Q = np.array([poses[s].q for s in seqs])
        e = P - tp
        sc = _scores(e, vis, drift)
        cw, cb = two_sided_offsets(Q, tq)
        oerr = (cw * rotations(tq) * cb).inv() * rotations(Q)
        sc["ori"] = float(np.degrees(oerr.magnitude()).mean())
        sc["ori_detrended"] = float(heading_detrended_error_deg(ts, Q, tq).mean())
        ps = np.array([np.nan if poses[s].p_sigma_mm is None else poses[s].p_sigma_mm for s in seqs])
        qs = np.array([np.nan if poses[s].q_sigma_deg is None else poses[s].q_sigma_deg for s in seqs])
        if np.isfinite(ps).any():
            rv = np.degrees(oerr.as_rotvec())
            # counts (error components within 2 sigma, components), pooled over the sessions in the report
            sc["cov_pos_vis"] = _cov_counts(e[vis], ps[vis])
            sc["cov_pos_occ"] = _cov_counts(e[~vis], ps[~vis])
            sc["cov_ori"] = _cov_counts(rv, qs)
            sc["sigma_pos_vis_mm"] = float(np.median(ps[vis]))
        out["variants"][name].update(sc)
    hp, vh = hold_newest(arr, fx["arrival"], fx["p"])
    cp, vc = constant_velocity(arr, ts, fx["arrival"], fx["t"], fx["p"])
    base = {"hold": (hp, vh), "cv": (cp, vc)}
    if kal is not None:
        kp_arr = np.array([kp[int(s)] for s in seqs])
        base["kalman"] = (kp_arr, np.ones(len(seqs), bool))
    out["baselines"] = {}
    for name, (p, v) in base.items():
        e = np.where(v[:, None], p - tp, np.nan)
        good = v & np.all(np.isfinite(e), axis=1)
        out["baselines"][name] = _scores(e[good], vis[good], drift[good])
    dm = rec.dmp[0]
    hq, vq = hold_newest(arr, dm["arrival"], dm["q"])
    cw, cb = two_sided_offsets(hq[vq], tq[vq])
    out["baselines"]["hold"]["ori"] = float(np.degrees(((cw * rotations(tq[vq]) * cb).inv()
                                                         * rotations(hq[vq])).magnitude()).mean())
    return out


# ----------------------------------------------------------------------------
# the run


def trained_families(model_dir=None) -> dict:
    """Per variant, the motion families its cells were trained on (their sidecars' ``training_families``).

    The cascade's cells without the key were trained on the default motion (``general``); the
    filter trains nothing, so every family but the never-trained one counts as "trained" for it,
    as for the residual cells' own training set.
    """
    from fusiond.core.cells import default_model_dir
    from fusiond.core.residual import RESIDUAL_FILES
    from fusiond.sim.config import FAMILIES as ALL

    d = Path(model_dir) if model_dir else default_model_dir()

    def fams(files, default):
        out = set()
        for f in files:
            try:
                out |= set(json.loads((d / f).read_text()).get("training_families", default))
            except (OSError, json.JSONDecodeError):
                continue
        return tuple(sorted(out)) or tuple(default)

    cascade = fams(("orientation.json", "position.json"), ["general"])
    rest = tuple(f for f in ALL if f != NEVER_TRAINED)
    return {"paper": cascade, "cascade": cascade, "filter": rest,
            "filter+cells": fams(RESIDUAL_FILES.values(), list(rest))}


def run(families, seeds, duration_s: float, configs: dict, model_dir=None, with_kalman=True, log=print) -> dict:
    """Score every (family, seed) session; returns the rows."""
    from fusiond.core.cells import load_cells

    cells = load_cells(model_dir)
    rows = []
    with tempfile.TemporaryDirectory(prefix="fusiond-acc-") as tmp:
        for fam in families:
            for seed in seeds:
                path = Path(tmp) / f"acc-{fam}-{seed}.mcap"
                drawn = make_session(seed, duration_s, path, eval_sim_config(family=fam))
                r = score_session(path, configs, cells, with_kalman)
                row = {"family": fam, "seed": seed, **drawn, **r}
                rows.append(row)
                log(_row_line(row), flush=True)
    return {"rows": rows}


def _f(x, nd=3):
    return "  -  " if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def _row_line(row: dict) -> str:
    v, b = row["variants"], row["baselines"]
    parts = [f"{row['family']:<9} {row['seed']}"]
    for name, s in v.items():
        parts.append(f"{name} {_f(s['vis'])}/{_f(s['all'])} ori {_f(s['ori'], 4)}")
    for name, s in b.items():
        parts.append(f"{name} {_f(s['vis'])}/{_f(s['all'])}")
    return "  ".join(parts) + f"  [{100 * row['vision_share']:.0f} % in vision, lever {row['lever_mm']:.0f} mm]"


def _med(values):
    vals = [x for x in values if x is not None and np.isfinite(x)]
    return statistics.median(vals) if vals else float("nan")


def report(result: dict, default: str = "filter", trained: dict | None = None, log=print) -> bool:
    """Print the tables and MET / NOT MET per target; True when every target is met."""
    rows = result["rows"]
    names = list(rows[0]["variants"])
    bases = list(rows[0]["baselines"])
    fams = list(dict.fromkeys(r["family"] for r in rows))
    log("")
    log("Position MAE in vision / overall, mm, and drift 1 s into an occlusion (median mean |e| over x, y, z, mm); "
        "medians per family")
    hdr = f"{'':<11}" + "".join(f"{n:>22}" for n in names + bases)
    log(hdr)
    for fam in fams:
        rs = [r for r in rows if r["family"] == fam]
        cells = []
        for n in names:
            cells.append(f"{_f(_med(r['variants'][n]['vis'] for r in rs))}/{_f(_med(r['variants'][n]['all'] for r in rs))}"
                         f" {_f(_med(r['variants'][n]['drift'] for r in rs), 1)}")
        for n in bases:
            cells.append(f"{_f(_med(r['baselines'][n]['vis'] for r in rs))}/{_f(_med(r['baselines'][n]['all'] for r in rs))}"
                         f" {_f(_med(r['baselines'][n]['drift'] for r in rs), 1)}")
        log(f"{fam:<11}" + "".join(f"{c:>22}" for c in cells))
    log("")
    log("Orientation MAE, both constant rotations fitted out, deg (and, informative, with the DMP's linear heading "
        "drift fitted out too); medians per family")
    log(f"{'':<11}" + "".join(f"{n:>20}" for n in names) + f"{'hold':>12}")
    for fam in fams:
        rs = [r for r in rows if r["family"] == fam]
        vals = [f"{_f(_med(r['variants'][n]['ori'] for r in rs), 4)} ({_f(_med(r['variants'][n]['ori_detrended'] for r in rs), 4)})"
                for n in names]
        log(f"{fam:<11}" + "".join(f"{v:>20}" for v in vals) + f"{_f(_med(r['baselines']['hold']['ori'] for r in rs), 4):>12}")
    trained = trained or {}
    nt = [r for r in rows if r["family"] == NEVER_TRAINED]
    log("")
    log(f"Generalization: each variant's trained families vs the never-trained one ({NEVER_TRAINED}); medians, "
        "position overall mm / orientation deg")
    for n in names:
        fam_n = trained.get(n, ("general",))
        tr = [r for r in rows if r["family"] in fam_n]
        a, b = _med(r["variants"][n]["all"] for r in tr), _med(r["variants"][n]["all"] for r in nt)
        oa, ob = _med(r["variants"][n]["ori"] for r in tr), _med(r["variants"][n]["ori"] for r in nt)
        log(f"  {n:<13} trained ({', '.join(fam_n)}) {_f(a)} / {_f(oa, 4)}   never trained {_f(b)} / {_f(ob, 4)}   "
            f"ratio {_f(b / a if a else float('nan'), 2)}x / {_f(ob / oa if oa else float('nan'), 2)}x")
    d = default
    tr = [r for r in rows if r["family"] in trained.get(d, ("general",))]
    cov = [r["variants"][d] for r in rows if "cov_pos_vis" in r["variants"][d]]
    log("")
    log("CPU per pose (replay, same run; medians): " + ", ".join(
        f"{n} {_med(r['variants'][n]['cpu_us_per_pose'] for r in rows):.0f} us" for n in names)
        + f" on {platform.processor() or platform.machine()}")
    if cov:
        occ_n = sum(c["cov_pos_occ"][1] for c in cov) // 3
        log(f"2-sigma coverage ({d}, every pose's error components pooled over the sessions): position in vision "
            f"{100 * _pooled(c['cov_pos_vis'] for c in cov):.1f} %, in occlusions {100 * _pooled(c['cov_pos_occ'] for c in cov):.1f} % "
            f"({occ_n} poses), orientation {100 * _pooled(c['cov_ori'] for c in cov):.1f} % "
            f"(median sigma in vision {_med(c['sigma_pos_vis_mm'] for c in cov):.3f} mm)")
    # targets
    v = [r["variants"][d] for r in rows]
    checks = []
    for grp, rs in (("trained", tr), ("never trained", nt)):
        if not rs:
            continue
        checks.append((f"{grp}: position in vision <= {TARGET_VIS_MM} mm ({_f(_med(r['variants'][d]['vis'] for r in rs))})",
                       _med(r["variants"][d]["vis"] for r in rs) <= TARGET_VIS_MM))
        checks.append((f"{grp}: position overall <= {TARGET_ALL_MM} mm ({_f(_med(r['variants'][d]['all'] for r in rs))})",
                       _med(r["variants"][d]["all"] for r in rs) <= TARGET_ALL_MM))
        checks.append((f"{grp}: orientation <= {TARGET_ORI_DEG} deg ({_f(_med(r['variants'][d]['ori'] for r in rs), 4)})",
                       _med(r["variants"][d]["ori"] for r in rs) <= TARGET_ORI_DEG))
    if "kalman" in bases:
        worse = [f"{r['family']}/{r['seed']}" for r in rows if not r["variants"][d]["all"] < r["baselines"]["kalman"]["all"]]
        checks.append((f"every session better than the Kalman reference overall ({len(rows) - len(worse)}/{len(rows)}"
                       + (f"; not: {', '.join(worse)}" if worse else "") + ")", not worse))
    worse = [f"{r['family']}/{r['seed']}" for r in rows
             if not r["baselines"]["cv"]["all"] >= TARGET_CV_RATIO * r["variants"][d]["all"]]
    checks.append((f"every session >= {TARGET_CV_RATIO}x better than constant velocity ({len(rows) - len(worse)}/{len(rows)}"
                   + (f"; not: {', '.join(worse)}" if worse else "") + ")", not worse))
    if tr and nt:
        for key, what in (("all", "position"), ("ori", "orientation")):
            a, b = _med(r["variants"][d][key] for r in tr), _med(r["variants"][d][key] for r in nt)
            checks.append((f"never-trained family within {TARGET_GENERALIZE}x of the trained, {what} ({b / a:.2f}x)",
                           b <= TARGET_GENERALIZE * a))
    dr = _med(x["drift"] for x in v)
    checks.append((f"drift 1 s into an occlusion <= {TARGET_DRIFT_MM} mm (median {_f(dr, 2)} mm, error norm "
                   f"{_f(_med(x['drift_norm'] for x in v), 2)} mm, over {sum(x['n_drift'] for x in v)} poses)",
                   dr <= TARGET_DRIFT_MM))
    if cov:
        lo, hi = TARGET_COVERAGE
        cv_ = [_pooled(c["cov_pos_vis"] for c in cov), _pooled(c["cov_pos_occ"] for c in cov), _pooled(c["cov_ori"] for c in cov)]
        checks.append((f"2-sigma coverage in {100 * lo:.0f}-{100 * hi:.0f} % (position in vision / occlusions, "
                       f"orientation: {' / '.join(f'{100 * c:.1f}' for c in cv_)} %)", all(lo <= c <= hi for c in cv_)))
    if "cascade" in names:
        cf, cc = _med(r["variants"][d]["cpu_us_per_pose"] for r in rows), _med(r["variants"]["cascade"]["cpu_us_per_pose"] for r in rows)
        checks.append((f"CPU per pose no higher than the cascade's, side by side ({cf:.0f} vs {cc:.0f} us)", cf <= cc))
    log("")
    log(f"Targets ({d}):")
    for name, ok in checks:
        log(f"  {'MET    ' if ok else 'NOT MET'}  {name}")
    return all(ok for _, ok in checks)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=None, help="model directory (default: the shipped models/)")
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), help=f"motion families (default: {' '.join(FAMILIES)})")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(EVAL_SEEDS))
    ap.add_argument("--duration", type=float, default=60.0, help="session length, s")
    ap.add_argument("--variants", nargs="+", default=None,
                    help="fusion variants (default: all of paper cascade filter, and filter+cells when there are residual cells)")
    ap.add_argument("--set", nargs="*", metavar="KEY=VALUE", help="FusionConfig overrides of the filter variant")
    ap.add_argument("--no-kalman", action="store_true", help="skip the Kalman reference baseline")
    ap.add_argument("--json", help="also write the result as JSON to this file")
    ap.add_argument("--report", metavar="JSON", help="print the tables of an earlier --json result (no run)")
    args = ap.parse_args(argv)
    if args.report:
        saved = json.loads(Path(args.report).read_text())
        names = list(saved["rows"][0]["variants"])
        report(saved, "filter" if "filter" in names else names[0], trained_families(saved["args"].get("model")))
        return 0
    from fusiond.sim.config import FAMILIES as KNOWN

    bad = [f for f in args.families if f not in KNOWN]
    if bad:
        ap.error(f"unknown family {', '.join(bad)}; choose from {', '.join(KNOWN)}")
    configs = variants(args.model)
    if args.set:
        configs["filter"] = dataclasses.replace(configs["filter"], **parse_set(args.set))
    if args.variants:
        unknown = [v for v in args.variants if v not in configs]
        if unknown:
            ap.error(f"unknown variant {', '.join(unknown)}; choose from {', '.join(configs)}")
        configs = {k: configs[k] for k in args.variants}
    t0 = time.monotonic()
    print(f"families {' '.join(args.families)}, seeds {' '.join(map(str, args.seeds))}, {args.duration:g} s each; "
          f"variants {', '.join(configs)}; filter overrides: {parse_set(args.set) or 'none'}")
    result = run(args.families, args.seeds, args.duration, configs, args.model, not args.no_kalman)
    default = "filter" if "filter" in configs else next(iter(configs))
    report(result, default, trained_families(args.model))
    print(f"({time.monotonic() - t0:.0f} s)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"args": vars(args), **result}, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
