"""Learning datasets: recordings -> the train / validation / test windows the cascade LSTMs train on.

One target at a time (``"orientation"`` or ``"position"``), in five steps,
each described in the module that does it:

* steps 1-3, **clocks, IMU series, labels** (:mod:`fusiond.learn.labels`): per
  recording and stylus, the IMU samples on the daemon clock, their gaps, and the
  labels and the DMP orientation ``q`` interpolated at the IMU instants
  (:func:`fusiond.learn.labels.stylus_series`);
* steps 4-5, **windows and splits** (:mod:`fusiond.learn.windows`): each series
  cut into windows of N = m + n - 1 IMU samples with their label increments, in
  time order 8:1:1 (``split``), no window crossing a gap or a split boundary
  (:func:`fusiond.learn.windows.series_windows`).

This module gathers them: every selected stylus of a recording
(:func:`recording_windows`), every recording (:func:`build_dataset`, which also
moves the DMP stamps back by their estimated lag with ``dmp_lag="estimate"``),
the normalisation statistics of the training split only, and what a checkpoint
records of each recording (:func:`source_entry`).

Units: a m/s^2, g rad/s (raw body frame), angles deg, positions mm,
times int64 microseconds on the daemon clock.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusiond.learn.labels import stylus_series
from fusiond.learn.windows import SPLITS, WindowConfig, Windows, series_windows
from fusiond.shared import sha256_file as file_sha256  # noqa: F401  (this module's name for it)

__all__ = [
    "DatasetSplits",
    "build_dataset",
    "recording_windows",
    "source_entry",
    "file_sha256",
]


@dataclass
class DatasetSplits:
    """Train / validation / test windows with training-split statistics.

    Attributes
    ----------
    train, val, test : Windows
    stats : dict of str to numpy.ndarray
        ``imu_mean``, ``imu_std`` [6] over the training windows' samples and
        ``y_mean``, ``y_std`` [3] over the training labels (float32; a std
        below 1e-6 is raised to 1e-6).
    sources : list of dict
        Per recording: ``path``, ``sha256``, ``samples`` (IMU samples used,
        all styluses), ``windows`` (per split) and, with
        ``WindowConfig.dmp_lag="estimate"``, ``dmp_shift_ms`` (stylus id ->
        how far its DMP stamps were moved back, ms).
    config : WindowConfig
    """

    train: Windows
    val: Windows
    test: Windows
    stats: dict[str, np.ndarray]
    sources: list[dict[str, Any]]
    config: WindowConfig | None = None


def imu_rate_hz(rec) -> float | None:
    """The recording's IMU rate, Hz: 1e6 / the median sender-clock step (us) over its styluses; None without IMU."""
    steps = [np.diff(np.asarray(s["ts"], dtype=np.float64)) for s in rec.imu.values() if len(s["ts"]) > 1]
    steps = np.concatenate(steps) if steps else np.zeros(0)
    steps = steps[steps > 0]
    if steps.size == 0:
        return None
    return round(1e6 / float(np.median(steps)), 2)  # f = 1 / median(dt), all styluses' steps pooled


def source_entry(path: str, rec, per_split: dict, used: int, dmp_shift_ms: dict | None = None) -> dict:
    """What a checkpoint records of one training recording: path, sha256, samples, windows per split, IMU rate."""
    src = {"path": path, "sha256": file_sha256(path), "samples": used,
           "windows": {k: len(v) for k, v in per_split.items()}, "imu_rate_hz": imu_rate_hz(rec)}
    if dmp_shift_ms is not None:
        src["dmp_shift_ms"] = dmp_shift_ms
    return src


def recording_windows(rec: Any, cfg: WindowConfig, recording: int = 0) -> tuple[dict[str, Windows], int]:
    """Windows of every (selected) stylus of a loaded recording, per split, and the IMU samples used.

    The recording's DMP stamps are taken as they are (``cfg.dmp_lag`` is applied
    by :func:`build_dataset`, which loads the recording).
    """
    parts: dict[str, list[Windows]] = {name: [] for name in SPLITS}
    used = 0
    devs = sorted(rec.imu) if cfg.devs is None else [d for d in cfg.devs if d in rec.imu]
    for dev in devs:
        series = stylus_series(rec, dev, cfg)
        if series is None:
            continue
        used += len(series)
        for name, w in series_windows(series, cfg, recording, dev).items():
            parts[name].append(w)
    return {name: Windows.concat(parts[name], cfg.N) for name in SPLITS}, used


def _stats(train: Windows) -> dict[str, np.ndarray]:
    x = train.imu.reshape(-1, 6).astype(np.float64)
    y = train.y.astype(np.float64)
    return {
        "imu_mean": x.mean(axis=0).astype(np.float32),
        "imu_std": np.maximum(x.std(axis=0), 1e-6).astype(np.float32),
        "y_mean": y.mean(axis=0).astype(np.float32),
        "y_std": np.maximum(y.std(axis=0), 1e-6).astype(np.float32),
    }


def build_dataset(paths: list[str], cfg: WindowConfig, progress: bool | None = None) -> DatasetSplits:
    """Build train / val / test windows for one target from MCAP recordings.

    Parameters
    ----------
    paths : list of str
        Recordings (:mod:`fusiond.recording` MCAP files).
    cfg : WindowConfig
    progress : bool, optional
        Show a progress bar over the files (default: when stderr is a terminal).

    Returns
    -------
    DatasetSplits

    Raises
    ------
    ValueError
        If ``paths`` is empty or no training window could be cut.
    FileNotFoundError
        If a recording does not exist.
    """
    from fusiond.recording import load_recording  # floor-2 module, imported when used

    paths = [os.fspath(p) for p in paths]
    if not paths:
        raise ValueError("build_dataset: no recordings given (record or simulate one: `fusiond simulate ...`)")
    for p in paths:
        if not os.path.isfile(p):
            raise FileNotFoundError(f"build_dataset: recording {p!r} does not exist")
    if progress is None:
        progress = sys.stderr.isatty()
    it = paths
    if progress:
        from tqdm import tqdm

        it = tqdm(paths, desc=f"windows ({cfg.target})", unit="file")
    parts: dict[str, list[Windows]] = {name: [] for name in SPLITS}
    sources = []
    for i, p in enumerate(it):
        rec = load_recording(p)
        shifts = None
        if cfg.dmp_lag == "estimate":
            from fusiond.learn.lag import shift_dmp_stamps

            shifts = shift_dmp_stamps(rec)  # ts <- ts - L per stylus, L = L_gyro + gyro filter delay
        per_split, used = recording_windows(rec, cfg, recording=i)
        for name in SPLITS:
            parts[name].append(per_split[name])
        sources.append(source_entry(p, rec, per_split, used, shifts))
    splits = {name: Windows.concat(parts[name], cfg.N) for name in SPLITS}
    if len(splits["train"]) == 0:
        raise ValueError(
            f"build_dataset: no training window for target {cfg.target!r} with m={cfg.m}, n={cfg.n} in {paths} "
            "(too few samples, or no DMP/stereo labels)"
        )
    return DatasetSplits(
        train=splits["train"], val=splits["val"], test=splits["test"], stats=_stats(splits["train"]),
        sources=sources, config=cfg,
    )
