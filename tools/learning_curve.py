"""Train on your own rig, measured end to end: record through the live daemon, ``train all``, score through the daemon.

Issue 15's targets, on simulated recordings of a motion family the shipped cells never trained on
(``tilt``: the shipped cascade cells trained on ``general`` only, the residual cells on general,
palpation and reach; their sidecars and ``bench/accuracy.py`` say so):

* models from ``fusiond train all`` on 5 minutes beat the shipped ones through the daemon, on unseen
  sessions of that family;
* fine-tuning (``--from models/``) reaches the from-scratch accuracy with at most half the data.

Four phases, each resumable (an artefact that exists is not made again; rerun the same command after
an interruption):

1. **record**: every session is simulated (:func:`fusiond.sim.iter_datagrams`, ``family_config(FAMILY,
   lab_timing())``, one stylus, fixed seeds) and streamed over UDP at real-time pace to a fresh ``fusiond
   run --record`` daemon (``[fusion] estimator = "cascade"``, the shipped ``models/``); the daemon's own
   recording is what the later phases read (``live-SEED.mcap``).  The simulator's session with the same
   seed and start instant (so its truth is on the daemon's clock) is written beside it
   (``live-SEED.truth.mcap``) and used for nothing but the truth.  Training sessions: seeds 3000-3003 of
   1, 1.5, 2.5 and 5 min (cumulative 1, 2.5, 5, 10 min); unseen sessions: seeds 3990-3992, 60 s each.
2. **train**: per point of ``--minutes`` (a cumulative length: 1, 2.5, 5 or 10) and per variant,
   ``fusiond train all --data live-3000.mcap ... --out models-Nmin-VARIANT/`` (``scratch``, and
   ``fine-tuned`` with ``--from`` the shipped ``models/``), as a subprocess, its output in ``logs/``.
   ``--train-seeds S ...`` (default 0): each point and variant once per training seed (``train all --seed S``,
   every draw of the training); seed 0 keeps the names above (``recipes.SEED``, 0, is ``train all``'s default
   seed), another seed adds ``-seedS`` to the model directory and the log and `` seedS`` to the estimator's
   name (``5min scratch seed1``; its pose caches likewise).
3. **score**: every unseen recording is replayed through the daemon's core (:func:`fusiond.replay.replay`,
   what ``fusiond replay --model DIR`` runs) with the cascade and each model directory (the shipped
   one and every trained one), and with the default filter (no cells); the poses are scored against
   the simulator truth beside the baselines on the same poses: ``cv`` (constant velocity from the last
   two fixes that had arrived), ``hold`` (the newest fix) and ``kalman`` (``bench/kalman_reference.py``).
   The metrics are ``bench/accuracy.py``'s: position MAE (mm, mean |e| over x, y, z) overall and in
   vision, orientation MAE (deg, both constant rotations fitted out).  The replayed poses are cached
   (``poses/``).  Informative, for every estimator alike: the position MAE from 10 s after the first
   scored pose ("after 10 s", the start-up transient left out).  The replay of each unseen recording with
   the shipped cells is checked against the poses the live
   daemon published (``identical``).
4. **report**: a table per model directory (medians over the unseen sessions, and per session), the
   JSON (``--json``) and the curve as a PNG (``--png``; training seed 0 only).  With more than one training
   seed, "medians over training seeds": per point and variant the per-seed figures (each the median over the
   unseen sessions), their median and min-max; per fine-tune/scratch pair (fine-tuned on at most half the
   minutes) the verdict from the medians over the seeds both models have (reached when fine-tuned <= scratch),
   the per-seed differences and in how many seeds the fine-tune reaches scratch with the same seed
   (:func:`over_seeds`; in the JSON as ``over_training_seeds``).

Cost on the shared 2-core machine: ~13 min of real-time recording, then one full ``train all`` per
point and variant (about 1-8 min each, longer for more minutes), then ~30 s of replay per unseen
session and model directory.  Run it under ``nice``; one training at a time, one torch thread.

Usage::

    nice -n 15 .venv/bin/python tools/learning_curve.py --work out/lc --json out/lc/curve.json \\
        --png docs/figures/learning-curve.png
    nice -n 15 .venv/bin/python tools/learning_curve.py --work out/lc --minutes 5       # the 5-minute point only
    .venv/bin/python tools/learning_curve.py --work out/lc --report-only --json out/lc/curve.json   # re-print
    nice -n 19 .venv/bin/python tools/learning_curve.py --work out/lc --minutes 5 --variants scratch \\
        --train-seeds 1 2                                        # two more training seeds of one model
    .venv/bin/python tools/learning_curve.py --work out/lc --report-only --train-seeds 0 1 2  # with the seeds
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

FAMILY = "tilt"
#: (seed, seconds): the training sessions, in the order they are pooled (cumulative 1, 2.5, 5, 10 min)
TRAIN_SESSIONS = ((3000, 60.0), (3001, 90.0), (3002, 150.0), (3003, 300.0))
#: (seed, seconds): the unseen sessions every model is scored on (never trained on)
UNSEEN_SESSIONS = ((3990, 60.0), (3991, 60.0), (3992, 60.0))
VARIANTS = ("scratch", "fine-tuned")
SETTLE_US = 10_000_000  # "settled" position MAE: the poses from 10 s after the first scored one


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ----------------------------------------------------------------------------
# 1. record through the live daemon


def sim_config(family: str = FAMILY):
    """The simulator configuration of every session: ``fusiond simulate --family FAMILY`` (lab timing)."""
    from fusiond.sim import SimConfig, family_config, lab_timing

    return family_config(family, lab_timing(SimConfig()))


def _status(path: str):
    from fusiond.service.status_cli import StatusUnavailable, query

    try:
        return query(path)
    except StatusUnavailable:
        return None


def _wait(pred, timeout_s: float, what: str):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise RuntimeError(f"timed out waiting for {what}")


def record_live(out: Path, seed: int, duration_s: float, work: Path, model_dir: Path) -> dict:
    """Stream one simulated session to a fresh ``fusiond run --record`` daemon; write its recording to ``out``.

    Returns the session's figures (datagrams sent, sent late, the daemon's final status counters).
    Also writes ``out`` with suffix ``.truth.mcap``: the simulator's session with the same seed and start
    instant (its truth on the daemon clock).
    """
    from fusiond.recording import write_session
    from fusiond.sim import iter_datagrams, simulate

    cfg = sim_config()
    toml = work / "cascade.toml"
    toml.write_text('[fusion]\nestimator = "cascade"\n')
    partial = out.with_name(out.stem + ".partial.mcap")
    partial.unlink(missing_ok=True)
    logs = work / "logs"
    logs.mkdir(exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    for k in ("RUNTIME_DIRECTORY", "NOTIFY_SOCKET", "WATCHDOG_USEC"):
        env.pop(k, None)
    with tempfile.TemporaryDirectory(prefix="fusiond-lc-") as tmp:
        status_path = str(Path(tmp) / "status.sock")
        err = open(logs / f"daemon-{out.stem}.log", "w")
        proc = subprocess.Popen([sys.executable, "-m", "fusiond", "run", "--config", str(toml), "--ingest",
                                 "127.0.0.1:0", "--publish", "127.0.0.1:0", "--status-socket", status_path,
                                 "--model", str(model_dir), "--record", str(partial), "--log-level", "warning"],
                                env=env, stdout=err, stderr=subprocess.STDOUT, cwd=str(work))
        try:
            before = _wait(lambda: _status(status_path) or proc.poll() is not None, 60, "the daemon's status")
            if proc.poll() is not None:
                raise RuntimeError(f"the daemon exited {proc.returncode}; see {err.name}")
            host, port = before["ingest"].rsplit(":", 1)
            ingest = (host, int(port))
            t0_us = time.time_ns() // 1000 + 1_000_000  # 1 s lead: the first chunk is generated before it is due
            q: queue.Queue = queue.Queue(maxsize=50_000)

            def produce() -> None:
                try:
                    for d in iter_datagrams(seed, 1, cfg, t0_us, duration_s):
                        if d.stream != "truth":
                            q.put(d)
                finally:
                    q.put(None)

            sys.setswitchinterval(0.0005)
            threading.Thread(target=produce, daemon=True).start()
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sent = {"imu": 0, "dmp": 0, "pos": 0}
            late = 0
            next_report = time.monotonic() + 30.0
            while (d := q.get()) is not None:
                wait = d.arrival_us * 1e-6 - time.time()
                if wait > 0:
                    time.sleep(wait)
                elif wait < -0.005:
                    late += 1
                sock.sendto(d.data, ingest)
                sent[d.stream] += 1
                if time.monotonic() > next_report:
                    next_report += 30.0
                    log(f"  {out.name}: {(d.arrival_us - t0_us) / 1e6:5.0f} / {duration_s:g} s streamed")
            sock.close()

            def handled():
                doc = _status(status_path)
                return doc if doc and all(doc["sources"][k]["packets"] == sent[k] for k in sent) else None

            doc = _wait(handled, 30, "every datagram handled")
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            err.close()
    if rc != 0:
        raise RuntimeError(f"the daemon exited {rc} after the session; see {err.name}")
    truth = out.with_name(out.stem + ".truth.mcap")
    sess = simulate(seed, duration_s, 1, cfg, t0_us=t0_us)
    if sess.counts["imu"] != sent["imu"]:
        raise RuntimeError(f"the regenerated session has {sess.counts['imu']} IMU samples, {sent['imu']} were sent")
    write_session(str(truth), sess)
    partial.rename(out)
    return {"seed": seed, "duration_s": duration_s, "t0_us": t0_us, "sent": sent, "sent_late_5ms": late,
            "status": {k: doc.get(k) for k in ("ticks", "published", "rejected", "merged", "overload", "dropped",
                                               "lost", "estimator") if k in doc}}


def ensure_recordings(work: Path, model_dir: Path) -> dict:
    """Record every session not recorded yet; returns ``{seed: path}``."""
    meta_path = work / "recordings.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    paths = {}
    for seed, dur in TRAIN_SESSIONS + UNSEEN_SESSIONS:
        p = work / f"live-{seed}.mcap"
        if not p.exists():
            log(f"record: seed {seed}, {dur:g} s of {FAMILY} through a live fusiond run --record ...")
            t = time.monotonic()
            meta[str(seed)] = record_live(p, seed, dur, work, model_dir)
            meta_path.write_text(json.dumps(meta, indent=2) + "\n")
            log(f"record: {p.name} in {time.monotonic() - t:.0f} s: {meta[str(seed)]}")
        paths[seed] = p
    return paths


# ----------------------------------------------------------------------------
# 2. train all


def train_sessions_for(minutes: float) -> list[int]:
    """The training seeds whose cumulative length is ``minutes`` (one of 1, 2.5, 5, 10)."""
    total = 0.0
    for i, (_, dur) in enumerate(TRAIN_SESSIONS):
        total += dur / 60.0
        if abs(total - minutes) < 1e-6:
            return [s for s, _ in TRAIN_SESSIONS[: i + 1]]
    cum = np.cumsum([d / 60.0 for _, d in TRAIN_SESSIONS])
    raise SystemExit(f"--minutes {minutes:g}: one of {', '.join(f'{c:g}' for c in cum)} (cumulative session lengths)")


def seed_tag(seed: int, sep: str = "-") -> str:
    """What a training seed adds to a name: nothing for seed 0 (the names before seeds existed), else ``-seedS``."""
    return f"{sep}seed{seed}" if seed else ""


def model_dir(work: Path, minutes: float, variant: str, seed: int = 0) -> Path:
    """``work/models-5min-scratch``, ``work/models-2p5min-fine-tuned`` (``train all --out`` takes no dot); training
    seed ``seed`` other than 0: ``work/models-5min-scratch-seed1``."""
    return work / (f"models-{minutes:g}min-{variant}".replace(".", "p") + seed_tag(seed))


def model_name(minutes: float, variant: str, seed: int = 0) -> str:
    """The estimator's name in the tables, the JSON and the pose caches: ``5min scratch``, ``5min scratch seed1``."""
    return f"{minutes:g}min {variant}" + seed_tag(seed, " ")


