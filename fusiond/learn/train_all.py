"""``fusiond train all``: both cells with the shipped recipe, exported, scored beside the shipped models.

One command from recordings to a model directory ``fusiond run --model DIR`` loads::

    fusiond train all --data rig-*.mcap --out models/myrig/          # from scratch, the shipped recipe
    fusiond train all --data rig-*.mcap --out models/myrig/ --from models/   # fine-tune the shipped weights
                                                                             # (the fine-tune recipe)
    fusiond train all --data s.mcap --out /tmp/m --quick             # a smoke run (tests)

Per cell (orientation, then position): windows cut with the recipe's label kinds
(:data:`fusiond.learn.recipes.RECIPES`), trained (one tqdm bar over both cells' epochs, with the
time left), checkpoint + ONNX + sidecar (with the full recipe) + model card written into ``--out``.
Then both the new cells and the shipped ones (``--shipped``, default ``models/``) are scored on the
same held-out windows: the test split, the last tenth in time of every stylus series of the given
recordings, which neither training nor early stopping saw.  The score is the MAE of the n-step
increment against the labels (the recordings need no truth); against the truth too where the
recordings carry it (simulated ones).  These are cell scores, not the daemon's pose accuracy: that is
``bench/accuracy.py`` on sessions with truth (docs/LEARNING.md).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from fusiond.learn import recipes

TARGETS = ("orientation", "position")


def configs(kind: str, quick: bool = False, samples: int | None = None, dmp_lag: str | None = recipes.DMP_LAG,
            pos_spline: str = recipes.POS_SPLINE, fine_tune: bool = False, seed: int = recipes.SEED):
    """``(ModelConfig, TrainConfig, WindowConfig)`` of the recipe for ``kind`` (``quick``: a short run;
    ``fine_tune``: the optimiser values of :data:`fusiond.learn.recipes.FINE_TUNE`; ``seed``: the training seed,
    ``TrainConfig.seed``, from which every draw of the training derives: weights, batch order, rehearsal, mirror)."""
    from fusiond.learn.config import TrainConfig, default_model_config
    from fusiond.learn.windows import WindowConfig

    r = recipes.recipe(kind, quick=quick, fine_tune=fine_tune)
    mk = dict(r["model"])
    n = mk.pop("n")
    mcfg = default_model_config(kind, n, **mk)
    tcfg = TrainConfig(seed=seed, threads=recipes.THREADS, max_minutes=60.0, **r["train"])
    wk = dict(r["window"])
    wk["dmp_lag"] = dmp_lag
    if kind == "position":
        wk["pos_spline"] = pos_spline
    wk.setdefault("samples", samples)
    if samples is not None:
        wk["samples"] = samples if wk["samples"] is None else min(samples, wk["samples"])
    wcfg = WindowConfig(target=kind, m=mcfg.m, n=mcfg.n, **wk)
    return mcfg, tcfg, wcfg


def score(ckpt, test_windows, seed: int = recipes.SEED) -> dict:
    """Test metrics (:func:`fusiond.learn.train.evaluate`) of checkpoint ``ckpt`` on ``test_windows``."""
    from fusiond.learn.train import evaluate, prepare

    data = prepare(test_windows, ckpt.model, np.random.default_rng(seed + 2))
    return evaluate(ckpt.build(), data) if len(data) else {"windows": 0}


def simulate_training_data(workdir, seeds=recipes.SIM["train_seeds"], duration_s: float = recipes.SIM["duration_s"],
                           styluses: int = recipes.SIM["styluses"], log=print,
                           imu_rate_hz: int = recipes.SIM["imu_rate_hz"]) -> list[Path]:
    """The shipped models' simulated training sessions (:data:`fusiond.learn.recipes.SIM`), one MCAP recording per
    seed in ``workdir`` (kept when already there); their paths.  ``tools/train_shipped.py`` trains on them, the
    fine-tune rehearses on the first of them (:func:`rehearsal_recordings`)."""
    from fusiond.sim import SimConfig

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    rate = "" if imu_rate_hz == 200 else f"-{imu_rate_hz}Hz"
    return [simulated_recording(workdir / f"train-seed{seed}-{duration_s:g}s-{styluses}st{rate}.mcap",
                                f"seed {seed}", log, seed=seed, duration_s=duration_s, styluses=styluses,
                                config=SimConfig(imu_rate_hz=imu_rate_hz))
            for seed in seeds]


def simulated_recording(path: Path, what: str, log=print, **session) -> Path:
    """``path``: the simulated session ``fusiond.sim.simulate(**session)`` as an MCAP recording, written unless it is
    there already (a cache: the simulator is deterministic in its seed and configuration, which the name must say).
    ``what`` names it in the log line."""
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    if not path.exists():
        t0 = time.monotonic()
        write_session(path, simulate(**session))
        log(f"simulated {what}: {path.name} ({time.monotonic() - t0:.1f} s)")
    return path


def rehearsal_recordings(workdir, quick: bool = False, log=print) -> list[Path]:
    """The rehearsal sessions of :data:`fusiond.learn.recipes.REHEARSAL`, simulated into ``workdir``: the first of
    the shipped models' training sessions (``quick``: shorter)."""
    r = recipes.REHEARSAL
    return simulate_training_data(workdir, r["seeds"], r["quick_duration_s"] if quick else r["duration_s"],
                                  r["styluses"], log=log)


