"""Issue 15, round 2 of the fine-tune search: rehearsal, L2-SP, weight averaging, weight-space interpolation.

Like tools/fine_tune_search.py (the held-out windows of the training recordings: the test split, the last tenth
of every recording), plus a validation score through the daemon's core on validation sessions of the tilt family
recorded through the live daemon with their own seeds (``--val``: live-SEED.mcap + .truth.mcap, 3980 and 3981 by
default, recorded there first when missing, 60 s each, as tools/learning_curve.py records; never the unseen sessions
3990-3992).  Each candidate's orientation cell is put beside the fine-tuned position cell
of the same point (``--work``/models-Nmin-fine-tuned) and replayed.

    nice -n 19 .venv/bin/python tools/fine_tune_search2.py --work out/lc --out out/search --val out/val \
        --point 1 --cand 'R50={"rehearsal": 0.5}' 'L2={"l2sp": 0.01}'

``--cand NAME=JSON``: TrainConfig values over the current fine-tune recipe's (recipes.recipe(target,
fine_tune=True)); ``W:BASE@a`` interpolates candidate BASE's trained weights with the shipped ones at a.
"""
import argparse, dataclasses, json, pickle, shutil, sys, time
from pathlib import Path
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT)); sys.path.insert(0, str(ROOT / "tools")); sys.path.insert(0, str(ROOT / "bench"))
from fusiond.learn import recipes, train_all as ta
from fusiond.learn.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from fusiond.learn.config import TrainConfig
from fusiond.learn.data import build_dataset
from fusiond.learn.export import export_checkpoint
from fusiond.learn.train import evaluate, fit, interpolate_weights, prepare

SEEDS = {1.0: [3000], 2.5: [3000, 3001], 5.0: [3000, 3001, 3002]}
DIRS = {1.0: "1min", 2.5: "2p5min", 5.0: "5min"}

ap = argparse.ArgumentParser()
ap.add_argument("--work", default="out/lc")
ap.add_argument("--out", default="out/search")
ap.add_argument("--val", default="out/val")
ap.add_argument("--val-seeds", type=int, nargs="+", default=[3980, 3981])
ap.add_argument("--point", type=float, required=True)
ap.add_argument("--reh-seeds", type=int, nargs="+", default=[1000, 1001])
ap.add_argument("--cand", nargs="+", required=True)
ap.add_argument("--refs", action="store_true", help="score the reference model dirs on the validation sessions")
a = ap.parse_args()
LC, HERE, VAL = Path(a.work).resolve(), Path(a.out).resolve(), Path(a.val).resolve()
for s in a.val_seeds:  # the validation sessions: recorded through the live daemon like the curve's (60 s of tilt)
    if not (VAL / f"live-{s}.mcap").exists():
        import learning_curve as lc
        VAL.mkdir(parents=True, exist_ok=True)
        print("recorded", lc.record_live(VAL / f"live-{s}.mcap", s, 60.0, VAL, ROOT / "models"), flush=True)
HERE.mkdir(parents=True, exist_ok=True)
torch.set_num_threads(1)
target = "orientation"
mcfg, tcfg0, wcfg = ta.configs(target, fine_tune=True)
cache = HERE / f"ds-{target}-{a.point:g}.pkl"
if cache.exists():
    splits = pickle.loads(cache.read_bytes())
else:
    splits = build_dataset([str(LC / f"live-{s}.mcap") for s in SEEDS[a.point]], wcfg, progress=False)
    cache.write_bytes(pickle.dumps(splits))

_reh = None
def rehearsal_pool():
    global _reh
    if _reh is None:
        rc = HERE / f"reh-{target}-{'-'.join(map(str, a.reh_seeds))}.pkl"
        if rc.exists():
            _reh = pickle.loads(rc.read_bytes())
        else:
            from fusiond.learn.train_all import simulate_training_data
            t = time.monotonic()
            paths = simulate_training_data(HERE / "sim", seeds=a.reh_seeds)
            print(f"simulated in {time.monotonic() - t:.0f} s", flush=True); t = time.monotonic()
            _reh = build_dataset([str(p) for p in paths], wcfg, progress=False).train
            print(f"rehearsal windows {len(_reh)} in {time.monotonic() - t:.0f} s", flush=True)
            rc.write_bytes(pickle.dumps(_reh))
    return _reh

