#!/usr/bin/env python3
"""Train, export and document the filter's residual cells (``models/residual-orientation.*``, ``residual-position.*``).

The cells learn what the physics-first filter's strapdown increment misses (see
:mod:`fusiond.learn.residual`), on simulated sessions of the *trained* motion families only:
``general``, ``palpation`` and ``reach``; the ``tilt`` family (large tilts, fast turns) is
never trained on, so ``bench/accuracy.py`` can judge the cells on motion they never saw.
Deterministic: fixed seeds (disjoint from every evaluation seed), fixed epochs, one torch
thread.  Writes per cell ``NAME.pt`` (checkpoint), ``NAME.onnx``, ``NAME.json`` (sidecar:
``kind: residual``, its ``target``, ``training_families``) and ``NAME.md`` (model card).

Usage::

    .venv/bin/python tools/train_residual.py                  # into models/ (~15 min on the 2-core machine)
    .venv/bin/python tools/train_residual.py --out /tmp/res   # elsewhere (then bench/accuracy.py --model)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TRAINING_FAMILIES = ("general", "palpation", "reach")  # never "tilt": the never-trained family
SEEDS = {"general": (1000, 1001, 1002, 1003), "palpation": (1100, 1101), "reach": (1200, 1201)}
DURATION_S = 60.0
STYLUSES = 2
RECIPES = {
    "orientation": dict(model=dict(target="orientation", m=10, n=2, hidden=32, features="residual"),
                        train=dict(epochs=12, patience=4, batch=256, lr=3e-3, seed=0)),
    "position": dict(model=dict(target="position", m=10, n=10, k=1, hidden=32, features="residual"),
                     train=dict(epochs=12, patience=4, batch=256, lr=3e-3, seed=0)),
}
STRIDE = {"orientation": 2, "position": 4}


def simulate(workdir: Path, log=print) -> list[Path]:
    """One MCAP recording per (family, seed) into ``workdir`` (kept when already there), lab timing."""
    sys.path.insert(0, str(ROOT / "bench"))
    from accuracy import eval_sim_config  # stereo 35 ms, occlusions 3/min: the accuracy sessions' timing

    from fusiond.learn.train_all import simulated_recording

    workdir.mkdir(parents=True, exist_ok=True)
    return [simulated_recording(workdir / f"residual-{fam}-{seed}-{DURATION_S:g}s-{STYLUSES}st.mcap",
                                f"{fam} seed {seed}", log, seed=seed, duration_s=DURATION_S, styluses=STYLUSES,
                                config=eval_sim_config(family=fam))
            for fam in TRAINING_FAMILIES for seed in SEEDS[fam]]


def train_one(target: str, paths, out_dir: Path, log=print, cache: dict | None = None) -> dict:
    from fusiond.core.fusion import FusionConfig
    from fusiond.learn.checkpoint import Checkpoint, git_revision, save_checkpoint
    from fusiond.learn.config import ModelConfig, TrainConfig
    from fusiond.learn.data import file_sha256
    from fusiond.learn.export import export_checkpoint
    from fusiond.learn.residual import fit_residual, residual_windows

    r = RECIPES[target]
    mcfg, tcfg = ModelConfig(**r["model"]), TrainConfig(**r["train"])
    delay_us = int(round(FusionConfig().gyro_delay_ms * 1e3))
    t0 = time.monotonic()
    data = residual_windows(paths, target, mcfg.m, mcfg.n, delay_us, stride=STRIDE[target], log=log, cache=cache)
    log(f"{target}: windows {', '.join(f'{k} {len(v)}' for k, v in data.y.items())} ({time.monotonic() - t0:.0f} s)")
    model, history, stats, metrics = fit_residual(data, mcfg, tcfg, log=log)
    metrics["train_seconds"] = time.monotonic() - t0
    name = f"residual-{target}"
    sources = [{"path": p.name, "sha256": file_sha256(p), "imu_rate_hz": 200.0} for p in paths]
    ckpt = Checkpoint(name=name, model=mcfg, train=tcfg, state_dict=model.state_dict(),
                      window={"target": target, "m": mcfg.m, "n": mcfg.n, "labels": "kalman tip / lag-corrected DMP",
                              "strapdown": "the filter's forward-pass increment"},
                      stats=stats, sources=sources, metrics=metrics, history=history, git_rev=git_revision())
    save_checkpoint(out_dir / f"{name}.pt", ckpt)
    meta = export_checkpoint(ckpt, out_dir / f"{name}.onnx")
    meta.update(kind="residual", target=target, training_families=list(TRAINING_FAMILIES),
                output="deg, body rotation vector, per IMU step" if target == "orientation"
                else "mm, tip displacement (ENU), per IMU step")
    (out_dir / f"{name}.json").write_text(json.dumps(meta, indent=2, default=float) + "\n")
    log(f"{target}: test residual MAE {[round(x, 4) for x in metrics['mae_residual']]} -> after the cell "
        f"{[round(x, 4) for x in metrics['mae_model']]} (per {mcfg.n} steps)")
    return metrics


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "models"), help="model directory (default: models/)")
    ap.add_argument("--data", default=str(ROOT / "out" / "residual-data"), help="where the simulated sessions are kept")
    ap.add_argument("--only", choices=tuple(RECIPES), help="train one cell")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    paths = simulate(Path(args.data))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache: dict = {}  # the core runs once per recording for both cells
    for target in ([args.only] if args.only else RECIPES):
        train_one(target, paths, out, cache=cache)
    print(f"done in {(time.monotonic() - t0) / 60:.1f} min; cells in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