def parse_name(name: str):
    """``(minutes, variant, seed)`` of a :func:`model_name`, None for another estimator (``shipped``)."""
    head, _, rest = name.partition("min ")
    if not rest:
        return None
    variant, _, s = rest.partition(" seed")
    try:
        return float(head), variant, int(s) if s else 0
    except ValueError:
        return None


def ensure_model(work: Path, paths: dict, minutes: float, variant: str, shipped: Path, seed: int = 0) -> Path:
    """``fusiond train all --seed SEED`` on the first ``minutes`` of training recordings (skipped when already done)."""
    out = model_dir(work, minutes, variant, seed)
    if (out / "comparison.json").exists():
        return out
    data = [str(paths[s]) for s in train_sessions_for(minutes)]
    cmd = [sys.executable, "-m", "fusiond", "train", "all", "--data", *data, "--out", str(out), "--shipped",
           str(shipped)]
    if variant == "fine-tuned":
        cmd += ["--from", str(shipped)]
    if seed:  # seed 0: the command as before (recipes.SEED, 0, is train all's default)
        cmd += ["--seed", str(seed)]
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    logf = work / "logs" / f"train-{minutes:g}min-{variant}{seed_tag(seed)}.log"
    logf.parent.mkdir(exist_ok=True)
    log(f"train: {minutes:g} min {variant}, training seed {seed} ({len(data)} recording(s)) -> {out.name} (log {logf})")
    t = time.monotonic()
    with open(logf, "w") as f:
        rc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, cwd=str(ROOT)).returncode
    if rc != 0:
        raise SystemExit(f"fusiond train all exited {rc}; see {logf}")
    secs = time.monotonic() - t
    (out / "train_seconds.txt").write_text(f"{secs:.1f}\n")
    log(f"train: {out.name} in {secs:.0f} s")
    return out