def _shipped_checkpoint(shipped_dir: Path, kind: str, mcfg):
    """The shipped checkpoint of ``kind`` if it has ``mcfg``'s window shape, else ``(None, why)``."""
    from fusiond.learn.checkpoint import load_checkpoint

    p = shipped_dir / f"{kind}.pt"
    if not p.exists():
        return None, f"no {p}"
    ck = load_checkpoint(p)
    if (ck.model.m, ck.model.n) != (mcfg.m, mcfg.n):
        return None, f"{p} has m={ck.model.m}, n={ck.model.n}, the recipe m={mcfg.m}, n={mcfg.n}"
    return ck, ""


def train_all(paths, out_dir, quick: bool = False, init_dir=None, shipped_dir=None, progress: bool = True,
              dmp_lag: str | None = recipes.DMP_LAG, pos_spline: str = recipes.POS_SPLINE, log=print,
              seed: int = recipes.SEED) -> dict:
    """Train, export and score both cells; returns ``{kind: {"new": metrics, "shipped": metrics|None, ...}}``.

    Parameters
    ----------
    paths : list of path
        Recordings (MCAP), truth optional.
    out_dir : path
        The model directory to write (created).
    quick : bool
        :data:`fusiond.learn.recipes.QUICK`: a few thousand samples, two epochs (tests).
    init_dir : path, optional
        Fine-tune from ``init_dir/NAME.pt`` (same shapes as the recipe), with the fine-tune recipe
        (:data:`fusiond.learn.recipes.FINE_TUNE`); the sidecars say ``"recipe": {"name": "fine-tune"}``.  A target
        whose fine-tune rehearses (``rehearsal`` > 0) also trains on windows of the shipped cells' own training
        sessions (:data:`fusiond.learn.recipes.REHEARSAL`, simulated into a temporary directory first).
    shipped_dir : path, optional
        Models to compare with (default: the shipped ``models/``); skipped where absent.
    seed : int
        The training seed of both cells (``TrainConfig.seed``, recorded in the sidecars' ``recipe.train`` and the
        cards; default :data:`fusiond.learn.recipes.SEED`).  Every draw of the training derives from it (initial
        weights, batch order, the rehearsal and mirror draws, :func:`fusiond.learn.train.train`), and the shipped
        cells are scored with it on the same held-out windows as the new ones.  The rehearsal *sessions* are data,
        not a draw: they stay :data:`fusiond.learn.recipes.REHEARSAL`'s seeds.
    """
    import tempfile

    import torch
    from fusiond.core.cells import default_model_dir
    from fusiond.learn.checkpoint import load_checkpoint
    from fusiond.learn.data import build_dataset
    from fusiond.learn.export import export_checkpoint
    from fusiond.learn.train import train

    torch.set_num_threads(recipes.THREADS)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    shipped_dir = Path(shipped_dir) if shipped_dir else default_model_dir()
    fine_tune = init_dir is not None
    plan = {k: configs(k, quick=quick, dmp_lag=dmp_lag, pos_spline=pos_spline, fine_tune=fine_tune, seed=seed)
            for k in TARGETS}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(t.epochs for _, t, _ in plan.values()), unit="epoch", desc="train all")
    results: dict = {}
    tmp = None
    reh_paths: list[Path] = []
    if fine_tune and any(t.rehearsal > 0 for _, t, _ in plan.values()):  # the init's own data, simulated again
        tmp = tempfile.TemporaryDirectory(prefix="fusiond-rehearsal-")
        reh_paths = rehearsal_recordings(tmp.name, quick=quick, log=log)
    rehearsal_meta: dict = {}
    try:
        for kind in TARGETS:
            mcfg, tcfg, wcfg = plan[kind]
            if bar is not None:
                bar.set_description(f"{kind}: windows")
            t0 = time.monotonic()
            splits = build_dataset([str(p) for p in paths], wcfg, progress=False)
            log(f"{kind}: {len(splits.train)} train / {len(splits.val)} val / {len(splits.test)} test windows "
                f"(N={mcfg.window}, labels dmp_lag={wcfg.dmp_lag}"
                + (f", pos_spline={wcfg.pos_spline}" if kind == "position" else "") + f") in {time.monotonic() - t0:.1f} s")
            init = load_checkpoint(Path(init_dir) / f"{kind}.pt") if init_dir else None
            rehearsal = None
            if init is not None and tcfg.rehearsal > 0:
                t1 = time.monotonic()
                rehearsal = build_dataset([str(p) for p in reh_paths], wcfg, progress=False).train
                rehearsal_meta[kind] = {"seeds": list(recipes.REHEARSAL["seeds"]), "windows": len(rehearsal),
                                        "duration_s": recipes.REHEARSAL["quick_duration_s" if quick else "duration_s"],
                                        "styluses": recipes.REHEARSAL["styluses"], "split": "train",
                                        "source": "the shipped models' simulated training sessions (recipes.SIM)"}
                log(f"{kind}: {len(rehearsal)} rehearsal windows (seeds {rehearsal_meta[kind]['seeds']}) in "
                    f"{time.monotonic() - t1:.1f} s")
            if bar is not None:
                bar.set_description(f"{kind}: training")
            sources = [dict(s, path=Path(s["path"]).name) for s in splits.sources]
            ckpt = train(splits, mcfg, tcfg, out_dir / f"{kind}.pt", window=dataclasses.asdict(wcfg), sources=sources,
                         progress=bar if bar is not None else False, log=log, init=init, rehearsal=rehearsal)
            export_checkpoint(ckpt, out_dir / f"{kind}.onnx")
            shipped, why = _shipped_checkpoint(shipped_dir, kind, mcfg)
            results[kind] = {"new": ckpt.metrics, "shipped": score(shipped, splits.test, seed=seed) if shipped else None,
                             "shipped_note": why, "epochs": len(ckpt.history), "seconds": time.monotonic() - t0,
                             "fine_tuned": init is not None}
    finally:
        if bar is not None:
            bar.close()
        if tmp is not None:
            tmp.cleanup()
    from fusiond.learn.coverage import coverage_of_paths

    cov = coverage_of_paths(paths)  # what these cells trained on: the reference for the next recordings
    for kind in TARGETS:
        sc = out_dir / f"{kind}.json"
        meta = json.loads(sc.read_text())
        meta["recipe"]["name"] = "fine-tune" if fine_tune else "shipped"  # recipes.FINE_TUNE or recipes.RECIPES
        if kind in rehearsal_meta:  # what the rehearsal windows were (recipes.REHEARSAL)
            meta["recipe"]["rehearsal"] = rehearsal_meta[kind]
        meta["coverage"] = dict(cov, source="the recordings `fusiond train all` trained on: "
                                + ", ".join(Path(p).name for p in paths))
        sc.write_text(json.dumps(meta, indent=2) + "\n")
    (out_dir / "comparison.json").write_text(json.dumps(
        {"data": [str(p) for p in paths], "shipped_dir": str(shipped_dir), "quick": quick,
         "recipe": "fine-tune" if fine_tune else "shipped", "seed": seed,
         "held_out": "test split: the last tenth in time of every stylus series", "results": results},
        indent=2, default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x)) + "\n")
    return results