def val_score(name, ori_ckpt_path):
    """Orientation MAE (deg) through the daemon's core on the validation sessions."""
    import learning_curve as lc
    d = HERE / "dirs" / f"{a.point:g}-{name}"
    if not (d / "orientation.onnx").exists():
        if d.exists(): shutil.rmtree(d)
        shutil.copytree(LC / f"models-{DIRS[a.point]}-fine-tuned", d)
        export_checkpoint(load_checkpoint(ori_ckpt_path), d / "orientation.onnx")
    out = {}
    for s in a.val_seeds:
        r = lc.score_session(VAL, VAL / f"live-{s}.mcap", {"shipped": ROOT / "models", f"{a.point:g}-{name}": d})
        out[s] = r["estimators"][f"{a.point:g}-{name}"]["ori"]
    return out

def summary(m):
    return {"mae_label": m["mae_label"], "mean": float(np.mean(m["mae_label"]))}

res_path = HERE / f"results2-{target}-{a.point:g}.json"
res = json.loads(res_path.read_text()) if res_path.exists() else {}
def save(): res_path.write_text(json.dumps(res, indent=1))
if a.refs:
    refs = {"shipped": ROOT / "models", "ft-current": LC / f"models-{DIRS[a.point]}-fine-tuned",
            "scratch-same": LC / f"models-{DIRS[a.point]}-scratch",
            "scratch-double": LC / f"models-{ {1.0: '2p5min', 2.5: '5min'}[a.point] }-scratch"}
    import learning_curve as lc
    for n, d in refs.items():
        key = f"REF {n}"
        if key in res and "valsess" in res[key]: continue
        ck = load_checkpoint(d / f"{target}.pt")
        r = {"test": summary(ta.score(ck, splits.test)), "val": summary(ta.score(ck, splits.val)), "valsess": {}}
        for s in a.val_seeds:
            nm = f"ref-{d.name}"
            r["valsess"][s] = lc.score_session(VAL, VAL / f"live-{s}.mcap", {"shipped": ROOT / "models", nm: d})["estimators"][nm]["ori"]
        res[key] = r; save()
        print(key, json.dumps(r), flush=True)
init = load_checkpoint(ROOT / "models" / f"{target}.pt")
for c in a.cand:
    name, _, js = c.partition("=")
    if name in res: print("have", name); continue
    t = time.monotonic()
    if name.startswith("W:"):  # W:BASE@alpha
        base, _, al = name[2:].partition("@")
        ck = load_checkpoint(HERE / "ckpt" / f"{a.point:g}-{base}.pt")
        model = ck.build()
        anchor = {k: p.detach().clone() for k, p in init.build().named_parameters()}
        interpolate_weights(model, anchor, float(al))
        te = prepare(splits.test, mcfg, np.random.default_rng(2)); va = prepare(splits.val, mcfg, np.random.default_rng(1))
        r = {"base": base, "alpha": float(al), "test": summary(evaluate(model, te)), "val": summary(evaluate(model, va))}
        ck2 = dataclasses.replace(ck, state_dict=model.state_dict())
    else:
        kw = dict(dataclasses.asdict(tcfg0)); kw.update(json.loads(js)); tcfg = TrainConfig(**kw)
        reh = rehearsal_pool() if tcfg.rehearsal > 0 else None
        model, hist, stats, prep = fit(splits, mcfg, tcfg, progress=False, log=lambda *x: print(*x, flush=True), init=init, rehearsal=reh)
        r = {"overrides": json.loads(js), "test": summary(evaluate(model, prep["test"])),
             "val": summary(evaluate(model, prep["val"])), "epochs": len(hist), "stop": hist[-1]["stop"],
             "best_epoch": int(np.argmin([h["val_loss"] for h in hist]) + 1), "seconds": time.monotonic() - t}
        ck2 = Checkpoint(name="orientation", model=mcfg, train=tcfg, state_dict=model.state_dict(), window={},
                         stats=stats, sources=[], metrics={}, history=hist, git_rev="")
    p = HERE / "ckpt" / f"{a.point:g}-{name.replace('/', '_')}.pt"; p.parent.mkdir(exist_ok=True)
    save_checkpoint(p, ck2)
    r["valsess"] = val_score(name.replace('/', '_').replace(':', '_').replace('@', '_'), p)
    r["valsess_mean"] = float(np.mean(list(r["valsess"].values())))
    res[name] = r; save()
    print(name, json.dumps({k: r.get(k) for k in ("test", "valsess", "valsess_mean", "epochs", "best_epoch", "seconds")}), flush=True)
for n, r in res.items():
    vs = r.get("valsess", {})
    print(f"{n:<26} test {r['test']['mean']:.5f} val {r['val']['mean']:.5f}  valsess "
          + " ".join(f"{v:.4f}" for v in vs.values()) + (f"  mean {np.mean(list(vs.values())):.4f}" if vs else "")
          + (f"  ep {r['epochs']} best {r['best_epoch']} {r['seconds']:.0f}s" if "epochs" in r else ""))