# ----------------------------------------------------------------------------
# 3. score through the daemon's core


def _pose_cols(poses) -> dict:
    from fusiond.replay import poses_to_arrays

    c = poses_to_arrays([p for p in poses if p.dev == 0])
    return {"seq": c["imu_seq"], "ts": c["ts"], "arr": c["arrival"], "p": c["p"], "q": c["q"]}


def replayed(work: Path, rec_path: Path, name: str, fusion_config, model_dir: Path | None) -> dict:
    """The poses of stylus 0 of a replay of ``rec_path`` (cached in ``poses/``)."""
    from fusiond.core.cells import load_cells
    from fusiond.replay import replay

    cache = work / "poses" / f"{rec_path.stem}--{name}.npz"
    if cache.exists():
        with np.load(cache) as z:
            return {k: z[k] for k in z.files}
    cells = load_cells(model_dir) if model_dir is not None else None
    res = replay(rec_path, cells=cells, fusion_config=fusion_config)
    cols = _pose_cols(res.poses)
    cache.parent.mkdir(exist_ok=True)
    np.savez(cache, **cols)
    return cols


def score_session(work: Path, rec_path: Path, model_dirs: dict) -> dict:
    """Every model directory (cascade), the filter and the baselines on one unseen recording, on shared poses."""
    from accuracy import VISION_MS, _scores
    from fusiond.core.fusion import FusionConfig
    from fusiond.learn.labels import arrived_fixes, newest_fix_age_ms
    from fusiond.metrics import constant_velocity, hold_newest, interpolate_reference, rotations, \
        two_sided_offsets
    from fusiond.recording import load_recording
    from fusiond.replay import compare_with_recorded, replay

    rec = load_recording(rec_path)
    truth = load_recording(rec_path.with_name(rec_path.stem + ".truth.mcap")).truth[0]
    per = {"filter": replayed(work, rec_path, "filter", FusionConfig(), None)}
    cascade = FusionConfig(estimator="cascade")
    for name, d in model_dirs.items():
        per[name] = replayed(work, rec_path, name, cascade, d)
    check_path = work / "poses" / f"{rec_path.stem}--live-check.json"
    if not check_path.exists():  # the live daemon ran the cascade with the shipped cells: replay must reproduce it
        res = replay(rec_path, model_dir=model_dirs["shipped"])
        check_path.write_text(json.dumps(compare_with_recorded(rec, res.poses)) + "\n")
    live_check = json.loads(check_path.read_text())
    seqs = None
    for c in per.values():
        seqs = set(c["seq"].tolist()) if seqs is None else seqs & set(c["seq"].tolist())
    kal = None
    kal_cache = work / "poses" / f"{rec_path.stem}--kalman.npz"
    if kal_cache.exists():
        with np.load(kal_cache) as z:
            kal = {k: z[k] for k in z.files}
    else:
        from kalman_reference import kalman_estimates

        kal = kalman_estimates(load_recording(rec_path))
        np.savez(kal_cache, imu_seq=kal["imu_seq"], p=kal["p"])
    kp = {int(s): p for s, p in zip(kal["imu_seq"], kal["p"]) if np.all(np.isfinite(p))}
    seqs = np.array(sorted(seqs & set(kp)), dtype=np.int64)
    ref = per["filter"]
    idx = {name: {int(s): i for i, s in enumerate(c["seq"])} for name, c in per.items()}
    ri = np.array([idx["filter"][s] for s in seqs])
    ts, arr = ref["ts"][ri], ref["arr"][ri]
    tp, tq, valid = interpolate_reference(truth["ts"], truth["p"], truth["q"], ts)
    seqs, ts, arr, tp, tq = seqs[valid], ts[valid], arr[valid], tp[valid], tq[valid]
    fx = arrived_fixes(rec.pos[0])
    age_ms = newest_fix_age_ms(fx, arr, ts)
    vis = age_ms <= VISION_MS
    none = np.zeros(len(seqs), bool)
    settled = ts >= ts[0] + SETTLE_US  # informative: the start-up transient left out, for every estimator alike
    out = {"n": int(len(seqs)), "vision_share": float(vis.mean()), "live_replay_identical": live_check,
           "estimators": {}, "baselines": {}}
    for name, c in per.items():
        ii = np.array([idx[name][s] for s in seqs])
        P, Q = c["p"][ii], c["q"][ii]
        sc = _scores(P - tp, vis, none)
        cw, cb = two_sided_offsets(Q, tq)
        sc["ori"] = float(np.degrees(((cw * rotations(tq) * cb).inv() * rotations(Q)).magnitude()).mean())
        out["estimators"][name] = {k: sc[k] for k in ("all", "vis", "ori")}
        out["estimators"][name]["settled"] = float(np.abs(P - tp)[settled].mean(axis=1).mean())
    hp, vh = hold_newest(arr, fx["arrival"], fx["p"])
    cp, vc = constant_velocity(arr, ts, fx["arrival"], fx["t"], fx["p"])
    kp_arr = np.array([kp[int(s)] for s in seqs])
    for name, (p, v) in {"cv": (cp, vc), "hold": (hp, vh), "kalman": (kp_arr, np.ones(len(seqs), bool))}.items():
        e = p - tp
        good = v & np.all(np.isfinite(e), axis=1)
        sc = _scores(e[good], vis[good], none[good])
        out["baselines"][name] = {"all": sc["all"], "vis": sc["vis"],
                                  "settled": float(np.abs(e[good & settled]).mean(axis=1).mean())}
    dm = rec.dmp[0]
    hq, vq = hold_newest(arr, dm["arrival"], dm["q"])
    cw, cb = two_sided_offsets(hq[vq], tq[vq])
    out["baselines"]["hold"]["ori"] = float(np.degrees(((cw * rotations(tq[vq]) * cb).inv()
                                                         * rotations(hq[vq])).magnitude()).mean())
    return out


