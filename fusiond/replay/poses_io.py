"""Pose files: the poses of a replay as columns, as CSV (bit-exact floats) or as MCAP pose datagrams."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from fusiond.protocol.codec import encode
from fusiond.protocol.limits import UINT32_MAX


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


CSV_HEADER = ("dev", "imu_seq", "ts_us", "arrival_us", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz",
              "yaw_deg", "pitch_deg", "roll_deg", "m")


def check_out_path(path: str | Path) -> Path:
    """``path`` if it names a ``.csv`` or ``.mcap`` file in an existing directory, else ``ValueError``."""
    path = Path(path)
    if path.suffix not in (".csv", ".mcap"):
        raise ValueError(f"--out {path}: use a .csv or .mcap file name")
    if not path.parent.is_dir():
        raise ValueError(f"--out {path}: directory {path.parent} does not exist")
    return path


def write_poses(path: str | Path, poses, metadata: dict | None = None) -> None:
    """Write poses as CSV (``.csv``, columns :data:`CSV_HEADER`) or as MCAP ``pose`` datagrams (``.mcap``).

    CSV floats are written with ``repr`` precision (they read back bit-exact).
    In MCAP, each pose is a protocol ``pose`` datagram (``seq`` counted per
    stylus, ``lat`` 0: a replay has no send time) logged at its IMU arrival.
    """
    path = check_out_path(path)
    if path.suffix == ".csv":
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(CSV_HEADER)
            for p in poses:
                w.writerow([p.dev, p.imu_seq, p.ts_us, p.arrival_us, *map(repr, p.p), *map(repr, p.q),
                            *map(repr, p.ypr), p.m])
        return
    from fusiond.core.poses import pose_message
    from fusiond.recording import RecordingWriter

    seqs: dict[int, int] = {}
    meta = {"producer": "fusiond replay", **(metadata or {})}
    with RecordingWriter(path, metadata=meta) as rw:
        for p in poses:
            seq = seqs.get(p.dev, 0)
            seqs[p.dev] = (seq + 1) & UINT32_MAX
            msg = pose_message(p, seq, 0)
            rw.write("pose", encode(msg), p.arrival_us, p.ts_us)


def read_poses_csv(path: str | Path) -> dict:
    """Columns of a CSV written by :func:`write_poses` (same keys as :func:`poses_to_arrays`)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or tuple(rows[0]) != CSV_HEADER:
        raise ValueError(f"{path}: not a fusiond replay CSV (header {rows[0] if rows else None})")
    body = rows[1:]

    def col(i, dtype):
        return np.array([r[i] for r in body], dtype=dtype)

    return {
        "dev": col(0, np.int64), "imu_seq": col(1, np.int64), "ts": col(2, np.int64), "arrival": col(3, np.int64),
        "p": np.array([r[4:7] for r in body], dtype=float).reshape(-1, 3),
        "q": np.array([r[7:11] for r in body], dtype=float).reshape(-1, 4),
        "ypr": np.array([r[11:14] for r in body], dtype=float).reshape(-1, 3),
        "m": col(14, np.int64),
    }
