"""The metrics core (pure): MAE per axis, scores against labels and truth, the baselines' and the Kalman filter's increments."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from fusiond.learn import baselines as bl
from fusiond.learn.evaluate.config import ProtocolConfig


def mae(pred: np.ndarray, ref: np.ndarray, wrap: bool = False) -> list[float]:
    """Mean absolute error per axis, ignoring windows where either side is NaN.

    Parameters
    ----------
    pred, ref : array [W, 3]
        Increments (deg or mm).
    wrap : bool
        Wrap the difference to (-180, 180] deg first (orientation).

    Returns
    -------
    list of 3 float
        NaN for an axis with no finite pair.
    """
    d = np.asarray(pred, dtype=np.float64) - np.asarray(ref, dtype=np.float64)
    if wrap:
        d = bl.wrap_deg(d)
    d = np.abs(d)  # |e| = |pred - ref|
    out = []
    for c in range(d.shape[1]):
        col = d[:, c][np.isfinite(d[:, c])]
        out.append(float(col.mean()) if col.size else math.nan)
    return out


def score(pred: np.ndarray, windows, target: str) -> dict:
    """MAE of ``pred`` against the windows' labels and truth: ``{"label": [3], "truth": [3]}``."""
    wrap = target == "orientation"
    return {"label": mae(pred, windows.y, wrap), "truth": mae(pred, windows.y_truth, wrap)}


def baseline_predictions(windows, target: str, m: int, n: int, dt: float, init: str = "uniform_velocity",
                         seed: int = 0) -> dict[str, np.ndarray]:
    """Zero-order hold, constant velocity and strapdown increments of ``windows`` ([W, 3] each).

    Position also gets ``strapdown_lever``: strapdown with the stylus' design lever arm
    (tip 90 mm below the accelerometer along body z).
    """
    out = {
        "zero_order_hold": bl.zero_order_hold(windows.y_prev),
        "constant_velocity": bl.constant_velocity(windows.y_prev),
    }
    if target == "orientation":
        out["strapdown"] = bl.strapdown_orientation(windows.imu, windows.q, m, n, dt)
    else:
        rng = np.random.default_rng(seed)
        out["strapdown"] = bl.strapdown_position(windows.imu, windows.q, windows.y_prev, m, n, dt, init, None, rng)
        out["strapdown_lever"] = bl.strapdown_position(windows.imu, windows.q, windows.y_prev, m, n, dt, init,
                                                       (0.0, 0.0, -90.0), np.random.default_rng(seed))
    return out


def _mapped_times(stream: dict) -> np.ndarray:
    """A stream's sample instants on the daemon clock (the same clock fit :mod:`fusiond.learn.labels` uses)."""
    from fusiond.core.clock_fit import fit_clock

    fit = fit_clock(stream["tx"], stream["arrival"])
    return np.asarray(fit.to_local(stream["ts"], index=np.arange(stream["ts"].size)), dtype=np.int64)


def kalman_tracks(paths: list[str], test_windows, cfg: ProtocolConfig, wcfg, kcfg=None,
                  progress: bool = False) -> dict:
    """Run the Kalman filter over each (recording, stylus) test part.

    Parameters
    ----------
    paths : list of str
        The recordings the windows came from (``windows.recording`` indexes them).
    test_windows : list of Windows
        Test windows of any targets/ratios; the run covers from the earliest window extent
        (minus ``cfg.kalman_warmup_s``) to the end of each series.
    cfg : ProtocolConfig
    wcfg : WindowConfig
        Any window config of the evaluation (only ``samples``, the gap rule and ``dmp_lag`` matter:
        the IMU series does not depend on the target; with ``dmp_lag="estimate"`` the filter's DMP
        updates sit at the lag-corrected instants, as the labels do).
    kcfg : KalmanConfig, optional

    Returns
    -------
    dict of (int, int) to dict
        ``(recording, dev) -> {"t": int64 [K], "p": [K, 3], "ypr": [K, 3], "seconds": float}``.
    """
    from fusiond.learn.labels import stylus_series
    from fusiond.learn.kalman import KalmanConfig, run_kalman
    from fusiond.recording import load_recording

    kcfg = kcfg or KalmanConfig()
    keys = sorted({(int(r), int(d)) for w in test_windows if len(w) for r, d in zip(w.recording, w.dev)})
    out = {}
    it = keys
    if progress:
        from tqdm import tqdm

        it = tqdm(keys, desc="kalman", unit="stream")
    for rec_i, dev in it:
        t0 = time.monotonic()
        rec = load_recording(paths[rec_i])
        if getattr(wcfg, "dmp_lag", None) == "estimate":  # the filter gets the DMP at the labels' instants too
            from fusiond.learn.lag import shift_dmp_stamps

            shift_dmp_stamps(rec)
        series = stylus_series(rec, dev, replace(wcfg, target="orientation"))
        first = min(int(w.t_end[(w.recording == rec_i) & (w.dev == dev)].min())
                    for w in test_windows if np.any((w.recording == rec_i) & (w.dev == dev)))
        lo = int(np.searchsorted(series.t, first)) - max(wcfg.extent, 3 * cfg.pos_ratio, 3 * max(cfg.ratios))
        period_us = float(np.median(np.diff(series.t)))
        lo = max(0, lo - int(round(cfg.kalman_warmup_s * 1e6 / period_us)))
        dmp, pos = rec.dmp.get(dev), rec.pos.get(dev)
        if dmp is None or pos is None:
            continue
        tr = run_kalman(series.t[lo:], series.imu[lo:], _mapped_times(dmp), dmp["q"], _mapped_times(pos),
                        pos["p"], kcfg)
        out[(rec_i, dev)] = {"t": series.t[lo:], "p": tr.p, "ypr": tr.ypr, "lever": tr.lever[-1],
                             "imu": series.imu[lo:], "track": tr, "seconds": time.monotonic() - t0}
    return out


def kalman_increments(tracks: dict, windows, target: str, n: int, open_loop: bool = False) -> np.ndarray:
    """The filter's n-step increments at the windows' ends ([W, 3], NaN where not run).

    ``open_loop=False``: ``est(e) - est(e - n)`` of the causal filter (it has used every measurement
    up to e, including the stereo fix inside the last n steps).  ``open_loop=True``: the state at
    ``e - n`` propagated with the IMU alone (:func:`fusiond.learn.kalman.open_loop_increments`), the
    learned models' information setting.
    """
    out = np.full((len(windows), 3), np.nan)
    key = "ypr" if target == "orientation" else "p"
    for (rec_i, dev), tr in tracks.items():
        sel = np.flatnonzero((windows.recording == rec_i) & (windows.dev == dev))
        if sel.size == 0:
            continue
        e = np.searchsorted(tr["t"], windows.t_end[sel])
        ok = (e < tr["t"].size) & (e - n >= 0)
        ok[ok] &= tr["t"][e[ok]] == windows.t_end[sel[ok]]
        if open_loop:
            from fusiond.learn.kalman import open_loop_increments

            d = open_loop_increments(tr["track"], tr["t"], tr["imu"], e[ok], n, target)
        else:
            est = tr[key]
            d = est[e[ok]] - est[e[ok] - n]  # dY = est(e) - est(e - n)
            if target == "orientation":
                d = bl.wrap_deg(d)
        out[sel[ok]] = d
    return out