# ----------------------------------------------------------------------------
# 4. report


def _med(xs):
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return statistics.median(xs) if xs else float("nan")


def over_seeds(result: dict) -> dict:
    """Per point and variant, its figures per training seed and over the seeds; the fine-tune/scratch pairs.

    A model's figure at one seed is the median over the unseen sessions (as in the tables); over the seeds, the
    median of those (and their min-max).  A pair (fine-tuned on ``small`` minutes, scratch on ``big`` >= 2 x
    ``small``) is judged on the seeds both models have: "reached" when the median over those seeds of the
    fine-tuned figure is <= the scratch one's; ``paired`` counts the seeds where the fine-tune with that seed
    reaches scratch with the same seed.  Empty unless some model has more than one training seed.
    """
    sessions = result["sessions"]
    names = list(next(iter(sessions.values()))["estimators"])
    per: dict = {}
    for n in names:
        key = parse_name(n)
        if key is None:
            continue
        m, v, seed = key
        per.setdefault((m, v), {})[seed] = {k: _med([s["estimators"][n][k] for s in sessions.values()])
                                            for k in ("all", "ori")}
    if not any(len(d) > 1 for d in per.values()):
        return {}
    models = {}
    for (m, v), d in sorted(per.items(), key=lambda kv: (kv[0][0], VARIANTS.index(kv[0][1]))):
        seeds = sorted(d)
        models[model_name(m, v)] = {"minutes": m, "variant": v, "seeds": seeds, **{
            k: {"median": statistics.median(d[s][k] for s in seeds), "per_seed": {str(s): d[s][k] for s in seeds},
                "min": min(d[s][k] for s in seeds), "max": max(d[s][k] for s in seeds)} for k in ("all", "ori")}}
    pairs = []
    mins = sorted({m for m, _ in per})
    for big in mins:
        for small in mins:
            ft, sc = per.get((small, "fine-tuned")), per.get((big, "scratch"))
            if small > big / 2 or ft is None or sc is None:
                continue
            seeds = sorted(set(ft) & set(sc))
            if len(seeds) < 2:
                continue
            pr = {"fine_tuned_minutes": small, "scratch_minutes": big, "seeds": seeds}
            for k in ("all", "ori"):
                f, c = statistics.median(ft[s][k] for s in seeds), statistics.median(sc[s][k] for s in seeds)
                diff = {str(s): ft[s][k] - sc[s][k] for s in seeds}
                pr[k] = {"fine_tuned": f, "scratch": c, "reached": bool(f <= c), "diff_per_seed": diff,
                         "rel_diff_per_seed": {str(s): (ft[s][k] - sc[s][k]) / sc[s][k] for s in seeds},
                         "paired_reached": sum(ft[s][k] <= sc[s][k] for s in seeds)}
            pairs.append(pr)
    return {"models": models, "pairs": pairs}