def comparison_lines(results: dict) -> list[str]:
    """The side-by-side table ``fusiond train all`` prints."""

    def f(v):
        return "  ".join(f"{x:7.4f}" for x in v) if v is not None else "      -"

    lines = ["held-out windows (test split: the last tenth of every stylus series), MAE of the n-step increment:"]
    for kind, r in results.items():
        unit, axes = ("deg", "yaw / pitch / roll") if kind == "orientation" else ("mm", "x / y / z")
        new, old = r["new"], r["shipped"]
        lines.append(f"{kind} ({axes}, {unit}; {new.get('windows', 0)} windows"
                     f"{', fine-tuned' if r.get('fine_tuned') else ''}):")
        lines.append(f"  {'vs labels':<12} new {f(new.get('mae_label'))}   shipped {f(old and old.get('mae_label'))}"
                     f"   constant rate {f(new.get('baseline_mae_label'))}")
        if new.get("mae_truth") and np.isfinite(new["mae_truth"]).any():
            lines.append(f"  {'vs truth':<12} new {f(new.get('mae_truth'))}   shipped {f(old and old.get('mae_truth'))}")
        if "mae_label_selffed" in new:
            lines.append(f"  {'self-fed':<12} new {f(new.get('mae_label_selffed'))}   shipped "
                         f"{f(old and old.get('mae_label_selffed'))}   (the last unit as the daemon runs it)")
        if old is None:
            lines.append(f"  shipped not scored: {r.get('shipped_note')}")
    return lines


