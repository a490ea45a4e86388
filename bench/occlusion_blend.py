#!/usr/bin/env python3
"""Position MAE with and without the filter's hold blend in occlusions, beside holding the newest fix.

Simulates 60 s sessions (``fusiond simulate --out``: lab timing, stereo 35 ms late, 3
occlusions a minute) and replays each through the core twice: the default
``FusionConfig`` (blend on) and ``hold_blend_after_s = 0`` (off); prints the fused
position MAE of both and of holding the newest fix (``fusiond.replay.accuracy_against_truth``).
The table in docs/LEARNING.md ("Holding the fix against the drift") comes from it.

Usage::

    .venv/bin/python bench/occlusion_blend.py                       # general motion, seeds 0-7
    .venv/bin/python bench/occlusion_blend.py --family tilt --seeds 10 11 12 13
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusiond.core.fusion import FusionConfig  # noqa: E402
from fusiond.replay import accuracy_against_truth, replay  # noqa: E402


def mae(path: Path, config: FusionConfig) -> tuple[float, float]:
    """(fused, hold newest fix) position MAE over the session, mm."""
    poses: list = []
    replay(path, fusion_config=config, on_pose=poses.append)
    entry = next(iter(accuracy_against_truth(path, poses).values()))
    return entry["fused"]["pos_mae_mm"], entry["hold_newest_fix"]["pos_mae_mm"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    ap.add_argument("--family", default=None, help="motion family (default: fusiond simulate's)")
    ap.add_argument("--duration", type=float, default=60.0, help="session length, s")
    args = ap.parse_args(argv)
    off = dataclasses.replace(FusionConfig(), hold_blend_after_s=0.0)
    print(f"{'seed':>5} {'blend off':>10} {'blend on':>10} {'hold':>8}   (position MAE, mm)")
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            path = Path(tmp) / f"s{seed}.mcap"
            cmd = [sys.executable, "-m", "fusiond", "simulate", "--out", str(path), "--seed", str(seed),
                   "--duration", str(args.duration)] + (["--family", args.family] if args.family else [])
            subprocess.run(cmd, check=True, capture_output=True)
            f_off, hold = mae(path, off)
            f_on, _ = mae(path, FusionConfig())
            print(f"{seed:5d} {f_off:10.3f} {f_on:10.3f} {hold:8.3f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
