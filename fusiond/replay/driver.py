"""The replay driver: a fresh fusion core over recorded datagrams, through the daemon's path
(:class:`fusiond.core.driver.Driver`), paced or as fast as possible."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from fusiond.protocol.limits import DEFAULT_LIMITS, Limits
from fusiond.recording import SENSOR_STREAMS
from fusiond.replay.metadata import (ReplayError, check_recording, clock_config_from_metadata, default_model_dir,
                                     fusion_config_from_metadata, limits_from_metadata, message_count)

PROGRESS_MIN_MESSAGES = 20_000  # auto progress bar from this many messages (~30 s of one stylus with truth)
_PROGRESS_EVERY = 512  # datagrams between progress-bar updates (tqdm costs ~1 us a call)


@dataclass
class ReplayResult:
    """What a replay produced.

    Attributes
    ----------
    poses : list of PoseEstimate
        In output order (per stylus in IMU order).
    rejected : dict of str to int
        Datagrams dropped before the core, by reason: every one of
        :data:`fusiond.protocol.limits.REASONS` (0 when none), and ``wrong_port``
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


def replay_datagrams(datagrams, cells, fusion_config=None, limits: Limits = DEFAULT_LIMITS,
                     speed: float | None = None, on_pose=None, progress=None,
                     clock=None, sleep=None, clock_config=None) -> ReplayResult:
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
    clock_config : ClockConfig, optional
        The core's clock alignment settings (:class:`fusiond.core.clock.ClockConfig`); default ``ClockConfig()``.

    Returns
    -------
    ReplayResult
    """
    from fusiond.core.driver import Driver
    from fusiond.core.fusion import Fusion, FusionConfig

    clock = time.perf_counter if clock is None else clock
    sleep = time.sleep if sleep is None else sleep
    fusion = Fusion(FusionConfig() if fusion_config is None else fusion_config, cells, clock_config=clock_config)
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
           limits: Limits | None = None, on_pose=None, *, cells=None, progress: bool = False,
           clock=None, sleep=None, clock_config=None) -> ReplayResult:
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
    clock_config : ClockConfig, optional
        The clock alignment settings; default: the ones recorded in the metadata, else ``ClockConfig()``.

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
    def recorded(what: str, parse):
        try:
            return parse(metadata)
        except (ValueError, TypeError) as exc:
            raise ReplayError(f"{path}: recorded {what} cannot be used: {exc}") from None

    if fusion_config is None:
        fusion_config = recorded("fusion_config", fusion_config_from_metadata)
    if clock_config is None:
        clock_config = recorded("clock_config", clock_config_from_metadata)
    if limits is None:
        limits = recorded("limits", limits_from_metadata)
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
                                clock=clock, sleep=sleep, clock_config=clock_config)
    except RecordingError as exc:
        raise ReplayError(str(exc)) from None
    finally:
        if bar is not None:
            bar.close()
