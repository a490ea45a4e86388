"""The fine-tune recipe search (docs/LEARNING.md, "The fine-tune recipe"): held-out windows of the training recordings only.

No unseen session and no truth is read.  Usage (after ``tools/learning_curve.py`` recorded and trained the scratch
points in ``--work``; one fit at a time, one torch thread)::

    nice -n 15 .venv/bin/python tools/fine_tune_search.py --work out/lc --out out/search --target orientation \
        --point 1 --cand 'C0-shipped-recipe={}' 'C1-lr1e-3={"lr": 0.001}'

For a point (1 or 2.5 min: the first training recordings of tools/learning_curve.py) and a target, the
windows are cut exactly as `fusiond train all` cuts them (train_all.configs + build_dataset, cached here),
each candidate fine-tunes the shipped checkpoint with fit() (what train all's train() runs) and is scored on
  - the test split (the last tenth of every recording: what `train all` reports; neither training nor early
    stopping saw it) -- the selection metric;
  - the val split (used by early stopping; informative).
The from-scratch checkpoint of twice the data (last session's, copied, trained on the first 8/10 of a superset
of these recordings) and the shipped one are scored on the same windows for reference.
"""
import argparse, json, pickle, sys, time, dataclasses
from pathlib import Path
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from fusiond.learn import train_all as ta
from fusiond.learn.checkpoint import load_checkpoint
from fusiond.learn.config import TrainConfig
from fusiond.learn.data import build_dataset
from fusiond.learn.train import evaluate, fit

SEEDS = {1.0: [3000], 2.5: [3000, 3001], 5.0: [3000, 3001, 3002]}
DOUBLE = {1.0: "2p5min", 2.5: "5min"}

ap = argparse.ArgumentParser()
ap.add_argument("--work", default="out/lc", help="tools/learning_curve.py's work directory (recordings, scratch models)")
ap.add_argument("--out", default="out/search", help="where the window caches and results-TARGET-POINT.json go")
ap.add_argument("--target", required=True)
ap.add_argument("--point", type=float, required=True)
ap.add_argument("--cand", nargs="+", required=True, help="NAME=JSON: TrainConfig values over the shipped recipe's; NAME starting S-: from scratch")
a = ap.parse_args()
LC, HERE = Path(a.work).resolve(), Path(a.out).resolve()
HERE.mkdir(parents=True, exist_ok=True)
torch.set_num_threads(1)
mcfg, tcfg0, wcfg = ta.configs(a.target)
cache = HERE / f"ds-{a.target}-{a.point:g}.pkl"
if cache.exists():
    splits = pickle.loads(cache.read_bytes())
else:
    t = time.monotonic()
    splits = build_dataset([str(LC / f"live-{s}.mcap") for s in SEEDS[a.point]], wcfg, progress=False)
    cache.write_bytes(pickle.dumps(splits))
    print(f"windows {len(splits.train)}/{len(splits.val)}/{len(splits.test)} in {time.monotonic()-t:.0f} s", flush=True)

def summary(m):
    out = {"mae_label": m["mae_label"], "mean": float(np.mean(m["mae_label"]))}
    if "mae_label_selffed" in m:
        out["selffed"] = m["mae_label_selffed"]; out["mean_selffed"] = float(np.mean(m["mae_label_selffed"]))
    return out

res_path = HERE / f"results-{a.target}-{a.point:g}.json"
res = json.loads(res_path.read_text()) if res_path.exists() else {}
refs = {"shipped": ROOT / "models" / f"{a.target}.pt",
        f"scratch {DOUBLE[a.point]}": LC / f"models-{DOUBLE[a.point]}-scratch" / f"{a.target}.pt",
        f"scratch {a.point:g}min": LC / f"models-{a.point:g}min-scratch".replace(".", "p") / f"{a.target}.pt"}
for name, p in refs.items():
    if name in res: continue
    ck = load_checkpoint(p)
    res[name] = {"test": summary(ta.score(ck, splits.test)), "val": summary(ta.score(ck, splits.val))}
    res_path.write_text(json.dumps(res, indent=1))
init = load_checkpoint(ROOT / "models" / f"{a.target}.pt")
for c in a.cand:
    name, _, js = c.partition("=")
    if name in res: print("have", name); continue
    kw = dict(dataclasses.asdict(tcfg0)); kw.update(json.loads(js)); tcfg = TrainConfig(**kw)
    t = time.monotonic()
    model, hist, stats, prep = fit(splits, mcfg, tcfg, progress=False, log=lambda *x: None,
                                   init=None if name.startswith("S-") else init)  # S-: from scratch (informative)
    secs = time.monotonic() - t
    res[name] = {"overrides": json.loads(js), "test": summary(evaluate(model, prep["test"])),
                 "val": summary(evaluate(model, prep["val"])), "epochs": len(hist), "stop": hist[-1]["stop"],
                 "best_epoch": int(np.argmin([h["val_loss"] for h in hist]) + 1), "seconds": secs,
                 "val_loss": [round(h["val_loss"], 5) for h in hist]}
    res_path.write_text(json.dumps(res, indent=1))
    print(name, json.dumps({k: res[name][k] for k in ("test", "epochs", "best_epoch", "stop", "seconds")}), flush=True)
for n, r in res.items():
    k = "mean_selffed" if a.target == "position" else "mean"
    print(f"{n:<22} test {r['test'][k]:.5f} val {r['val'][k]:.5f}  " + " ".join(f"{x:.4f}" for x in r["test"]["mae_label"])
          + (f"  ep {r['epochs']} best {r['best_epoch']} {r['stop']} {r['seconds']:.0f}s" if "epochs" in r else ""))
