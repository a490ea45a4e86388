"""``fusiond replay``: the fusion core over a recording, deterministically.

The live daemon hands every datagram to :meth:`fusiond.core.fusion.Fusion.ingest`
with the arrival time it read once for that datagram, and ``--record`` stores
exactly those bytes with that time as MCAP ``log_time``.  Replay feeds the
same bytes, in the same order, with the same times, to a fresh ``Fusion``
built from the same models and configuration, so it yields exactly the poses
the live run published: same values, same order.  Nothing in the core reads a
clock, which is what makes this hold.

Usage::

    fusiond replay session.mcap --fast --out poses.csv
    fusiond replay session.mcap --speed 2          # paced at twice real time

With a ``truth`` channel (simulated sessions), ``--fast`` prints the accuracy
against the truth, and that of holding the newest fix, for comparison.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusiond import protocol
from fusiond.protocol import ProtocolError

SENSOR_STREAMS = ("imu", "dmp", "pos")


@dataclass
class ReplayResult:
    """What a replay produced.

    ``poses`` are :class:`fusiond.core.fusion.PoseEstimate` in output order;
    ``rejected`` counts malformed datagrams by reason; ``datagrams`` counts
    sensor datagrams read; ``wall_s`` the processing time.
    """

    poses: list = field(default_factory=list)
    rejected: dict = field(default_factory=dict)
    datagrams: int = 0
    wall_s: float = 0.0
    status: dict = field(default_factory=dict)


def fusion_config_from_metadata(metadata: dict):
    """The FusionConfig a live run recorded (metadata ``fusion_config`` as JSON), else the default."""
    from fusiond.core.fusion import FusionConfig

    raw = metadata.get("fusion_config") if metadata else None
    if not raw:
        return FusionConfig()
    values = json.loads(raw)
    known = {f for f in FusionConfig.__dataclass_fields__}
    return FusionConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items() if k in known})


def replay(path: str | Path, model_dir: str | Path | None = None, fusion_config=None, speed: float | None = None,
           limits: protocol.Limits = protocol.DEFAULT_LIMITS, on_pose=None) -> ReplayResult:
    """Run the fusion core over the sensor datagrams of a recording.

    Parameters
    ----------
    path : path of an MCAP recording (``fusiond run --record`` or ``fusiond simulate --out``)
    model_dir : directory of the ONNX cells (default: the shipped ``models/``)
    fusion_config : FusionConfig, default: the one recorded in the file's metadata, else the default
    speed : None for as fast as possible, else pace datagrams at ``speed`` x real time
    limits : physical ranges for decoding (the daemon's)
    on_pose : optional callable receiving each PoseEstimate as it is produced
    """
    from fusiond.core.cells import load_cells
    from fusiond.core.fusion import Fusion
    from fusiond.recording import read_datagrams, read_metadata

    if fusion_config is None:
        fusion_config = fusion_config_from_metadata(read_metadata(path))
    fusion = Fusion(fusion_config, load_cells(model_dir))
    result = ReplayResult(rejected={r: 0 for r in protocol.REASONS})
    t_start = time.perf_counter()
    first_log = None
    for d in read_datagrams(path):
        if d.stream not in SENSOR_STREAMS:
            continue
        result.datagrams += 1
        if speed:
            if first_log is None:
                first_log = d.log_time_us
            due = (d.log_time_us - first_log) / 1e6 / speed
            lag = due - (time.perf_counter() - t_start)
            if lag > 0:
                time.sleep(lag)
        try:
            msg = protocol.decode(d.data, limits)
        except ProtocolError as exc:
            result.rejected[exc.reason] += 1
            continue
        if type(msg) not in (protocol.Imu, protocol.Dmp, protocol.Pos):
            result.rejected.setdefault("not_a_sensor_message", 0)
            result.rejected["not_a_sensor_message"] += 1
            continue
        for pose in fusion.ingest(msg, d.log_time_us):
            result.poses.append(pose)
            if on_pose is not None:
                on_pose(pose)
    result.wall_s = time.perf_counter() - t_start
    last = result.poses[-1].ts_us if result.poses else 0
    result.status = fusion.status(last)
    return result


def poses_to_arrays(poses) -> dict:
    """Columns of a pose list: dev, imu_seq, ts, arrival (int64), p (K,3), q (K,4), ypr (K,3), m."""
    return {
        "dev": np.array([p.dev for p in poses], dtype=np.int64),
        "imu_seq": np.array([p.imu_seq for p in poses], dtype=np.int64),
        "ts": np.array([p.ts_us for p in poses], dtype=np.int64),
        "arrival": np.array([p.arrival_us for p in poses], dtype=np.int64),
        "p": np.array([p.p for p in poses], dtype=float).reshape(-1, 3),
        "q": np.array([p.q for p in poses], dtype=float).reshape(-1, 4),
        "ypr": np.array([p.ypr for p in poses], dtype=float).reshape(-1, 3),
        "m": np.array([p.m for p in poses], dtype=np.int64),
    }


def accuracy_against_truth(path: str | Path, poses) -> dict:
    """Per stylus: the fused poses and the hold-newest-fix baseline scored against the truth channel.

    Returns ``{}`` when the recording has no truth.  The baseline holds, at
    each pose's IMU arrival, the newest stereo position and DMP orientation
    that had arrived by then.
    """
    from fusiond.metrics import hold_newest, pose_errors
    from fusiond.recording import load_recording

    rec = load_recording(path)
    if not rec.truth:
        return {}
    cols = poses_to_arrays(poses)
    out = {}
    for dev, truth in rec.truth.items():
        sel = cols["dev"] == dev
        if not sel.any():
            continue
        ts, p, q, arr = cols["ts"][sel], cols["p"][sel], cols["q"][sel], cols["arrival"][sel]
        fused = pose_errors(ts, p, q, truth["ts"], truth["p"], truth["q"])
        entry = {"fused": fused}
        if dev in rec.pos and dev in rec.dmp:
            hp, vp = hold_newest(arr, rec.pos[dev]["arrival"], rec.pos[dev]["p"])
            hq, vq = hold_newest(arr, rec.dmp[dev]["arrival"], rec.dmp[dev]["q"])
            ok = vp & vq
            if ok.any():
                entry["hold_newest_fix"] = pose_errors(ts[ok], hp[ok], hq[ok], truth["ts"], truth["p"], truth["q"])
        out[int(dev)] = entry
    return out


def write_poses(path: str | Path, poses) -> None:
    """Write poses as CSV (``.csv``) or as MCAP ``pose`` datagrams (``.mcap``)."""
    path = Path(path)
    if path.suffix == ".csv":
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["dev", "imu_seq", "ts_us", "arrival_us", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz",
                        "yaw_deg", "pitch_deg", "roll_deg", "m"])
            for p in poses:
                w.writerow([p.dev, p.imu_seq, p.ts_us, p.arrival_us, *(f"{v:.6f}" for v in p.p),
                            *(f"{v:.9f}" for v in p.q), *(f"{v:.6f}" for v in p.ypr), p.m])
    elif path.suffix == ".mcap":
        from fusiond.recording import RecordingWriter

        seqs: dict[int, int] = {}
        with RecordingWriter(path, metadata={"producer": "fusiond replay"}) as rw:
            for p in poses:
                seq = seqs.get(p.dev, 0)
                seqs[p.dev] = (seq + 1) & protocol.UINT32_MAX
                msg = protocol.Pose(p.dev, seq, p.ts_us, p.imu_seq, tuple(p.p), tuple(p.q), tuple(p.ypr), p.m, 0)
                rw.write("pose", protocol.encode(msg), p.arrival_us, p.ts_us)
    else:
        raise ValueError(f"--out {path}: use a .csv or .mcap file name")


# ----------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", help="MCAP recording (fusiond run --record, or fusiond simulate --out)")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=None, help="pace at X times real time")
    pace.add_argument("--fast", action="store_true", help="as fast as possible (the default) and score vs truth")
    parser.add_argument("--out", help="write the poses to a .csv or .mcap file")
    parser.add_argument("--model", default=None, help="directory of the ONNX cells (default: shipped models/)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _fmt_acc(name: str, e: dict) -> str:
    if not e or not e.get("n"):
        return f"  {name:<16} (no samples)"
    ypr = e["ori_mae_ypr_deg"]
    return (f"  {name:<16} position MAE {e['pos_mae_mm']:.3f} mm (p99 |e| {e['pos_p99_mm']:.3f} mm)   "
            f"orientation MAE {e['ori_mae_deg']:.4f} deg (yaw/pitch/roll {ypr[0]:.4f}/{ypr[1]:.4f}/{ypr[2]:.4f})")


def main(args: argparse.Namespace) -> int:
    from fusiond.core.cells import ModelNotFoundError

    path = Path(args.recording)
    if not path.exists():
        print(f"fusiond replay: {path}: no such file", file=sys.stderr)
        return 2
    try:
        res = replay(path, args.model, speed=args.speed)
    except ModelNotFoundError as exc:
        print(f"fusiond replay: {exc}", file=sys.stderr)
        return 2
    if args.out:
        write_poses(args.out, res.poses)
    acc = accuracy_against_truth(path, res.poses) if not args.speed else {}
    summary = {
        "recording": str(path),
        "datagrams": res.datagrams,
        "poses": len(res.poses),
        "rejected": {k: v for k, v in res.rejected.items() if v},
        "wall_s": round(res.wall_s, 3),
        "accuracy": acc,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{path}: {res.datagrams} sensor datagrams -> {len(res.poses)} poses in {res.wall_s:.2f} s")
    if summary["rejected"]:
        print("  rejected: " + ", ".join(f"{k} {v}" for k, v in summary["rejected"].items()))
    for dev, entry in acc.items():
        print(f" stylus {dev} against the truth channel:")
        print(_fmt_acc("fused", entry["fused"]))
        if "hold_newest_fix" in entry:
            print(_fmt_acc("hold newest fix", entry["hold_newest_fix"]))
    if args.out:
        print(f"  poses written to {args.out}")
    return 0
