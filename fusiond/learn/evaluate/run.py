"""The protocol runner: data -> models -> predictions -> a JSON-friendly results dict (:func:`run_protocol`)."""

from __future__ import annotations

import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from fusiond.learn.evaluate.config import ProtocolConfig
from fusiond.learn.evaluate.scoring import baseline_predictions, kalman_increments, kalman_tracks, mae, score


def simulate_sessions(seeds, duration_s: float, workdir: str | Path, progress: bool = False,
                      family: str = "general") -> list[dict]:
    """Simulate one single-stylus session per seed into ``workdir``; returns ``path``, ``seed``, ``seconds``.

    ``family`` is the motion family (``fusiond.sim.family_config``); the default is the
    simulator's default motion.
    """
    from fusiond.recording import write_session
    from fusiond.sim import family_config, simulate

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    it = list(seeds)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="simulate", unit="session")
    out = []
    for seed in it:
        t0 = time.monotonic()
        tag = "" if family == "general" else f"-{family}"
        path = workdir / f"sim{tag}-seed{seed}-{duration_s:g}s.mcap"
        write_session(path, simulate(seed=int(seed), duration_s=float(duration_s), config=family_config(family)))
        out.append({"path": str(path), "seed": int(seed), "duration_s": float(duration_s), "family": family,
                    "seconds": time.monotonic() - t0})
    return out


def _dt_of(windows) -> float:
    """IMU period (s): the median step between consecutive window ends of one stream."""
    d = np.diff(windows.t_end.astype(np.int64))
    same = (np.diff(windows.recording) == 0) & (np.diff(windows.dev) == 0) & (d > 0)
    return float(np.median(d[same])) * 1e-6 if np.any(same) else 0.005


def _train_model(splits, mcfg, tcfg, progress: bool, log, val_stride: int = 1):
    from types import SimpleNamespace

    from fusiond.learn.train import fit, predict_units

    t0 = time.monotonic()
    view = SimpleNamespace(train=splits.train, val=splits.val.select(np.arange(0, len(splits.val), val_stride)),
                           test=splits.test)
    model, history, _, prep = fit(view, mcfg, tcfg, progress=progress, log=log)
    seconds = time.monotonic() - t0
    units = predict_units(model, prep["test"])
    return units, history, seconds, prep, model


def _generalization(model, mcfg, windows, target: str, trained: dict, seed: int) -> dict:
    """The model's (last unit's) MAE on windows of a never-trained family, and its ratio to the trained test split."""
    from fusiond.learn.train import predict_units, prepare

    if windows is None or len(windows) == 0:
        return {}
    units = predict_units(model, prepare(windows, mcfg, np.random.default_rng(seed)))
    sc = score(units[-1], windows, target)
    ratio = [u / t if t else float("nan") for u, t in zip(sc["label"], trained["label"])]
    return {"windows": int(len(windows)), "score": sc, "trained": trained, "ratio_label": ratio}


