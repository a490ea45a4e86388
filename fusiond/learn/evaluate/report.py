"""The Markdown report of a results dict (:func:`write_report`), its target checks and wording."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from fusiond.shared import jsonable


def capped_models(res: dict) -> list[str]:
    """Names of the models whose training the wall-clock safety cap cut short (not reproducible)."""
    out = [f"OCasLSTM n={n}" for n in sorted(res["orientation"], key=int)
           if res["orientation"][n].get("stop") == "time_cap"]
    return out + [f"PCasLSTM {i}" for i, r in res["position"].items() if r.get("stop") == "time_cap"]


def _row(v, fmt="{:.4f}") -> str:
    return " | ".join("n/a" if not np.isfinite(x) else fmt.format(x) for x in v)


def _pry(v) -> list[float]:
    """[yaw, pitch, roll] -> [pitch, roll, yaw] (the paper's column order)."""
    return [v[1], v[2], v[0]]


def target_checks(res: dict) -> list[dict]:
    """The brief's targets, each with the measured figure and whether it is met."""
    checks = []
    ori = res["orientation"]
    for n, lim in (("2", 0.01), ("10", 0.02)):
        if n in ori:
            worst = max(ori[n]["ocaslstm"]["label"])
            checks.append({"what": f"OCasLSTM n={n}: MAE per axis vs DMP labels <= {lim} deg", "limit": lim,
                           "measured": worst, "met": worst <= lim})
    for init, r in res["position"].items():
        worst_l = max(max(u["label"]) for u in r["units"])
        worst_t = max(max(u["truth"]) for u in r["units"])
        checks.append({"what": f"PCasLSTM {init}: every unit, MAE per axis vs stereo labels <= 0.5 mm",
                       "limit": 0.5, "measured": worst_l, "met": worst_l <= 0.5})
        checks.append({"what": f"PCasLSTM {init}: every unit, MAE per axis vs truth <= 0.3 mm",
                       "limit": 0.3, "measured": worst_t, "met": worst_t <= 0.3})
    for n, r in ori.items():
        for b in ("constant_velocity", "strapdown"):
            mine, theirs = r["ocaslstm"]["label"], r["baselines"][b]["label"]
            ok = all(a < c for a, c in zip(mine, theirs))
            checks.append({"what": f"OCasLSTM n={n} beats {b} on every axis (labels)", "limit": None,
                           "measured": float(max(a / c for a, c in zip(mine, theirs))), "met": ok})
    for init, r in res["position"].items():
        for b in ("constant_velocity", "strapdown"):
            mine, theirs = r["units"][-1]["label"], r["baselines"][b]["label"]
            ok = all(a < c for a, c in zip(mine, theirs))
            checks.append({"what": f"PCasLSTM {init} (last unit) beats {b} on every axis (labels)", "limit": None,
                           "measured": float(max(a / c for a, c in zip(mine, theirs))), "met": ok})
    return checks


def kalman_comparison(res: dict) -> list[str]:
    """Plain sentences: each learned model against the Kalman filter, per reference (label, truth)."""
    lines = []
    for n in sorted(res["orientation"], key=int):
        r = res["orientation"][n]
        parts = []
        for kname, label in (("kalman", "filter"), ("kalman_open_loop", "open loop")):
            for ref in ("label", "truth"):
                mine, kf = np.mean(r["ocaslstm"][ref]), np.mean(r["baselines"][kname][ref])
                parts.append(f"{label} vs {ref}: {mine:.4f} against {kf:.4f} deg "
                             f"({'better' if mine < kf else 'worse'}, x{mine / kf:.2f})")
        lines.append(f"OCasLSTM n={n}, mean over axes: " + "; ".join(parts) + ".")
    for init, r in res["position"].items():
        parts = []
        for kname, label in (("kalman", "filter"), ("kalman_open_loop", "open loop")):
            for ref in ("label", "truth"):
                mine, kf = np.mean(r["units"][-1][ref]), np.mean(r["baselines"][kname][ref])
                parts.append(f"{label} vs {ref}: {mine:.3f} against {kf:.3f} mm "
                             f"({'better' if mine < kf else 'worse'}, x{mine / kf:.2f})")
        lines.append(f"PCasLSTM {init} (last unit), mean over axes: " + "; ".join(parts) + ".")
    return lines


def training_rule(cfg: dict) -> str:
    """One sentence: how the models were trained (fixed epochs, learning-rate rule, early stopping, the cap)."""
    ep = cfg["ori_epochs"]
    if isinstance(ep, int):
        ori = f"{ep} epoch{'s' * (int(ep) != 1)} at every ratio"
    else:
        ori = ", ".join(f"n={int(r)}: {int(e)}" for r, e in sorted((int(r), int(e)) for r, e in ep)) + " epochs"

    def lr(key):
        if cfg.get(key, "constant") == "cosine":
            return (f"a cosine learning-rate decay over the model's epochs from {cfg['lr']:g} to "
                    f"{cfg['lr'] * cfg['lr_final']:.2g}")
        return f"a constant learning rate of {cfg['lr']:g}"

    return (f"Models are trained with Adam for a fixed number of epochs (OCasLSTM {ori}, {lr('ori_lr_schedule')}; "
            f"PCasLSTM {cfg['pos_epochs']} epoch{'s' * (cfg['pos_epochs'] != 1)}, {lr('pos_lr_schedule')}), "
            f"stopping early when the validation loss has not improved for {cfg['patience']} "
            f"epoch{'s' * (cfg['patience'] != 1)} (the best validation weights are restored). With fixed seeds "
            f"and one torch thread the "
            f"results are a function of the code and this configuration only: rerunning the command gives the "
            f"same numbers. The wall-clock limit per model ({cfg['ori_minutes']:g} min OCasLSTM, "
            f"{cfg['pos_minutes']:g} min PCasLSTM) is only a safety cap: a model that hits it is named in the "
            f"timing section above, and its figures are not reproducible.")


def label_description(res: dict) -> list[str]:
    """Plain sentences: which labels the run used, each departure from the paper named as one."""
    cfg = res["config"]
    lag, spline = cfg.get("dmp_lag"), cfg.get("pos_spline", "cubic")
    out = []
    if lag == "estimate":
        shifts = [v for s in res.get("data", {}).get("dmp_shift_ms", []) or [] if s for v in s.values()]
        span = f" (here {min(shifts):.1f} to {max(shifts):.1f} ms)" if shifts else ""
        out.append("**Orientation labels: a deviation from the paper.** The labels are still the DMP's "
                   "quaternions, but each device's DMP time stamps were first moved back by that device's lag "
                   f"estimated over the whole recording{span}: the lag of the DMP behind the raw gyro, found by "
                   "matching the DMP's rotations with the integrated gyro's (`fusiond/learn/lag.py`), plus the "
                   "gyro's own low-pass filter delay. The simulated DMP reports the orientation of 5-20 ms "
                   "earlier, so uncorrected labels are shifted against the IMU windows they are paired with. "
                   "The Kalman filter's DMP updates sit at the same corrected instants. The targets are unchanged.")
    else:
        out.append("Orientation labels: the DMP's quaternions at the DMP's own time stamps, as the paper.")
    if spline == "smoothing":
        out.append("**Position labels: a deviation from the paper.** The labels are still the stereo fixes, but "
                   "interpolated with a cubic smoothing spline per axis (its smoothing chosen by generalised "
                   "cross-validation) instead of the interpolating cubic spline, which averages out part of the "
                   "stereo noise. The targets are unchanged.")
    elif spline == "kalman":
        out.append("**Position labels: a deviation from the paper.** The labels are the tip track of a "
                   "Rauch-Tung-Striebel smoother over the loosely-coupled Kalman filter (`fusiond/learn/kalman.py`: "
                   "the stylus' own IMU, DMP and stereo fixes, forward and backward; no truth), over the same runs "
                   "of fixes as the splines; the initialization's previous increments come from the GCV smoothing "
                   "spline, as the daemon's come from smoothed fixes. The targets are unchanged.")
    else:
        out.append("Position labels: the stereo fixes through an interpolating cubic spline, as the paper.")
    return [" ".join(out[:1]), "", " ".join(out[1:])]


def write_report(res: dict, out: str | Path, figures: dict[str, str], command: str) -> Path:
    """Write the Markdown report (tables, figures, baselines, data, timings, the command) to ``out``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rel = {k: os.path.relpath(v, out.parent) for k, v in figures.items()}
    cfg = res["config"]
    L = []
    a = L.append
    a("# fusiond evaluation: Table 1, Fig. 4, Fig. 5 and baselines")
    a("")
    a(f"Generated by `{command}` in {res['timings']['total'] / 60:.1f} min "
      f"({res['timings']['total']:.0f} s) on the project machine (2 shared cores).")
    a("Every number below is measured on the **test split**: the last tenth (in time) of every session's "
      "stylus series; no model trained on it, early stopping used the validation tenth before it, and "
      "normalisation statistics come from the training part only. A window belongs to a split only if "
      "its whole extent (the IMU samples and every label it uses) lies inside it.")
    a("")
    a("MAE is the mean absolute error of the n-step increment per axis, over the test windows, "
      "against the labels (DMP orientation, stereo position, spline-interpolated at the IMU instants: "
      "as the paper scores) and against the simulator's ground truth.")
    a("")
    for line in label_description(res):
        a(line)
    a("")
    # targets
    a("## Targets")
    a("")
    a("| target | measured | met |")
    a("|---|---|---|")
    for c in target_checks(res):
        meas = f"{c['measured']:.4f}" if c["limit"] is not None else f"worst ratio to baseline {c['measured']:.2f}"
        a(f"| {c['what']} | {meas} | {'yes' if c['met'] else '**no**'} |")
    a("")
    a("### Compared with the Kalman filter")
    a("")
    a("Two ways to score the filter: *filter* differences its causal estimate at the window's ends, so it has "
      "used every measurement up to the window's end, including the stereo fix (20 Hz) and the DMP samples "
      "inside the last n steps, which the learned models never see as labels; *open loop* propagates its state "
      "at the start of the last n steps with the IMU alone (and the attitude filter's orientation, as the "
      "models get the window's DMP orientation): the models' own information setting.")
    a("")
    for line in kalman_comparison(res):
        a(f"- {line}")
    a("")
    a("### How far the labels themselves are from the truth (MAE of the label increment vs the truth increment)")
    a("")
    a("| model | n | per axis |")
    a("|---|---|---|")
    for n in sorted(res["orientation"], key=int):
        a(f"| OCasLSTM (yaw / pitch / roll deg) | {n} | "
          f"{_row(res['orientation'][n]['label_vs_truth']).replace(' | ', ' / ')} |")
    if res["position"]:
        r0 = next(iter(res["position"].values()))
        floor = _row(r0["label_vs_truth"], "{:.3f}").replace(" | ", " / ")
        a(f"| PCasLSTM (x / y / z mm) | {cfg['pos_ratio']} | {floor} |")
    a("")
    # table 1
    a("## Table 1: OCasLSTM orientation MAE (deg), against the DMP labels")
    a("")
    a("| ratio n | pitch | roll | yaw | mean \\|increment\\| (p/r/y) | epochs | train s |")
    a("|---|---|---|---|---|---|---|")
    for n in sorted(res["orientation"], key=int):
        r = res["orientation"][n]
        inc = _row(_pry(r["mean_abs_increment"]), "{:.3f}").replace(" | ", " / ")
        ep = f"{r['epochs']} (**cap hit**)" if r.get("stop") == "time_cap" else f"{r['epochs']}"
        a(f"| {n} | {_row(_pry(r['ocaslstm']['label']))} | {inc} | {ep} | {r['train_seconds']:.0f} |")
    a("")
    a("Against the simulator's truth (the DMP labels themselves lag and drift: see the label-vs-truth table above):")
    a("")
    a("| ratio n | pitch | roll | yaw |")
    a("|---|---|---|---|")
    for n in sorted(res["orientation"], key=int):
        a(f"| {n} | {_row(_pry(res['orientation'][n]['ocaslstm']['truth']))} |")
    a("")
    a("### Baselines on the same windows (pitch / roll / yaw, deg)")
    a("")
    names = ("zero_order_hold", "constant_velocity", "strapdown", "kalman", "kalman_open_loop")
    a("| ratio n | reference | " + " | ".join(["OCasLSTM"] + list(names)) + " |")
    a("|---|---|" + "---|" * (len(names) + 1))
    for n in sorted(res["orientation"], key=int):
        r = res["orientation"][n]
        for ref in ("label", "truth"):
            cells = [_row(_pry(r["ocaslstm"][ref]), "{:.4f}").replace(" | ", " / ")]
            cells += [_row(_pry(r["baselines"][b][ref]), "{:.4f}").replace(" | ", " / ") for b in names]
            a(f"| {n} | {ref} | " + " | ".join(cells) + " |")
    a("")
    if "table1" in rel:
        a(f"![Table 1 as a plot]({rel['table1']})")
        a("")
    # generalization
    gen = res.get("generalize")
    if gen:
        a(f"## Generalization: scored on a motion family no model trained on ({gen['family']})")
        a("")
        a(f"Every model trained on the default motion (`general`) is also scored on every window of "
          f"{len(gen['seeds'])} session(s) of the `{gen['family']}` family (seeds "
          f"{', '.join(map(str, gen['seeds']))}), against its labels; the ratio is that MAE over the model's "
          "own test-split MAE, per axis (1.0: generalizes fully).")
        a("")
        a("| model | test split (trained family) | never-trained family | ratio |")
        a("|---|---|---|---|")
        for n in sorted(res["orientation"], key=int):
            g = res["orientation"][n].get("generalization") or {}
            if g:
                a(f"| OCasLSTM n={n} (p / r / y deg) | {_row(_pry(g['trained']['label']), '{:.4f}').replace(' | ', ' / ')} | "
                  f"{_row(_pry(g['score']['label']), '{:.4f}').replace(' | ', ' / ')} | "
                  f"{_row(_pry(g['ratio_label']), '{:.2f}').replace(' | ', ' / ')} |")
        for init, r in res["position"].items():
            g = r.get("generalization") or {}
            if g:
                a(f"| PCasLSTM {init}, last unit (x / y / z mm) | {_row(g['trained']['label'], '{:.3f}').replace(' | ', ' / ')} | "
                  f"{_row(g['score']['label'], '{:.3f}').replace(' | ', ' / ')} | "
                  f"{_row(g['ratio_label'], '{:.2f}').replace(' | ', ' / ')} |")
        a("")
    # fig 4
    a("## Fig. 4: predicted against actual orientation on the test split")
    a("")
    a("Predicted = the label at the start of the last n steps plus the OCasLSTM increment; actual = the "
      "DMP label at the window's end. Right column: their difference.")
    a("")
    for k in sorted(k for k in rel if k.startswith("fig4")):
        a(f"![{k}]({rel[k]})")
        a("")
    # fig 5
    a(f"## Fig. 5: PCasLSTM (n={cfg['pos_ratio']}, k={cfg['pos_k']}) position MAE per unit (mm)")
    a("")
    for ref, title in (("label", "against the stereo labels"), ("truth", "against the truth")):
        a(f"MAE x / y / z, {title}:")
        a("")
        inits = list(res["position"])
        a("| unit | " + " | ".join(inits) + " |")
        a("|---|" + "---|" * len(inits))
        k = max(len(res["position"][i]["units"]) for i in inits) if inits else 0
        for u in range(k):
            a(f"| {u + 1} | " + " | ".join(_row(res["position"][i]["units"][u][ref], "{:.3f}").replace(" | ", " / ")
                                           for i in inits) + " |")
        a("")
    a("Baselines on the same windows (x / y / z mm; strapdown starts from each initialization's velocity, "
      "`strapdown_lever` adds the stylus' design lever arm of 90 mm):")
    a("")
    pnames = ("zero_order_hold", "constant_velocity", "strapdown", "strapdown_lever", "kalman", "kalman_open_loop")
    a("| initialization | reference | last unit | " + " | ".join(pnames) + " |")
    a("|---|---|---|" + "---|" * len(pnames))
    for init, r in res["position"].items():
        for ref in ("label", "truth"):
            cells = [_row(r["units"][-1][ref], "{:.3f}").replace(" | ", " / ")]
            cells += [_row(r["baselines"][b][ref], "{:.3f}").replace(" | ", " / ") for b in pnames]
            a(f"| {init} | {ref} | " + " | ".join(cells) + " |")
    a("")
    if "fig5" in rel:
        a(f"![Fig. 5]({rel['fig5']})")
        a("")
    # data
    a("## Data")
    a("")
    d = res["data"]
    seeds = [s["seed"] for s in d["sessions"]]
    if all(s is not None for s in seeds):
        a(f"Simulated with `fusiond.sim` (default `SimConfig`, every parameter drawn per session inside the "
          f"simulator's ranges), one stylus per session, seeds {', '.join(map(str, seeds))}, "
          f"{d['sessions'][0]['duration_s']:g} s each.")
    else:
        a("Recordings: " + ", ".join(f"`{s['path']}`" for s in d["sessions"]))
    a(f"Each stylus series keeps its first {d['samples_per_series'] or 'all'} IMU samples, cut "
      f"{':'.join(map(str, d['split']))} in time order (train : validation : test).")
    a("")
    a("| session | IMU samples | train / val / test windows (position n=%d) |" % cfg["pos_ratio"])
    a("|---|---|---|")
    for s, src in zip(d["sessions"], d["sources"]):
        w = src["windows"]
        a(f"| {s['seed'] if s['seed'] is not None else Path(s['path']).name} | {src['samples']} | "
          f"{w['train']} / {w['val']} / {w['test']} |")
    a("")
    # timings
    a("## Training and run time")
    a("")
    a("| model | epochs run / fixed | stopped by | train windows per epoch (stride) | train s | cap min |")
    a("|---|---|---|---|---|---|")

    def stop_cell(r):
        st = r.get("stop")
        if st == "time_cap":
            return "**wall-clock cap: not reproducible**"
        return {"epochs": "all epochs", "early_stop": f"early stop (patience {cfg['patience']})"}.get(st, "n/a")

    def timing_row(name, r):
        a(f"| {name} | {r['epochs']} / {r['train']['epochs']} | {stop_cell(r)} | "
          f"{r['windows']['train'] // r['train']['stride']} ({r['train']['stride']}) | {r['train_seconds']:.0f} | "
          f"{r['train'].get('max_minutes', float('nan')):g} |")

    for n in sorted(res["orientation"], key=int):
        r = res["orientation"][n]
        timing_row(f"OCasLSTM n={n} (hidden {r['model']['hidden']}, features {r['model']['features']})", r)
    for init, r in res["position"].items():
        timing_row(f"PCasLSTM {init} (k={r['model']['k']}, hidden {r['model']['hidden']}, features "
                   f"{r['model']['features']})", r)
    a("")
    capped = capped_models(res)
    if capped:
        a(f"**The wall-clock safety cap cut short the training of {', '.join(capped)}**: the epochs those "
          "models reached depend on the machine's load during this run, so their figures are not reproducible "
          "(rerun on a less loaded machine, or raise `ProtocolConfig.ori_minutes` / `pos_minutes`).")
    else:
        a("No model hit its wall-clock safety cap: every figure above follows from the configuration and the "
          "seeds alone, and rerunning the command reproduces it.")
    a("")
    other = {k: v for k, v in res["timings"].items() if not k.startswith(("OCasLSTM", "PCasLSTM"))}
    a("Other stages: " + "; ".join(f"{k} {v:.0f} s" for k, v in other.items()) + ".")
    a("")
    a("## How the baselines and the filter are computed")
    a("")
    a("- **zero-order hold**: increment 0 (its MAE is the mean |increment| of the test windows).")
    a("- **constant velocity**: the label increment of the previous n steps, repeated.")
    a("- **strapdown**, orientation: the gyro integrated (trapezoid per IMU step) from the DMP orientation "
      "at the start of the last n steps, converted to the Euler increment. Position: the specific force "
      "rotated by the window's DMP orientation, gravity removed, integrated twice from the initialization's "
      "velocity (uniform velocity: previous increment / its duration; uniform acceleration: extrapolated "
      "half an interval; random: the random Gamma's draw around the known rate). `strapdown_lever` also "
      "moves from the accelerometer to the tip with the stylus' design lever arm (90 mm along body z).")
    a("- **Kalman filter** (`fusiond/learn/kalman.py`): an error-state attitude filter (orientation, gyro bias; "
      "gyro prediction, DMP quaternion updates) and a linear position filter (accelerometer position and "
      "velocity in ENU, accelerometer bias, IMU-to-DMP misalignment, IMU-to-tip lever arm; IMU prediction with "
      "the attitude filter's orientation, stereo tip updates). It runs causally over each test part (from "
      f"{cfg['kalman_warmup_s']:g} s before it; it learns nothing, so that is no leak), each measurement "
      "applied at the first IMU instant at or after its time stamp, and is scored by differencing its "
      "estimate at the same windows' ends: `est(e) - est(e - n)`. It sees no label; it is tuned once "
      "(accelerometer process noise 0.3 m/s^2, stereo 0.3 mm, DMP 0.02 deg), not per session.")
    a("- " + training_rule(cfg))
    a("")
    a(f"Regenerate: `{command}`")
    a("")
    out.write_text("\n".join(L) + "\n")
    return out


def _jsonable(x):
    """The results as JSON values: private (``_``) keys left out, NaN and infinities as ``null``."""
    return jsonable(x, nonfinite=_none, skip_private=True)


def _none(_x: float) -> None:
    return None