def seed_lines(ov: dict) -> list[str]:
    """The "medians over training seeds" section of the report (:func:`over_seeds`)."""
    if not ov:
        return []
    lines = ["medians over training seeds (train all --seed; a seed's figure is the median over the unseen sessions, "
             "as above; median over the seeds (per seed in brackets) [min-max]):",
             f"  {'model':<20} {'seeds':<8} {'pos all mm':>36} {'ori deg':>40}"]
    for n, d in ov["models"].items():
        cells = []
        for k, fmt in (("all", "{:.3f}"), ("ori", "{:.4f}")):
            e = d[k]
            cells.append((fmt.format(e["median"]) + " (" + "/".join(fmt.format(x) for x in e["per_seed"].values())
                          + f") [{fmt.format(e['min'])}-{fmt.format(e['max'])}]").rjust(36 if k == "all" else 40))
        lines.append(f"  {n:<20} {','.join(map(str, d['seeds'])):<8} " + " ".join(cells))
    lines.append("  fine-tuned reaches scratch with more data: the medians over the seeds both have (fine-tuned <= "
                 "scratch); per seed fine-tuned - scratch (relative), and in how many seeds the fine-tune reaches "
                 "scratch with the same seed:")
    for pr in ov["pairs"]:
        parts = []
        for k, lab, fmt in (("orientation", "ori", "{:.4f}"), ("position", "all", "{:.3f}")):
            e = pr[lab]
            parts.append(f"{k} {fmt.format(e['fine_tuned'])} vs {fmt.format(e['scratch'])} "
                         f"({'yes' if e['reached'] else 'NO'}; per seed "
                         + "/".join(f"{e['diff_per_seed'][str(s)]:+.4f} ({100 * e['rel_diff_per_seed'][str(s)]:+.1f} %)"
                                    for s in pr["seeds"])
                         + f"; paired {e['paired_reached']}/{len(pr['seeds'])})")
        lines.append(f"  fine-tuned on {pr['fine_tuned_minutes']:g} min vs scratch on {pr['scratch_minutes']:g} min "
                     f"(seeds {', '.join(map(str, pr['seeds']))}): " + "; ".join(parts))
    return lines


