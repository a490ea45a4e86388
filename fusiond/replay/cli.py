"""``fusiond replay``'s command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from fusiond.replay.driver import PROGRESS_MIN_MESSAGES, replay
from fusiond.replay.metadata import (PRE_KEY_VALUES, ReplayError, default_model_dir, limits_from_metadata, message_count,
                                     missing_config_keys)
from fusiond.replay.poses_io import check_out_path, poses_to_arrays, write_poses
from fusiond.replay.scoring import (METRIC_NOTE, _fmt_conditions, accuracy_against_truth, compare_with_recorded,
                                    session_conditions)


# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``fusiond replay``."""
    parser.add_argument("recording", help="MCAP recording (fusiond run --record, or fusiond simulate --out)")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=None, metavar="X", help="pace at X times real time")
    pace.add_argument("--fast", action="store_true", help="as fast as possible (the default)")
    parser.add_argument("--out", metavar="FILE", help="write the poses to a .csv or .mcap file")
    parser.add_argument("--foxglove", action="store_true",
                        help="with --out X.mcap: write the fused track with Foxglove's schemas (opens in Foxglove) "
                             "instead of pose datagrams")
    parser.add_argument("--model", default=None, metavar="DIR",
                        help="directory of the ONNX cells (default: the shipped models/)")
    bar = parser.add_mutually_exclusive_group()
    bar.add_argument("--progress", dest="progress", action="store_true", default=None,
                     help="show a progress bar (default: on a terminal, for files of "
                          f"{PROGRESS_MIN_MESSAGES:,}+ messages)")
    bar.add_argument("--no-progress", dest="progress", action="store_false", help="never show a progress bar")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _fmt_acc(name: str, e: dict) -> str:
    if not e or not e.get("n"):
        return f"  {name:<16} (no samples)"
    ypr = e["ori_mae_ypr_deg"]
    both = f", {e['ori_mae_both_deg']:.4f} with the mounting fitted out too" if "ori_mae_both_deg" in e else ""
    return (f"  {name:<16} position MAE {e['pos_mae_mm']:.3f} mm (p99 |e| {e['pos_p99_mm']:.3f} mm)   "
            f"orientation MAE {e['ori_mae_deg']:.4f} deg (yaw/pitch/roll {ypr[0]:.4f}/{ypr[1]:.4f}/{ypr[2]:.4f}"
            f"{both})")


def _err(text: str) -> int:
    print(f"fusiond replay: {text}", file=sys.stderr)
    return 2


def main(args: argparse.Namespace) -> int:
    """Run ``fusiond replay``; returns the exit status (0 ok, 2 bad input or no model).

    A truncated recording is replayed up to its cut, after one line on stderr that says how
    much was recovered; one with no sensor datagram at all is refused.
    """
    from fusiond.recording_cli import open_recording, truncation_as_lines

    if args.speed is not None and not args.speed > 0:
        return _err(f"--speed must be > 0 (times real time), got {args.speed:g}")
    try:
        out = check_out_path(args.out) if args.out else None
    except ValueError as exc:
        return _err(str(exc))
    if getattr(args, "foxglove", False) and (out is None or out.suffix != ".mcap"):
        return _err("--foxglove needs --out FILE.mcap")
    info = open_recording(args.recording, "replay")
    if info is None:
        from fusiond.recording import EXIT_BAD_RECORDING

        return EXIT_BAD_RECORDING
    with truncation_as_lines("replay", {info.path}):
        return _main(args, Path(info.path), out)


def rec_meta(path: Path) -> dict:
    """The recording's metadata (for its decode limits)."""
    from fusiond.recording import read_metadata

    return read_metadata(path)


def _main(args: argparse.Namespace, path: Path, out: Path | None) -> int:
    from fusiond.core.cells import ModelNotFoundError, load_cells
    from fusiond.recording import load_recording

    progress = args.progress
    if progress is None:
        n = message_count(path)
        progress = sys.stderr.isatty() and n is not None and n >= PROGRESS_MIN_MESSAGES
    model_dir = Path(args.model) if args.model else default_model_dir()
    try:
        cells = load_cells(model_dir)
    except ModelNotFoundError as exc:
        return _err(str(exc))
    except (OSError, ValueError) as exc:  # a sidecar that is not ours, an unreadable ONNX file
        return _err(f"cannot load the model in {model_dir}: {exc}")
    try:
        res = replay(path, cells=cells, speed=args.speed, progress=progress)
    except ReplayError as exc:
        return _err(str(exc))
    if res.datagrams == 0:
        return _err(f"{path}: no sensor datagram (imu, dmp or pos) in it: nothing to replay")
    if out is not None and getattr(args, "foxglove", False):
        from fusiond.foxglove_convert import write_foxglove_poses

        write_foxglove_poses(out, res.poses, limits_from_metadata(rec_meta(path)))
    elif out is not None:
        write_poses(out, res.poses, {"recording": str(path)})
    rec = load_recording(path)
    acc = accuracy_against_truth(path, res.poses, rec)
    same = compare_with_recorded(rec, res.poses)
    cond = session_conditions(rec) if acc else {}
    missing = missing_config_keys(rec.metadata)
    if missing:
        from fusiond.core.fusion import FusionConfig

        used = ", ".join(f"{k}={PRE_KEY_VALUES.get(k, FusionConfig.__dataclass_fields__[k].default)!r}"
                         for k in missing)
        print(f"fusiond replay: {path} was recorded by an older fusiond without the fusion keys {used} "
              "(the values replay uses), so the poses may differ from the recorded ones", file=sys.stderr)
    summary = {
        "recording": str(path),
        "datagrams": res.datagrams,
        "poses": len(res.poses),
        "poses_per_stylus": {str(d): int(n) for d, n in
                             zip(*np.unique(poses_to_arrays(res.poses)["dev"], return_counts=True))},
        "rejected": {k: v for k, v in res.rejected.items() if v},
        "wall_s": round(res.wall_s, 3),
        "poses_per_s": round(res.poses_per_s, 1),
        "session_s": round(res.span_us / 1e6, 3),
        "speed": args.speed,
        "accuracy": acc,
        "conditions": {str(d): c for d, c in cond.items()},
        "metric": METRIC_NOTE if acc else None,
        "recorded_poses": same,
        "config_keys_not_recorded": missing,
        "out": None if out is None else str(out),
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    pace = f"paced at {args.speed:g}x" if args.speed else "as fast as possible"
    print(f"{path}: {res.datagrams} sensor datagrams ({summary['session_s']:.1f} s) -> {len(res.poses)} poses "
          f"in {res.wall_s:.2f} s, {pace} ({res.poses_per_s:,.0f} poses/s)")
    if summary["rejected"]:
        print("  rejected: " + ", ".join(f"{k} {v}" for k, v in summary["rejected"].items()))
    for dev, entry in acc.items():
        print(f" stylus {dev} against the truth channel:")
        if dev in cond:
            print(_fmt_conditions(cond[dev]))
        print(_fmt_acc("fused", entry["fused"]))
        if "hold_newest_fix" in entry:
            print(_fmt_acc("hold newest fix", entry["hold_newest_fix"]))
    if acc:
        print(f"  ({METRIC_NOTE})")
    for dev, s in same.items():
        verdict = "identical to" if s["identical"] else "DIFFERENT from"
        print(f" stylus {dev}: {s['replayed']} replayed poses {verdict} the {s['recorded']} recorded ones")
    if out is not None:
        print(f"  poses written to {out}")
    return 0