def run_protocol(cfg: ProtocolConfig, data: list[str] | None = None, workdir: str | Path | None = None,
                 progress: bool = True, log=print) -> dict:
    """Data, training, predictions and every score; returns a JSON-friendly results dict.

    Parameters
    ----------
    cfg : ProtocolConfig
    data : list of str, optional
        Recordings to use instead of simulating ``cfg.seeds``.
    workdir : path, optional
        Where simulated sessions are written (a temporary directory when omitted).
    progress : bool
        tqdm bars.
    log : callable
        Progress messages.

    Returns
    -------
    dict
        ``config``, ``data``, ``orientation`` (per ratio), ``position`` (per init), ``kalman``,
        ``timings`` and, for the figures, ``_fig4`` arrays (not JSON).
    """
    import torch

    from fusiond.learn.config import ModelConfig, TrainConfig, default_model_config
    from fusiond.learn.data import build_dataset
    from fusiond.learn.windows import WindowConfig

    t_all = time.monotonic()
    timings: dict[str, float] = {}
    tmp = None
    if data:
        sessions = [{"path": str(p), "seed": None, "duration_s": None, "seconds": 0.0} for p in data]
    else:
        if workdir is None:
            tmp = tempfile.TemporaryDirectory(prefix="fusiond-eval-")
            workdir = tmp.name
        t0 = time.monotonic()
        sessions = simulate_sessions(cfg.seeds, cfg.duration_s, workdir, progress)
        timings["simulate"] = time.monotonic() - t0
    paths = [s["path"] for s in sessions]
    res: dict = {"config": asdict(cfg), "orientation": {}, "position": {}, "timings": timings, "_fig4": {}}
    tkw = dict(lr=cfg.lr, batch=cfg.batch, patience=cfg.patience, seed=cfg.seed, threads=cfg.threads,
               lr_final=cfg.lr_final)
    torch.set_num_threads(cfg.threads)
    all_test = []
    datasets = {}

    def dataset(target: str, n: int):
        t0 = time.monotonic()
        wcfg = WindowConfig(target=target, m=cfg.m, n=n, samples=cfg.samples, dmp_lag=cfg.dmp_lag,
                            pos_spline=cfg.pos_spline)
        splits = build_dataset(paths, wcfg, progress=False)
        timings[f"windows {target} n={n}"] = time.monotonic() - t0
        return wcfg, splits

    # sessions of a motion family no model trains on: every window of them is scored (none is trained on)
    gen_paths = []
    if cfg.generalize_family and not data:
        t0 = time.monotonic()
        gen_sessions = simulate_sessions(cfg.generalize_seeds, cfg.duration_s, workdir, progress,
                                         family=cfg.generalize_family)
        gen_paths = [s["path"] for s in gen_sessions]
        timings["simulate never-trained"] = time.monotonic() - t0
        res["generalize"] = {"family": cfg.generalize_family, "seeds": list(cfg.generalize_seeds)}

    gen_cache: dict = {}

    def gen_windows(target: str, n: int):
        if not gen_paths:
            return None
        if (target, n) in gen_cache:
            return gen_cache[(target, n)]
        wcfg = WindowConfig(target=target, m=cfg.m, n=n, samples=cfg.samples, dmp_lag=cfg.dmp_lag,
                            pos_spline=cfg.pos_spline)
        sp = build_dataset(gen_paths, wcfg, progress=False)
        from fusiond.learn.windows import Windows

        gen_cache[(target, n)] = Windows.concat([sp.train, sp.val, sp.test], wcfg.N)
        return gen_cache[(target, n)]

    # ---- orientation: Table 1
    for n in cfg.ratios:
        wcfg, splits = dataset("orientation", int(n))
        datasets[("orientation", n)] = (wcfg, splits)
        mcfg = default_model_config("orientation", int(n), m=cfg.m, hidden=cfg.hidden)
        tcfg = TrainConfig(epochs=cfg.ori_epochs_for(int(n)), stride=cfg.ori_stride, max_minutes=cfg.ori_minutes,
                           lr_schedule=cfg.ori_lr_schedule, **tkw)
        log(f"OCasLSTM n={n}: {len(splits.train)} train / {len(splits.val)} val / {len(splits.test)} test windows")
        units, history, secs, _, model = _train_model(splits, mcfg, tcfg, progress, log, cfg.val_stride)
        te = splits.test
        dt = _dt_of(te)
        pred = units[-1]
        base = baseline_predictions(te, "orientation", cfg.m, int(n), dt, seed=cfg.seed)
        res["orientation"][str(n)] = {
            "model": mcfg.to_dict(), "train": tcfg.to_dict(), "train_seconds": secs, "epochs": len(history),
            "stop": history[-1]["stop"], "val_loss": [h["val_loss"] for h in history],
            "best_val_loss": min(h["val_loss"] for h in history),
            "windows": {"train": len(splits.train), "val": len(splits.val), "test": len(te)},
            "ocaslstm": score(pred, te, "orientation"),
            "baselines": {k: score(v, te, "orientation") for k, v in base.items()},
            "mean_abs_increment": mae(np.zeros_like(te.y), te.y, wrap=True),
            "label_vs_truth": mae(te.y, te.y_truth, wrap=True),  # how far the labels' increments are from the truth
        }
        timings[f"OCasLSTM n={n}"] = secs
        log(f"  trained {len(history)} of {tcfg.epochs} epochs ({_STOP[history[-1]['stop']]}) in {secs:.0f} s; "
            f"MAE (yaw/pitch/roll deg) "
            f"{_fmt(res['orientation'][str(n)]['ocaslstm']['label'])}")
        res["_fig4"][n] = _fig4_arrays(te, pred, cfg.fig4_seconds)
        res["orientation"][str(n)]["generalization"] = _generalization(
            model, mcfg, gen_windows("orientation", int(n)), "orientation", res["orientation"][str(n)]["ocaslstm"], cfg.seed)
        all_test.append(te)

    # ---- position: Fig. 5
    n = int(cfg.pos_ratio)
    wcfg, splits = dataset("position", n)
    datasets[("position", n)] = (wcfg, splits)
    te = splits.test
    all_test.append(te)
    dt = _dt_of(te)
    for init in cfg.inits:
        mcfg = ModelConfig(**{**default_model_config("position", n, init).to_dict(), "m": cfg.m, "k": cfg.pos_k,
                              "hidden": cfg.hidden})
        tcfg = TrainConfig(epochs=cfg.pos_epochs, stride=cfg.pos_stride, max_minutes=cfg.pos_minutes,
                           lr_schedule=cfg.pos_lr_schedule, **tkw)
        log(f"PCasLSTM {init} n={n} k={cfg.pos_k}: {len(splits.train)} train / {len(te)} test windows")
        units, history, secs, _, model = _train_model(splits, mcfg, tcfg, progress, log, cfg.val_stride)
        base = baseline_predictions(te, "position", cfg.m, n, dt, init=init, seed=cfg.seed)
        res["position"][init] = {
            "model": mcfg.to_dict(), "train": tcfg.to_dict(), "train_seconds": secs, "epochs": len(history),
            "stop": history[-1]["stop"], "val_loss": [h["val_loss"] for h in history],
            "best_val_loss": min(h["val_loss"] for h in history),
            "windows": {"train": len(splits.train), "val": len(splits.val), "test": len(te)},
            "units": [score(u, te, "position") for u in units],
            "baselines": {k: score(v, te, "position") for k, v in base.items()},
            "mean_abs_increment": mae(np.zeros_like(te.y), te.y),
            "label_vs_truth": mae(te.y, te.y_truth),
        }
        res["position"][init]["generalization"] = _generalization(
            model, mcfg, gen_windows("position", n), "position", res["position"][init]["units"][-1], cfg.seed)
        timings[f"PCasLSTM {init}"] = secs
        log(f"  trained {len(history)} of {tcfg.epochs} epochs ({_STOP[history[-1]['stop']]}) in {secs:.0f} s; "
            f"last unit MAE (x/y/z mm) "
            f"{_fmt(res['position'][init]['units'][-1]['label'])}")

    # ---- Kalman filter over the test parts
    t0 = time.monotonic()
    tracks = kalman_tracks(paths, all_test, cfg, datasets[("position", n)][0], progress=progress)
    timings["kalman"] = time.monotonic() - t0
    for nn in cfg.ratios:
        te_o = datasets[("orientation", nn)][1].test
        for name, ol in (("kalman", False), ("kalman_open_loop", True)):
            res["orientation"][str(nn)]["baselines"][name] = score(
                kalman_increments(tracks, te_o, "orientation", int(nn), open_loop=ol), te_o, "orientation")
    k_pos = score(kalman_increments(tracks, te, "position", n), te, "position")
    k_pos_ol = score(kalman_increments(tracks, te, "position", n, open_loop=True), te, "position")
    for init in cfg.inits:
        res["position"][init]["baselines"]["kalman"] = k_pos
        res["position"][init]["baselines"]["kalman_open_loop"] = k_pos_ol
    res["kalman"] = {f"{r}/{d}": {"seconds": v["seconds"], "lever_mm": [float(x) for x in v["lever"]]}
                     for (r, d), v in tracks.items()}

    # ---- data description (what the report states about the splits)
    res["data"] = {
        "sessions": [{k: s[k] for k in ("path", "seed", "duration_s")} for s in sessions],
        "sources": [{"path": s["path"], "samples": s["samples"], "windows": s["windows"]}
                    for s in datasets[("position", n)][1].sources],
        "orientation_sources": {str(k[1]): v[1].sources for k, v in datasets.items() if k[0] == "orientation"},
        "samples_per_series": cfg.samples,
        "split": list(datasets[("position", n)][0].split),
        "dmp_shift_ms": [s.get("dmp_shift_ms") for s in datasets[("position", n)][1].sources],
    }
    timings["total"] = time.monotonic() - t_all
    if tmp is not None:
        tmp.cleanup()
    return res


def _fig4_arrays(te, pred: np.ndarray, seconds: float) -> dict:
    """Actual ``L(e) = y0 + y`` and predicted ``y0 + dY_hat`` over the first stretch of the first test stream."""
    if len(te) == 0:
        return {}
    sel = (te.recording == te.recording[0]) & (te.dev == te.dev[0])
    idx = np.flatnonzero(sel)
    t = (te.t_end[idx] - te.t_end[idx[0]]) * 1e-6
    idx = idx[t <= seconds]
    t = t[: idx.size]
    actual = te.y0[idx].astype(np.float64) + te.y[idx]  # L(e) = L(e - n) + y
    predicted = te.y0[idx].astype(np.float64) + pred[idx]  # L(e - n) + dY_hat
    truth = te.y0[idx].astype(np.float64) + te.y_truth[idx]
    return {"t": t, "actual": actual, "predicted": predicted, "truth_increment_based": truth}


_STOP = {"epochs": "all epochs run", "early_stop": "early stop on the validation loss",
         "time_cap": "WALL-CLOCK CAP HIT: not reproducible", None: "not recorded"}


def _fmt(v) -> str:
    return "/".join(f"{x:.4g}" for x in v)