def report(result: dict) -> list[str]:
    """The tables: per estimator, medians over the unseen sessions, then per session."""
    sessions = result["sessions"]
    names = list(next(iter(sessions.values()))["estimators"])
    lines = [f"unseen {FAMILY} sessions (seeds {', '.join(sessions)}), recorded through fusiond run --record; "
             "replayed through the daemon's core; medians over the sessions (per session in brackets)",
             f"{'estimator':<28} {'pos all mm':>22} {'pos in vision mm':>22} {'pos after 10 s mm':>22} "
             f"{'ori deg':>22}"]

    def row(label, get):
        keys = ("all", "vis", "settled", "ori")
        vals = {k: [get(s, k) for s in sessions.values()] for k in keys}
        cells = []
        for k in keys:
            v = vals[k]
            if all(x is None for x in v):
                cells.append(f"{'-':>22}")
            else:
                cells.append(f"{_med(v):7.3f} ({'/'.join(f'{x:.3f}' for x in v)})".rjust(22))
        lines.append(f"{label:<28} " + " ".join(cells))

    for n in names:
        row(f"cascade {n}" if n != "filter" else "filter (default, no cells)",
            lambda s, k, n=n: s["estimators"][n].get(k))
    for b in ("kalman", "cv", "hold"):
        row({"kalman": "Kalman reference", "cv": "constant velocity", "hold": "hold newest fix"}[b],
            lambda s, k, b=b: s["baselines"][b].get(k))
    med = {n: {k: _med([s["estimators"][n][k] for s in sessions.values()]) for k in ("all", "ori")} for n in names}
    lines.append("targets (medians over the unseen sessions; position overall mm / orientation deg):")
    for v in VARIANTS:
        n = f"5min {v}"
        if n in med:
            lines.append(f"  train all on 5 min ({v}) beats the shipped cells: position {med[n]['all']:.3f} vs "
                         f"{med['shipped']['all']:.3f} ({'yes' if med[n]['all'] < med['shipped']['all'] else 'NO'}), "
                         f"orientation {med[n]['ori']:.3f} vs {med['shipped']['ori']:.3f} "
                         f"({'yes' if med[n]['ori'] < med['shipped']['ori'] else 'NO'})")
    mins = sorted({float(n.split("min")[0]) for n in med if "min " in n})
    for big in mins:
        for small in mins:
            ft, sc = f"{small:g}min fine-tuned", f"{big:g}min scratch"
            if small <= big / 2 and ft in med and sc in med:
                lines.append(f"  fine-tuned on {small:g} min reaches scratch on {big:g} min: position "
                             f"{med[ft]['all']:.3f} vs {med[sc]['all']:.3f} "
                             f"({'yes' if med[ft]['all'] <= med[sc]['all'] else 'NO'}), orientation "
                             f"{med[ft]['ori']:.3f} vs {med[sc]['ori']:.3f} "
                             f"({'yes' if med[ft]['ori'] <= med[sc]['ori'] else 'NO'})")
    if result.get("train_seconds"):
        lines.append("train all wall time, s (nice 15, shared machine): "
                     + ", ".join(f"{n} {t:.0f}" for n, t in result["train_seconds"].items()))
    recs = result.get("recordings", {})
    if recs:
        def share(r, key, stream):
            return 100 * r["status"].get("overload", {}).get(key, 0) / r["sent"][stream]

        lines.append("the live daemon's overload while recording (share of IMU samples merged / DMP fixes dropped): "
                     + ", ".join(f"{seed} {share(r, 'merged_imu', 'imu'):.1f}/{share(r, 'dropped_dmp', 'dmp'):.1f} %"
                                 for seed, r in recs.items()))
    lines += seed_lines(over_seeds(result))
    checks = {seed: s["live_replay_identical"] for seed, s in sessions.items()}
    lines.append(f"replay of the live recordings with the shipped cells equals the poses the daemon published: "
                 f"{checks}")
    return lines


