"""Offline per-stylus DMP lag: how far the DMP's time stamps run behind the motion they describe.

The DMP quaternion stamped ``ts`` shows the stylus' orientation some 5-20 ms
earlier (the DMP's internal filtering and FIFO wait; the figure differs from
device to device and no message states it).  Labels interpolated at the DMP
stamps are therefore shifted against the IMU windows they are paired with.

Estimate, per stylus series (the same estimator the daemon runs online,
:class:`fusiond.core.dmplag.DmpLagEstimator`, here fed the whole session in
time order with no forgetting):

1. Both streams' ``ts`` are mapped onto the daemon clock (the dataset's clock
   fit, :func:`fusiond.core.clock_fit.fit_clock` on ``tx`` against ``arrival``).
2. The raw gyro is integrated, ``G(t) = sum (g_{j-1} + g_j) dt_j / 2`` (rad,
   body frame, trapezoid per IMU step).
3. For every 5th DMP fix, the body-frame rotation over the last 5 fix
   intervals, ``r = rotvec(q_0^-1 q_1)``, is compared with the gyro rotation
   over the same interval moved back by each candidate lag ``L``
   (-5 .. 30 ms in 1 ms steps):

       S(L) = sum over intervals |r - (G(t_1 - L) - G(t_0 - L))|^2

4. ``L_gyro = argmin S`` with a parabolic refinement between the candidates.

``L_gyro`` is the DMP's lag behind the *raw gyro samples*, which themselves
lag the motion by their digital low-pass filter (``gyro_delay_ms``, 4.8 ms at
the MPU-6050's DLPF_CFG 3).  The DMP sample stamped ``ts`` shows the motion at

    ts - L,    L = L_gyro + gyro_delay                         (us)

and that is the shift :func:`shift_dmp_stamps` applies.  The mounting
misalignment of the two chips rotates ``r`` by a few degrees and a gyro bias
adds the same offset to every candidate, so neither moves the minimum.

Units: times int64 us on the daemon clock; lags us (``*_us``) or ms (``*_ms``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fusiond.core.clock_fit import fit_clock

__all__ = ["DEFAULT_GYRO_DELAY_MS", "estimate_dmp_lag_us", "dmp_shift_us", "shift_dmp_stamps"]


def _default_gyro_delay_ms() -> float:
    from fusiond.core.fusion import FusionConfig

    return float(FusionConfig().gyro_delay_ms)


#: The raw gyro's low-pass filter delay the daemon assumes, ms (``FusionConfig.gyro_delay_ms``).
DEFAULT_GYRO_DELAY_MS = _default_gyro_delay_ms()


def _mapped(stream: dict[str, np.ndarray]) -> np.ndarray:
    """A stream's sample instants on the daemon clock, us (fit on ``tx`` against ``arrival``)."""
    return fit_clock(stream["tx"], stream["arrival"]).to_local(stream["ts"], index=np.arange(stream["ts"].size))


def estimate_dmp_lag_us(imu: dict[str, np.ndarray], dmp: dict[str, np.ndarray]) -> float:
    """The DMP's lag behind the raw gyro over one stylus series, ``L_gyro`` (us).

    Parameters
    ----------
    imu, dmp : dict of str to numpy.ndarray
        One stylus' recorded streams (:func:`fusiond.recording.load_recording`):
        ``ts``, ``tx``, ``arrival`` (us) and ``g`` (rad/s) resp. ``q`` (wxyz).

    Returns
    -------
    float
        ``argmin_L S(L)`` (module docstring), us; the estimator's prior (0) when
        the series is too short for it to compare any interval.
    """
    from fusiond.core.dmplag import DmpLagEstimator

    ti, td = _mapped(imu), _mapped(dmp)
    # both streams in time order; at equal instants the gyro tick first
    ev = sorted([(int(t), 0, k) for k, t in enumerate(ti)] + [(int(t), 1, k) for k, t in enumerate(td)])
    est = DmpLagEstimator(forget=1.0)  # the whole session counts
    g, q = imu["g"], dmp["q"]
    last = None
    for t, kind, k in ev:
        if kind == 0:
            if last is None or t > last:  # duplicates and reordered ticks skipped
                est.gyro(t, g[k])
                last = t
        else:
            est.dmp(t, tuple(q[k]))
    return float(est.lag_us)


def dmp_shift_us(rec: Any, dev: int, gyro_delay_ms: float | None = None) -> float:
    """How far back one stylus' DMP stamps move, ``L = L_gyro + gyro_delay`` (us).

    Parameters
    ----------
    rec : fusiond.recording.Recording
        A loaded recording.
    dev : int
        Stylus id (must have both IMU and DMP streams).
    gyro_delay_ms : float, optional
        The raw gyro's filter delay, ms (default :data:`DEFAULT_GYRO_DELAY_MS`).

    Raises
    ------
    KeyError
        If the stylus lacks an IMU or a DMP stream.
    """
    if dev not in rec.imu or dev not in rec.dmp:
        raise KeyError(f"dmp_shift_us: stylus {dev} needs both IMU and DMP streams to estimate its DMP lag")
    gd = DEFAULT_GYRO_DELAY_MS if gyro_delay_ms is None else float(gyro_delay_ms)
    return estimate_dmp_lag_us(rec.imu[dev], rec.dmp[dev]) + gd * 1e3  # L = L_gyro + gyro_delay


def shift_dmp_stamps(rec: Any, gyro_delay_ms: float | None = None) -> dict[int, float]:
    """Move every stylus' DMP ``ts`` back by its estimated lag, in place; returns the shifts, ms.

    ``ts <- ts - round(L)`` for each stylus with an IMU and a DMP stream (``tx``
    and ``arrival`` stay, so the clock fit is unchanged and the mapped instants
    move by ``L`` on the daemon clock).  A stylus with a DMP but no IMU stream is
    left as it is.

    Parameters
    ----------
    rec : fusiond.recording.Recording
        A loaded recording (modified).
    gyro_delay_ms : float, optional
        See :func:`dmp_shift_us`.

    Returns
    -------
    dict of int to float
        Stylus id -> ``L`` in ms, rounded to 0.01 ms.
    """
    shifts = {}
    for dev in sorted(rec.dmp):
        if dev not in rec.imu:
            continue
        lag = dmp_shift_us(rec, dev, gyro_delay_ms)
        shifts[dev] = round(lag / 1e3, 2)
        rec.dmp[dev]["ts"] = rec.dmp[dev]["ts"] - int(round(lag))  # the sample shows the motion at ts - L
    return shifts
