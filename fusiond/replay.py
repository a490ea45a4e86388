"""``fusiond replay``: the fusion core over a recording, deterministically.

The live daemon hands every datagram to the core (:class:`fusiond.core.fusion.Fusion`)
with the arrival time it read once for that datagram, and ``--record`` stores
exactly those bytes with that time as MCAP ``log_time`` (rejected datagrams
too).  Replay feeds the same bytes, in the same order, with the same times, to
a fresh ``Fusion`` built from the same models, the recorded fusion
configuration and the recorded decode limits, so it yields exactly the poses
the live run published: same values, same order per stylus.  Nothing in the
core reads a clock, which is what makes this hold.  (The daemon may batch
datagrams of several styluses into one core call; per stylus the result is
the same, only the interleaving of styluses in the output can differ.)

Usage::

    fusiond replay session.mcap --fast --out poses.csv
    fusiond replay session.mcap --speed 10         # paced at ten times real time
    fusiond replay live.mcap --out poses.mcap --json

With a ``truth`` channel (``fusiond simulate --out``), the accuracy of the fused
poses against the truth is printed per stylus, next to that of holding the
newest stereo / DMP fix; with a ``pose`` channel (``fusiond run --record``), it
says whether the replay reproduced the recorded poses.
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
from fusiond.recording import SENSOR_STREAMS

PROGRESS_MIN_MESSAGES = 20_000  # auto progress bar from this many messages (~30 s of one stylus with truth)
_PROGRESS_EVERY = 512  # datagrams between progress-bar updates (tqdm costs ~1 us a call)


class ReplayError(RuntimeError):
    """A recording that cannot be replayed (missing, not MCAP, bad metadata); the message says why."""


@dataclass
class ReplayResult:
    """What a replay produced.

    Attributes
    ----------
    poses : list of PoseEstimate
        In output order (per stylus in IMU order).
    rejected : dict of str to int
        Datagrams dropped before the core, by reason: every one of
        :data:`fusiond.protocol.REASONS` (0 when none), and ``wrong_port``
        for a valid message that is not a sensor message (the daemon's name).
    datagrams : int
        Sensor-topic datagrams read (valid or not).
    wall_s : float
        Processing time, s (including pacing sleeps).
    slept_s : float
        Time spent waiting for the pace (``speed``), s.
    span_us : int
        Arrival-time span of the sensor datagrams (last - first log time), us.
    status : dict
        ``Fusion.status`` at the last datagram's arrival.
    """

    poses: list = field(default_factory=list)
    rejected: dict = field(default_factory=dict)
    datagrams: int = 0
    wall_s: float = 0.0
    slept_s: float = 0.0
    span_us: int = 0
    status: dict = field(default_factory=dict)

    @property
    def poses_per_s(self) -> float:
        """Poses produced per second of processing time (0 when nothing was measured)."""
        return len(self.poses) / self.wall_s if self.wall_s > 0 else 0.0


# ----------------------------------------------------------------------------
# what the live run recorded


# FusionConfig keys added since recordings began, with the value that reproduces the behaviour
# before they existed; other missing keys take today's defaults.
PRE_KEY_VALUES = {"defer_fix_work": False, "estimator": "cascade"}


def missing_config_keys(metadata: dict) -> list[str]:
    """FusionConfig keys a live run's recorded ``fusion_config`` lacks (recorded by an older version).

    Replay fills them from :data:`PRE_KEY_VALUES`, else with today's defaults,
    so its poses can differ from the recorded ones; ``fusiond replay`` says so.  ``[]`` for a recording without a
    ``fusion_config`` (a simulated session) or with every key.
    """
    from fusiond.core.fusion import FusionConfig

    raw = metadata.get("fusion_config") if metadata else None
    if not raw:
        return []
    have = set(json.loads(raw))
    return sorted(k for k in FusionConfig.__dataclass_fields__ if k not in have)


def fusion_config_from_metadata(metadata: dict):
    """The FusionConfig a live run recorded (metadata ``fusion_config`` as JSON), else the default.

    Keys this version does not know are ignored (a newer recorder); a key with
    a bad value raises ``ValueError`` naming it (from ``FusionConfig``).
    """
    from fusiond.core.fusion import FusionConfig

    raw = metadata.get("fusion_config") if metadata else None
    if not raw:
        return FusionConfig()
    values = json.loads(raw)
    known = set(FusionConfig.__dataclass_fields__)
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items() if k in known}
    for k, v in PRE_KEY_VALUES.items():
        values.setdefault(k, v)  # recorded before the key existed: the behaviour of then
    return FusionConfig(**values)


def limits_from_metadata(metadata: dict) -> protocol.Limits:
    """The decode limits a live run recorded (metadata ``limits`` as JSON), else the defaults.

    The daemon rejects what is outside its limits; replaying with the same
    limits rejects the same datagrams.
    """
    raw = metadata.get("limits") if metadata else None
    if not raw:
        return protocol.DEFAULT_LIMITS
    values = json.loads(raw)
    known = set(protocol.Limits.__dataclass_fields__)
    return protocol.Limits(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items() if k in known})


def default_model_dir() -> Path:
    """The shipped ``models/`` directory (the daemon's default too: :func:`fusiond.core.cells.default_model_dir`)."""
    from fusiond.core.cells import default_model_dir as shipped

    return shipped()


def check_recording(path: str | Path) -> Path:
    """``path`` as a Path once it is known to be a readable MCAP recording; else :class:`ReplayError` saying why.

    The checks are :func:`fusiond.recording.inspect_recording`'s, shared by every command that reads a recording.
    """
    from fusiond.recording import RecordingError, inspect_recording

    try:
        inspect_recording(path)
    except RecordingError as exc:
        raise ReplayError(str(exc)) from None
    return Path(path)


def message_count(path: str | Path) -> int | None:
    """Messages in the recording from its summary (a few seeks), None when it has none (writer died)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # no summary section, or a cut file: the progress bar runs without a total
        return None
    if summary is None or summary.statistics is None:
        return None
    return int(summary.statistics.message_count)


# ----------------------------------------------------------------------------
# the replay


def replay_datagrams(datagrams, cells, fusion_config=None, limits: protocol.Limits = protocol.DEFAULT_LIMITS,
                     speed: float | None = None, on_pose=None, progress=None,
                     clock=None, sleep=None) -> ReplayResult:
    """Run a fresh fusion core over recorded datagrams, in the order given.

    Parameters
    ----------
    datagrams : iterable of RecordedDatagram
        ``stream``, ``log_time_us`` (arrival on the daemon clock, us) and
        ``data`` (the datagram bytes); topics other than imu/dmp/pos are skipped.
    cells : CellSet
        The runtime models (:func:`fusiond.core.cells.load_cells`).
    fusion_config : FusionConfig, optional
        Default ``FusionConfig()``.
    limits : Limits
        Physical ranges for decoding.
    speed : float, optional
        None: as fast as possible.  Else each datagram is handed over
        ``(log_time - first log_time) / speed`` after the start, i.e. at
        ``speed`` times real time.
    on_pose : callable, optional
        Receives each PoseEstimate as it is produced.
    progress : tqdm-like, optional
        ``update(n)`` is called with the number of messages read (all topics).
    clock, sleep : callables, optional
        Seconds clock and sleep for pacing and timing; default ``time.perf_counter``
        and ``time.sleep`` (looked up at call time, so tests can substitute them).

    Returns
    -------
    ReplayResult
    """
    from fusiond.core.driver import Driver
    from fusiond.core.fusion import Fusion, FusionConfig

    clock = time.perf_counter if clock is None else clock
    sleep = time.sleep if sleep is None else sleep
    fusion = Fusion(FusionConfig() if fusion_config is None else fusion_config, cells)
    driver = Driver(fusion, limits)  # the daemon's path: decode, classify and count, ingest, settle
    admit = driver.admit
    ingest = fusion.ingest
    settle = driver.settle
    poses: list = []
    n_sensor = 0
    n_read = 0
    slept = 0.0
    first_log = last_log = None
    t_start = clock()
    for d in datagrams:
        n_read += 1
        if progress is not None and n_read % _PROGRESS_EVERY == 0:
            progress.update(_PROGRESS_EVERY)
        if d.stream not in SENSOR_STREAMS:
            continue
        n_sensor += 1
        t_log = d.log_time_us
        if first_log is None:
            first_log = t_log
        last_log = t_log
        if speed:
            due = (t_log - first_log) / 1e6 / speed  # s after the start: t_due = (t_log - t_log0) / speed
            lag = due - (clock() - t_start)
            if lag > 0:
                sleep(lag)
                slept += lag
        msg = admit(d.data)
        if msg is None:
            continue
        out = ingest(msg, t_log)
        if out:
            poses.extend(out)
            if on_pose is not None:
                for pose in out:
                    on_pose(pose)
        settle()  # deferred fix work runs after the poses are out, as the daemon does after publishing
    if progress is not None:
        progress.update(n_read % _PROGRESS_EVERY)
    result = ReplayResult(poses=poses, rejected=driver.rejected, datagrams=n_sensor, wall_s=clock() - t_start,
                          slept_s=slept, span_us=0 if first_log is None else last_log - first_log)
    result.status = fusion.status(0 if last_log is None else last_log)
    return result


def replay(path: str | Path, model_dir: str | Path | None = None, fusion_config=None, speed: float | None = None,
           limits: protocol.Limits | None = None, on_pose=None, *, cells=None, progress: bool = False,
           clock=None, sleep=None) -> ReplayResult:
    """Run the fusion core over the sensor datagrams of a recording.

    Parameters
    ----------
    path : str or Path
        MCAP recording (``fusiond run --record`` or ``fusiond simulate --out``).
    model_dir : str or Path, optional
        Directory of the ONNX cells; default the shipped ``models/``.  Ignored
        when ``cells`` is given.
    fusion_config : FusionConfig, optional
        Default: the one recorded in the file's metadata, else ``FusionConfig()``.
    speed : float, optional
        None for as fast as possible, else pace the datagrams at ``speed`` x real time.
    limits : Limits, optional
        Decode ranges; default: the ones recorded in the metadata, else the defaults.
    on_pose : callable, optional
        Receives each PoseEstimate as it is produced.
    cells : CellSet, optional
        Already loaded models (saves loading them again for several replays).
    progress : bool
        Show a tqdm progress bar (messages read) on stderr.
    clock, sleep : callables
        See :func:`replay_datagrams`.

    Raises
    ------
    ReplayError
        The file is missing or not an MCAP recording.
    fusiond.core.cells.ModelNotFoundError
        No model in ``model_dir`` (the message says how to train one).
    """
    from fusiond.recording import RecordingError, read_datagrams, read_metadata

    path = check_recording(path)
    if speed is not None and not speed > 0:
        raise ValueError(f"speed must be > 0 (times real time), got {speed}")
    try:
        metadata = read_metadata(path)
    except RecordingError as exc:
        raise ReplayError(str(exc)) from None
    if fusion_config is None:
        try:
            fusion_config = fusion_config_from_metadata(metadata)
        except (ValueError, TypeError) as exc:
            raise ReplayError(f"{path}: recorded fusion_config cannot be used: {exc}") from None
    if limits is None:
        try:
            limits = limits_from_metadata(metadata)
        except (ValueError, TypeError) as exc:
            raise ReplayError(f"{path}: recorded limits cannot be used: {exc}") from None
    if cells is None:
        from fusiond.core.cells import load_cells

        cells = load_cells(default_model_dir() if model_dir is None else model_dir)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=message_count(path), unit="msg", unit_scale=True, desc="replay", file=sys.stderr,
                   mininterval=0.5)
    try:
        return replay_datagrams(read_datagrams(path), cells, fusion_config, limits, speed, on_pose, bar,
                                clock=clock, sleep=sleep)
    except RecordingError as exc:
        raise ReplayError(str(exc)) from None
    finally:
        if bar is not None:
            bar.close()


# ----------------------------------------------------------------------------
# results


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


def accuracy_against_truth(path: str | Path, poses, rec=None) -> dict:
    """Per stylus: the fused poses and the hold-newest-fix baseline scored against the truth channel.

    Parameters
    ----------
    path : str or Path
        The recording (read unless ``rec`` is given).
    poses : list of PoseEstimate
    rec : Recording, optional
        The recording already loaded (:func:`fusiond.recording.load_recording`).

    Returns
    -------
    dict
        ``{dev: {"fused": errors, "hold_newest_fix": errors}}`` with the
        errors of :func:`fusiond.metrics.pose_errors` (mm, deg); ``{}`` when
        the recording has no truth.  The baseline holds, at each pose's IMU
        arrival, the newest stereo position and DMP orientation that had
        arrived by then.
    """
    from fusiond.metrics import hold_newest, pose_errors

    if rec is None:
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
        entry = {"fused": pose_errors(ts, p, q, truth["ts"], truth["p"], truth["q"])}
        _add_two_sided(entry["fused"], ts, q, truth)
        if dev in rec.pos and dev in rec.dmp:
            hp, vp = hold_newest(arr, rec.pos[dev]["arrival"], rec.pos[dev]["p"])
            hq, vq = hold_newest(arr, rec.dmp[dev]["arrival"], rec.dmp[dev]["q"])
            ok = vp & vq
            if ok.any():
                entry["hold_newest_fix"] = pose_errors(ts[ok], hp[ok], hq[ok], truth["ts"], truth["p"], truth["q"])
                _add_two_sided(entry["hold_newest_fix"], ts[ok], hq[ok], truth)
        out[int(dev)] = entry
    return out


METRIC_NOTE = ("position MAE = mean |e| over x, y, z at each pose's instant (the README's metric); orientation MAE "
               "with one constant rotation (the DMP's heading) fitted out, and with its mounting fitted out too "
               "(the README's metric)")


def stereo_gaps(pos: dict) -> tuple[int, float]:
    """Runs of stereo frames without a fix (occlusions, marker out of view) and their total length.

    Parameters
    ----------
    pos : dict of str to ndarray
        One stylus's ``pos`` arrays of a :class:`fusiond.recording.Recording` (``ts`` us, ``p`` mm, NaN
        where the frame had no fix), in arrival order.

    Returns
    -------
    (int, float)
        Number of gaps and their summed length, s (from a gap's first fixless frame to the next fix's
        sample instant, on the camera's clock; a gap still open at the end runs to the last frame).
    """
    ts = np.asarray(pos.get("ts", []), dtype=np.int64)
    if len(ts) == 0:
        return 0, 0.0
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    miss = np.isnan(np.asarray(pos["p"], dtype=float)[order]).any(axis=1)
    n, total, start = 0, 0.0, None
    for t, m in zip(ts.tolist(), miss.tolist()):
        if m and start is None:
            start, n = t, n + 1
        elif not m and start is not None:
            total += (t - start) / 1e6
            start = None
    if start is not None:
        total += (int(ts[-1]) - start) / 1e6
    return n, total


def session_conditions(rec) -> dict:
    """Per stylus, the conditions a replay's figures hold for.

    Returns
    -------
    dict
        ``{dev: {...}}`` with ``stereo_gaps`` and ``stereo_gap_s`` (:func:`stereo_gaps`) for every
        recording and, for a simulated one (metadata ``sim_params``), ``seed``, ``family``,
        ``stereo_latency_ms`` and ``occlusions_per_min`` as that stylus drew them.
    """
    meta = rec.metadata or {}
    params: dict = {}
    try:
        params = {int(p["dev"]): p for p in json.loads(meta.get("sim_params", "[]"))}
    except (ValueError, TypeError, KeyError):
        params = {}
    out = {}
    for dev in rec.devs:
        n, gap_s = stereo_gaps(rec.pos.get(dev, {}))
        entry: dict = {"stereo_gaps": n, "stereo_gap_s": round(gap_s, 2)}
        p = params.get(dev)
        if p is not None:
            entry["seed"] = json.loads(meta["seed"]) if "seed" in meta else None
            entry["family"] = p.get("motion", {}).get("family")
            entry["stereo_latency_ms"] = round(float(p["stereo"]["latency_ms"]), 1)
            entry["occlusions_per_min"] = round(float(p["stereo"]["occlusions_per_min"]), 2)
        out[int(dev)] = entry
    return out


def _fmt_conditions(c: dict) -> str:
    parts = []
    if "seed" in c:
        parts.append(f"simulated seed {c['seed']}, {c['family']} motion, stereo {c['stereo_latency_ms']:g} ms late, "
                     f"occlusion rate {c['occlusions_per_min']:g}/min")
    n = c["stereo_gaps"]
    parts.append(f"{n} stereo gap{'' if n == 1 else 's'} ({c['stereo_gap_s']:.1f} s without a fix)")
    return "  conditions: " + "; ".join(parts)


def _add_two_sided(errors: dict, ts, q, truth) -> None:
    """Add ``ori_mae_both_deg``: orientation MAE with both constant rotations (heading, mounting) fitted out.

    The README's orientation metric (:func:`fusiond.metrics.orientation_error_deg` with ``align="both"``).
    """
    from fusiond.metrics import interpolate_reference, orientation_error_deg

    if not errors.get("n"):
        return
    _, rq, valid = interpolate_reference(truth["ts"], truth["p"], truth["q"], ts)
    if valid.sum() >= 10:
        errors["ori_mae_both_deg"] = float(orientation_error_deg(np.asarray(q)[valid], rq[valid], align="both").mean())


def compare_with_recorded(rec, poses) -> dict:
    """Per stylus, whether the replayed poses equal the ``pose`` channel a live run recorded.

    Returns
    -------
    dict
        ``{dev: {"recorded": K, "replayed": K', "identical": bool}}``; identical
        means the same ``imu_seq``, ``ts``, ``p``, ``q``, ``ypr`` and ``m``, in
        the same order.  ``{}`` when the recording has no pose channel.
    """
    if not rec.pose:
        return {}
    cols = poses_to_arrays(poses)
    out = {}
    for dev in sorted(set(rec.pose) | set(cols["dev"].tolist())):
        got = rec.pose.get(dev)
        sel = cols["dev"] == dev
        n_rec = 0 if got is None else len(got["imu_seq"])
        same = got is not None and n_rec == int(sel.sum()) and all(
            np.array_equal(got[k], cols[c][sel]) for k, c in
            (("imu_seq", "imu_seq"), ("ts", "ts"), ("m", "m"), ("p", "p"), ("q", "q"), ("ypr", "ypr")))
        out[int(dev)] = {"recorded": n_rec, "replayed": int(sel.sum()), "identical": bool(same)}
    return out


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
            seqs[p.dev] = (seq + 1) & protocol.UINT32_MAX
            msg = pose_message(p, seq, 0)
            rw.write("pose", protocol.encode(msg), p.arrival_us, p.ts_us)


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


# ----------------------------------------------------------------------------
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