def plot(result: dict, png: Path) -> None:
    """The learning curve: position and orientation MAE against minutes recorded, scratch / fine-tuned / shipped."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sessions = result["sessions"].values()
    med = {n: {k: _med([s["estimators"][n][k] for s in sessions]) for k in ("all", "ori")}
           for n in next(iter(sessions))["estimators"]}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, k, unit in ((axes[0], "all", "position MAE, mm"), (axes[1], "ori", "orientation MAE, deg")):
        for variant, style in (("scratch", "o-"), ("fine-tuned", "s-")):
            pts = sorted((float(n.split("min")[0]), v[k]) for n, v in med.items() if n.endswith(f"min {variant}"))
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], style, label=f"train all, {variant}")
        for n, ls, lab in (("shipped", "--", "shipped cells (general motion)"),
                           ("filter", ":", "filter (default engine, no cells)")):
            if n in med:
                ax.axhline(med[n][k], ls=ls, color="gray" if n == "shipped" else "k", label=lab)
        if k == "all":
            for b, ls, col, lab in (("cv", "-.", "tab:red", "constant velocity"),
                                    ("hold", (0, (1, 3)), "tab:green", "hold newest fix")):
                ax.axhline(_med([s["baselines"][b][k] for s in sessions]), ls=ls, color=col, label=lab)
        ax.set_xlabel(f"minutes of {FAMILY} recorded (fusiond run --record)")
        ax.set_ylabel(unit)
        ax.set_xscale("log")
        xs = sorted({float(n.split("min")[0]) for n in med if "min " in n})
        if xs:
            ax.set_xticks(xs)
            ax.set_xticklabels([f"{x:g}" for x in xs])
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Cascade cells trained on a never-trained family ({FAMILY}): median over "
                 f"{len(result['sessions'])} unseen sessions, through the daemon's core", fontsize=10)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[1, 2.5, 5, 10],
                    help="cumulative training minutes (of 1, 2.5, 5, 10)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--train-seeds", type=int, nargs="+", default=[0], metavar="N",
                    help="training seeds (train all --seed) of every point and variant; 0 keeps the model "
                    "directories' plain names, another seed S adds -seedS (default 0)")
    ap.add_argument("--work", required=True, help="directory for the recordings, models, logs and caches")
    ap.add_argument("--shipped", default=str(ROOT / "models"), help="the shipped models (default models/)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--png", default=None)
    ap.add_argument("--record-only", action="store_true", help="phase 1 only")
    ap.add_argument("--report-only", action="store_true", help="score what is trained, train nothing")
    args = ap.parse_args(argv)

    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    shipped = Path(args.shipped).resolve()
    paths = ensure_recordings(work, shipped)
    if args.record_only:
        return 0
    model_dirs = {"shipped": shipped}
    points = [(m, v, s) for m in args.minutes for v in args.variants for s in args.train_seeds]
    for i, (m, v, s) in enumerate(points):
        out = model_dir(work, m, v, s)
        if args.report_only:
            if (out / "comparison.json").exists():
                model_dirs[model_name(m, v, s)] = out
            continue
        log(f"[{i + 1}/{len(points)}] {m:g} min {v}" + (f", training seed {s}" if len(args.train_seeds) > 1 or s else ""))
        model_dirs[model_name(m, v, s)] = ensure_model(work, paths, m, v, shipped, s)
    result = {"family": FAMILY, "train_sessions": TRAIN_SESSIONS, "unseen_sessions": UNSEEN_SESSIONS,
              "recordings": json.loads((work / "recordings.json").read_text()), "sessions": {},
              "train_seconds": {n: float((d / "train_seconds.txt").read_text()) for n, d in model_dirs.items()
                                if (d / "train_seconds.txt").exists()}}
    for seed, _ in UNSEEN_SESSIONS:
        log(f"score: live-{seed}.mcap, {len(model_dirs)} model dir(s) + filter + baselines")
        result["sessions"][str(seed)] = score_session(work, paths[seed], model_dirs)
    ov = over_seeds(result)
    if ov:
        result["over_training_seeds"] = ov
    for line in report(result):
        print(line)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2, default=str) + "\n")
    if args.png:
        plot(result, Path(args.png))
        log(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
