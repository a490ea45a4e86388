"""Train, export and document the shipped models (``models/orientation.*``, ``models/position.*``).

Deterministic: simulated sessions with fixed seeds, fixed epoch counts (no
wall-clock budget decides anything), one torch thread, seeded torch / numpy.
The same command on the same code gives the same weights.

Usage::

    .venv/bin/python tools/train_shipped.py                 # both models into models/
    .venv/bin/python tools/train_shipped.py --only position
    .venv/bin/python tools/train_shipped.py --out /tmp/m    # somewhere else
    .venv/bin/python tools/train_shipped.py --imu-rate 1000 --out /tmp/m1k   # for a 1 kHz IMU

Data: ``TRAIN_SEEDS`` sessions of ``DURATION_S`` seconds with ``STYLUSES``
styluses each, every stylus drawing its own sensor, clock, latency and
misalignment parameters from the simulator's randomisation ranges
(``SimConfig(randomize=True)``, the default).  Each stylus series is cut
8:1:1 in time (train / validation for early stopping / test).  The seeds
used for evaluation (``bench/accuracy.py``: ``EVAL_SEEDS``; the evaluation's
101-103; the demo's 7; bench/daemon's 101+) are disjoint from these.

Outputs, per model NAME: ``NAME.pt`` (checkpoint), ``NAME.onnx`` (+
``position-init.onnx``), ``NAME.json`` (sidecar), ``NAME.md`` (model card).
See docs/LEARNING.md for the choices and the measured figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusiond.learn import recipes  # noqa: E402  (the recipe's one definition)
from fusiond.learn.train_all import simulate_training_data  # noqa: E402

TRAIN_SEEDS = recipes.SIM["train_seeds"]  # simulator seeds of the training sessions
EVAL_SEEDS = recipes.SIM["eval_seeds"]  # never trained on (bench/accuracy.py, tests use 2100+)
DURATION_S = recipes.SIM["duration_s"]
STYLUSES = recipes.SIM["styluses"]

# per target: model shape, window (label kinds), train config (fusiond/learn/recipes.py)
RECIPES = recipes.RECIPES


def drawn_parameters(paths) -> list[dict]:
    """Per stylus of each training recording: the DMP latency / misalignment and stereo latency it drew."""
    from fusiond.recording import read_metadata

    out = []
    for p in paths:
        meta = read_metadata(p)
        seed = json.loads(meta.get("seed", "null"))
        for st in json.loads(meta.get("sim_params", "[]")):
            dmp, ste = st.get("dmp", {}), st.get("stereo", {})
            out.append({"seed": seed, "dev": st.get("dev"), "dmp_latency_ms": dmp.get("latency_ms"),
                        "dmp_misalignment_deg": dmp.get("misalignment_deg"), "stereo_latency_ms": ste.get("latency_ms")})
    return out


def train_one(kind: str, paths, out_dir: Path, log=print, features: str | None = None,
              labels: str | None = None) -> dict:
    """Train, save, export one shipped model; returns a summary (seconds, metrics)."""
    import torch

    from fusiond.learn.data import build_dataset
    from fusiond.learn.export import export_checkpoint
    from fusiond.learn.train import train
    from fusiond.learn.train_all import configs

    torch.set_num_threads(1)  # two threads were 35-70x slower on the shared 2-core machine
    # the recipe's label kinds: dmp_lag="estimate" (every stylus's DMP stamps move back by its estimated lag,
    # as the daemon places each DMP fix at its stamp minus the online estimate) and, for position, pos_spline
    mcfg, tcfg, wcfg = configs(kind, pos_spline=labels or recipes.POS_SPLINE)
    if features:
        mcfg = dataclasses.replace(mcfg, features=features)
    t0 = time.monotonic()
    splits = build_dataset(paths, wcfg, progress=False)
    t_data = time.monotonic() - t0
    for s in splits.sources:
        log(f"{Path(s['path']).name}: DMP stamps moved back by {s['dmp_shift_ms']} ms")
    log(f"{kind}: {len(splits.train)} train / {len(splits.val)} val / {len(splits.test)} test windows "
        f"(N={mcfg.window}) in {t_data:.1f} s")
    sources = [dict(s, path=Path(s["path"]).name) for s in splits.sources]
    ckpt = train(splits, mcfg, tcfg, out_dir / f"{kind}.pt", window=dataclasses.asdict(wcfg), sources=sources,
                 progress=False, log=log)
    export_checkpoint(ckpt, out_dir / f"{kind}.onnx")
    secs = time.monotonic() - t0
    log(f"{kind}: trained in {ckpt.metrics['train_seconds']:.0f} s ({len(ckpt.history)} epochs), total {secs:.0f} s")
    return {"seconds": secs, "data_seconds": t_data, "epochs": len(ckpt.history), "metrics": ckpt.metrics,
            "model": mcfg.to_dict(), "train": tcfg.to_dict(), "window": dataclasses.asdict(wcfg)}


def _f3(v, fmt="{:.4f}") -> str:
    return " / ".join(fmt.format(float(x)) for x in v)


def write_card(kind: str, out_dir: Path, summary: dict, params: list[dict]) -> Path:
    """Append the shipped-model section (command, seeds, drawn parameters, metrics) to ``NAME.md``."""
    card = out_dir / f"{kind}.md"
    base = card.read_text() if card.exists() else f"# {kind}\n"
    m = summary["metrics"]
    unit = "deg (yaw / pitch / roll)" if kind == "orientation" else "mm (x / y / z)"
    lines = [
        "", "## Shipped model", "",
        f"- command: `.venv/bin/python tools/train_shipped.py --only {kind}` (deterministic: fixed seeds and epochs, "
        "one torch thread)",
        f"- training sessions: simulator seeds {', '.join(map(str, TRAIN_SEEDS))}; {DURATION_S:g} s each, "
        f"{STYLUSES} styluses, every parameter drawn from its randomisation range",
        f"- never trained on (evaluation): bench/accuracy.py seeds {', '.join(map(str, EVAL_SEEDS))}; "
        "tests 2100+; fusiond evaluate 101-103; demo 7",
        f"- windows: {summary['window']}",
        f"- time: {summary['seconds']:.0f} s on the shared 2-core machine ({summary['epochs']} epochs, "
        f"data {summary['data_seconds']:.0f} s)",
        "", f"Test split (last tenth of every training stylus series), n-step increments, MAE {unit}:", "",
        f"- vs labels: {_f3(m['mae_label'])}",
        f"- vs truth: {_f3(m['mae_truth'])}",
        f"- constant-rate baseline vs labels: {_f3(m['baseline_mae_label'])}",
    ]
    if "mae_label_selffed" in m:
        lines.append(f"- last unit self-fed over n steps (as the daemon runs it) vs labels: {_f3(m['mae_label_selffed'])}")
    lines += ["", "Sensor parameters the training styluses drew (the spread the model has seen):", "",
              "| seed | dev | DMP latency ms | DMP misalignment deg | stereo latency ms |", "|---|---|---|---|---|"]
    for p in params:
        def g(x):
            return "-" if x is None else f"{x:.1f}" if isinstance(x, (int, float)) else str(x)
        lines.append(f"| {p['seed']} | {p['dev']} | {g(p['dmp_latency_ms'])} | {g(p['dmp_misalignment_deg'])} "
                     f"| {g(p['stereo_latency_ms'])} |")
    lines += ["", "Accuracy through the whole daemon on unseen sessions: `bench/accuracy.py` (docs/LEARNING.md).", ""]
    card.write_text(base.rstrip("\n") + "\n" + "\n".join(lines))
    return card


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "models"), help="model directory (default: the shipped models/)")
    ap.add_argument("--only", choices=sorted(RECIPES), help="train one model only")
    ap.add_argument("--data-dir", default=None, help="where to keep the simulated training recordings "
                    "(default: a temporary directory)")
    ap.add_argument("--imu-rate", type=int, default=200,
                    help="IMU rate of the simulated training sessions, Hz (default 200, the shipped models'); "
                    "the models only fit the rate they were trained at")
    from fusiond.core.features import LAYOUTS
    from fusiond.sim import SimConfig

    ap.add_argument("--position-features", default=None, choices=sorted(LAYOUTS),
                    help="feature layout of the position model (default: the recipe's; see fusiond.core.features)")
    from fusiond.learn.windows import POS_LABELS

    ap.add_argument("--position-labels", default=None, choices=POS_LABELS,
                    help="how the stereo fixes become the position model's labels (WindowConfig.pos_spline; "
                    "default: the recipe's)")
    args = ap.parse_args(argv)
    try:
        SimConfig(imu_rate_hz=args.imu_rate)  # checked before minutes of simulation and training
    except ValueError as exc:
        ap.error(f"--imu-rate: {exc}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(args.data_dir) if args.data_dir else Path(tmp)
        paths = simulate_training_data(data_dir, imu_rate_hz=args.imu_rate)
        params = drawn_parameters(paths)
        for kind in ([args.only] if args.only else ["orientation", "position"]):
            pos = kind == "position"
            summary = train_one(kind, paths, out, features=args.position_features if pos else None,
                                labels=args.position_labels if pos else None)
            write_card(kind, out, summary, params)
    print(f"done in {time.monotonic() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
