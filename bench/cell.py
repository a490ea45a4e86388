"""Per-tick cost of the runtime cells (ONNX Runtime): orientation + position, 1 stylus and 4 batched.

One "tick" is what the tracker does per IMU sample and stylus: two feature
rows, rolling the windows, one orientation cell call and one position cell
call (and rolling the position increment into the aux window).  Batched: the
same for 4 styluses with one ORT call per model ([4, m, F] inputs).

Usage::

    .venv/bin/python bench/cell.py                 # random-weight models of the default shape
    .venv/bin/python bench/cell.py --models models # the shipped models
    .venv/bin/python bench/cell.py --hidden 64     # another shape

Prints median and p99 per tick over several runs and whether the targets are
met (one stylus < 60 us median, four batched < 120 us median).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusiond.core.cells import RollingWindow, load_cells  # noqa: E402

TARGET_1_US = 60.0
TARGET_4_US = 120.0


def _export_random(d: Path, hidden: int, m: int, n_pos: int, k: int) -> None:
    import torch

    from fusiond.learn.checkpoint import Checkpoint
    from fusiond.learn.config import TrainConfig, default_model_config
    from fusiond.learn.export import export_checkpoint
    from fusiond.learn.models import build_model

    torch.manual_seed(0)
    for name, cfg in (
        ("orientation", default_model_config("orientation", 2, hidden=hidden, m=m)),
        ("position", default_model_config("position", n_pos, "uniform_velocity", hidden=hidden, m=m, k=k)),
    ):
        model = build_model(cfg)
        export_checkpoint(Checkpoint(name=name, model=cfg, train=TrainConfig(), state_dict=model.state_dict()),
                          d / f"{name}.onnx")


def bench(cells, styluses: int, ticks: int, runs: int) -> np.ndarray:
    """Per-tick wall times (us) of ``runs * ticks`` ticks for ``styluses`` batched styluses."""
    ori, pos = cells.orientation, cells.position
    rng = np.random.default_rng(0)
    b = styluses
    wo = [RollingWindow(ori.m, ori.n_features) for _ in range(b)]
    wp = [RollingWindow(pos.m, pos.n_features) for _ in range(b)]
    aux = [RollingWindow(pos.m, 3) for _ in range(b)]
    xo = np.zeros((b, ori.m, ori.n_features), np.float32)
    xp = np.zeros((b, pos.m, pos.n_features), np.float32)
    xa = np.zeros((b, pos.m, 3), np.float32)
    a = rng.normal(size=(ticks, 3)) + [0, 0, 9.8]
    g = rng.normal(size=(ticks, 3)) * 0.3
    q = (1.0, 0.0, 0.0, 0.0)
    rows_o = np.zeros((b, ori.n_features), np.float32)
    rows_p = np.zeros((b, pos.n_features), np.float32)
    out = np.empty(runs * ticks)
    clock = time.perf_counter_ns
    for r in range(runs):
        for t in range(ticks):
            t0 = clock()
            at, gt = a[t], g[t]
            for s in range(b):
                ori.features(at, gt, q, rows_o[s])
                pos.features(at, gt, q, rows_p[s])
                wo[s].push(rows_o[s])
                wp[s].push(rows_p[s])
                xo[s] = wo[s].array
                xp[s] = wp[s].array
                xa[s] = aux[s].array
            dq = ori.predict(xo)
            dp = pos.predict(xp, xa)
            for s in range(b):
                aux[s].push(dp[s])
            out[r * ticks + t] = (clock() - t0) / 1000.0
            del dq
    return out


def ready_time(model_dir: str | None, runs: int = 3) -> tuple[list[float], list[float]]:
    """Seconds from spawning ``fusiond run`` to its ``READY=1`` (sd_notify), and ``load_cells`` alone in-process.

    The daemon gets a private ``NOTIFY_SOCKET`` (a Unix datagram socket here)
    and loopback ports; it is stopped with SIGTERM after READY.
    """
    import os
    import signal
    import socket
    import subprocess

    root = Path(__file__).resolve().parents[1]
    spawn = []
    for i in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            nsock = os.path.join(tmp, "notify.sock")
            srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            srv.bind(nsock)
            srv.settimeout(15.0)
            ports = []
            for _ in range(2):
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    s.bind(("127.0.0.1", 0))
                    ports.append(s.getsockname()[1])
            cmd = [sys.executable, "-m", "fusiond", "run", "--ingest", f"127.0.0.1:{ports[0]}", "--publish",
                   f"127.0.0.1:{ports[1]}", "--status-socket", os.path.join(tmp, "status.sock"), "--log-level",
                   "warning"] + (["--model", model_dir] if model_dir else [])
            t0 = time.perf_counter()
            proc = subprocess.Popen(cmd, cwd=root, env=dict(os.environ, NOTIFY_SOCKET=nsock))
            try:
                while True:
                    msg = srv.recv(4096).decode()
                    if "READY=1" in msg:
                        spawn.append(time.perf_counter() - t0)
                        break
            finally:
                proc.send_signal(signal.SIGTERM)
                proc.wait(timeout=10)
                srv.close()
    load = []
    for _ in range(runs):
        t0 = time.perf_counter()
        load_cells(model_dir)
        load.append(time.perf_counter() - t0)
    return spawn, load


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", help="model directory (default: random-weight models of the default shape)")
    ap.add_argument("--hidden", type=int, default=32)
    ap.add_argument("--m", type=int, default=10)
    ap.add_argument("--n-pos", type=int, default=10)
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--ready", action="store_true",
                    help="also time `fusiond run` from spawn to READY=1 with these models (default: shipped)")
    args = ap.parse_args()
    if args.ready:
        spawn, load = ready_time(args.models)
        print(f"daemon spawn -> READY=1: median {np.median(spawn):.3f} s (runs {', '.join(f'{x:.3f}' for x in spawn)}); "
              f"load_cells alone: median {1e3 * np.median(load):.1f} ms; target < 1 s: "
              f"{'met' if np.median(spawn) < 1.0 else 'NOT met'}")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(args.models) if args.models else Path(tmp)
        if not args.models:
            _export_random(d, args.hidden, args.m, args.n_pos, args.k)
        cells = load_cells(d)
        o, p = cells.orientation, cells.position
        print(f"orientation: {o.name} m={o.m} F={o.n_features} ({o.layout}); "
              f"position: {p.name} m={p.m} n={p.n} k={p.k} F={p.n_features} ({p.layout})")
        ok = True
        for styl, target in ((1, TARGET_1_US), (4, TARGET_4_US)):
            bench(cells, styl, 200, 1)  # warm-up
            t = bench(cells, styl, args.ticks, args.runs)
            per_run = np.median(t.reshape(args.runs, args.ticks), axis=1)
            med, p99 = float(np.median(t)), float(np.percentile(t, 99))
            met = med < target
            ok &= met
            print(f"{styl} stylus(es): median {med:.1f} us, p99 {p99:.1f} us per tick "
                  f"(run medians {', '.join(f'{x:.1f}' for x in per_run)}); target < {target:.0f} us: "
                  f"{'met' if met else 'NOT met'}")
        for b in (1, 4):  # the cells alone, without features and windows
            xo = np.zeros((b, o.m, o.n_features), np.float32)
            xp = np.zeros((b, p.m, p.n_features), np.float32)
            xa = np.zeros((b, p.m, 3), np.float32)
            ts = []
            for _ in range(args.ticks):
                t0 = time.perf_counter_ns()
                o.predict(xo)
                t1 = time.perf_counter_ns()
                p.predict(xp, xa)
                t2 = time.perf_counter_ns()
                ts.append(((t1 - t0) / 1e3, (t2 - t1) / 1e3))
            ts = np.array(ts)
            print(f"  cells alone, batch {b}: orientation median {np.median(ts[:, 0]):.1f} us, "
                  f"position median {np.median(ts[:, 1]):.1f} us")
    print("targets met" if ok else "targets NOT met")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
