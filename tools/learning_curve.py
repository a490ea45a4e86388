"""Accuracy vs minutes recorded, from scratch and fine-tuned from the shipped cells (NOT run: long).

For each length in ``--minutes`` (default 2 5 10 20 40), the first that many minutes of simulated
"rig" sessions (seeds 3000+, 10 min each, disjoint from the shipped training seeds 1000-1005 and
the evaluation seeds 2000-2004) are trained on with ``fusiond train all``'s recipe twice: from
scratch and ``--from models/``.  Every model, and the shipped one, is scored on the same held-out
session (seed 3999, never trained on): the MAE of the n-step increment against its labels and
against the truth, over its last 98 % in time (the WindowConfig split needs a training part).  Output: one JSON (``--json``) and a table.

Cost: a full recipe training per point and variant (4-5 min each on the shared 2-core machine for
the 12 min of the shipped training data; more for longer recordings), about 1.5-3 h for the
default lengths.  Do not run it on the shared machine during the day.

Usage::

    .venv/bin/python tools/learning_curve.py --work /tmp/lc --json out/learning-curve.json
    .venv/bin/python tools/learning_curve.py --minutes 1 --quick --work /tmp/lc   # a smoke run of the script
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RIG_SEEDS = tuple(range(3000, 3010))
HELD_OUT_SEED = 3999
SESSION_MIN = 10.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[2, 5, 10, 20, 40])
    ap.add_argument("--work", required=True, help="directory for the sessions and the models")
    ap.add_argument("--json", default=None)
    ap.add_argument("--quick", action="store_true", help="the --quick recipe (smoke run of the script only)")
    args = ap.parse_args(argv)

    import dataclasses

    from fusiond.core.cells import default_model_dir
    from fusiond.learn.checkpoint import load_checkpoint
    from fusiond.learn.data import WindowConfig, build_dataset
    from fusiond.learn.train_all import TARGETS, configs, score, train_all
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)

    def session(seed: int, minutes: float) -> Path:
        p = work / f"rig-seed{seed}-{minutes:g}min.mcap"
        if not p.exists():
            write_session(str(p), simulate(seed=seed, duration_s=minutes * 60.0))
        return p

    held = session(HELD_OUT_SEED, 5.0)
    held_windows = {}
    for kind in TARGETS:
        _, _, wcfg = configs(kind, quick=args.quick)
        ds = build_dataset([str(held)], dataclasses.replace(wcfg, split=(1, 1, 98), samples=None), progress=False)
        held_windows[kind] = ds.test
    shipped = {k: score(load_checkpoint(default_model_dir() / f"{k}.pt"), held_windows[k]) for k in TARGETS}
    rows = []
    for minutes in args.minutes:
        full, rest = int(minutes // SESSION_MIN), minutes % SESSION_MIN
        paths = [session(s, SESSION_MIN) for s in RIG_SEEDS[:full]]
        if rest > 0:
            paths.append(session(RIG_SEEDS[full], rest))
        for variant, init in (("scratch", None), ("fine-tuned", default_model_dir())):
            out = work / f"models-{minutes:g}min-{variant}"
            train_all(paths, out, quick=args.quick, init_dir=init, progress=True)
            for kind in TARGETS:
                m = score(load_checkpoint(out / f"{kind}.pt"), held_windows[kind])
                rows.append({"minutes": minutes, "variant": variant, "target": kind, "mae_label": m["mae_label"],
                             "mae_truth": m["mae_truth"], "shipped_mae_label": shipped[kind]["mae_label"],
                             "shipped_mae_truth": shipped[kind]["mae_truth"]})
                print(f"{minutes:6g} min {variant:<10} {kind:<11} vs truth "
                      + " ".join(f"{x:.4f}" for x in m["mae_truth"])
                      + "   shipped " + " ".join(f"{x:.4f}" for x in shipped[kind]["mae_truth"]))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"held_out_seed": HELD_OUT_SEED, "rig_seeds": RIG_SEEDS,
                                               "quick": args.quick, "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