def main_all(args) -> int:
    """``fusiond train all`` (options in :func:`fusiond.learn.train.add_arguments`)."""
    from fusiond.recording import EXIT_BAD_RECORDING
    from fusiond.recording_cli import open_recording, truncation_as_lines

    infos = [open_recording(p, "train") for p in args.data]
    if any(i is None for i in infos):
        return EXIT_BAD_RECORDING
    out = Path(args.out)
    if out.suffix:
        print(f"fusiond train all: --out names a model directory (models/NAME/), got {out}")
        return 2
    t0 = time.monotonic()
    with truncation_as_lines("train", {i.path for i in infos}):
        results = train_all(list(args.data), out, quick=args.quick, init_dir=args.init_from,
                            shipped_dir=args.shipped, progress=not args.no_progress,
                            dmp_lag=None if args.dmp_lag == "none" else args.dmp_lag, pos_spline=args.pos_spline,
                            seed=recipes.SEED if getattr(args, "seed", None) is None else args.seed)
    for line in comparison_lines(results):
        print(line)
    print(f"models: {out}/ (orientation, position: .onnx, .json, .md, .pt; comparison.json) in "
          f"{time.monotonic() - t0:.0f} s")
    print(f"run them: fusiond run --model {out}  (with [fusion] estimator = \"cascade\"; the default filter "
          f"loads no cells)")
    return 0


__all__ = ["configs", "score", "train_all", "comparison_lines", "main_all"]
