"""The estimator's noise model: sensor noise, priors and process noise, each with its source.

:class:`NoiseModel` holds every 1-sigma figure the strapdown filter
(:class:`fusiond.core.estimator.Estimator`) is built with: the IMU's white noise and
random walks, the initial uncertainty of each state, the DMP's and the stereo rig's fix
noise, and the covariance step.  One set for every session, never tuned per session
(the daemon hashes it, with the fusion config, into the filter's model digest:
:func:`fusiond.service.engine.filter_model_info`).
Units are given per field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["NoiseModel"]


@dataclass(frozen=True)
class NoiseModel:
    """Sensor noise, priors and process noise of the estimator (1 sigma).

    Sources: "DS" the MPU-6000/6050 product specification rev 3.4; "(est.)"
    an engineering estimate, set once for every session, never per session.

    Parameters
    ----------
    gyro_arw : float
        Gyro angle random walk used as process noise, rad/sqrt(s).  DS white noise is
        0.005 deg/s/sqrt(Hz) (8.7e-5); raised (est.) for what the model leaves out
        (the DLPF's dynamics, quantisation, g-sensitivity).
    gyro_bias_rw : float
        Gyro bias random walk, rad/s/sqrt(s) ((est.) 1e-5, the simulator's range 0.5-2e-5).
    gyro_bias0 : float
        Initial gyro bias sigma, rad/s (residual after calibration +-0.2 deg/s).
    gyro_corr0 : float
        Initial sigma of each ``E_g`` entry (DS scale +-3 %, cross-axis +-2 %; mounting 0-3 deg).
    accel_vrw : float
        Velocity random walk (accelerometer white noise, inflated (est.) for the model's
        leftovers), m/s^2/sqrt(s).  DS density 400 ug/sqrt(Hz) = 3.9e-3.
    accel_bias_rw : float
        Accelerometer bias random walk, m/s^2/sqrt(s).
    accel_bias0 : float
        Initial accelerometer bias sigma, m/s^2 (+-10 mg residual, plus gravity through
        the cross-axis terms until ``E_a`` is learned).
    accel_corr0 : float
        Initial sigma of each ``E_a`` entry.
    corr_rw : float
        Random walk of the correction matrices, 1/sqrt(s) (they drift with temperature).
    lever0_mm : tuple of 3 float
        Initial sigma of the lever arm per ``C`` axis, mm (lateral offsets are small; the
        length along the stylus is 50-150 mm).
    lever_rw : float
        Lever-arm random walk, mm/sqrt(s) (a rigid stylus: tiny).
    psi0_deg : float
        Initial sigma of the DMP's heading offset, deg (aligned at the session start).
    psi_rw : float
        Its random walk, rad/sqrt(s) (DMP yaw drift 0.1-0.5 deg/min).
    dts0_ms : float
        Initial sigma of the stereo time offset, ms.
    dts_rw : float
        Its random walk, ms/sqrt(s).
    vel0_mm_s : float
        Initial velocity sigma, mm/s.
    pos0_mm : float
        Initial position sigma, mm (one stereo fix).
    att0_deg : float
        Initial orientation sigma, deg (one DMP fix).
    dmp_sigma_deg : float
        DMP orientation noise per axis, deg (noise 0.001-0.005, Q30 -> 16-bit quantisation ~0.004).
    dmp_lag_sigma_ms : float
        Uncertainty of the DMP fix's placement in time, ms (the lag estimate); enters as
        ``|w| sigma`` of rotation.
    cov_step_s : float
        Longest interval between covariance propagations, s.
    pos_floor_um : float
        The learned stereo noise never drops below this per axis, um.
    pos_noise_fixes : int
        Fixes in the running estimate of the stereo noise (0: keep the prior).
    dmp_heading_drift_dpm : float
        The DMP's heading drift the filter does not observe (SENSORS: 0.1-0.5 deg/min, no
        magnetometer), deg/min: reported in the orientation's sigma (a consider term), never
        estimated.
    """

    gyro_arw: float = 3e-4
    gyro_bias_rw: float = 2e-5
    gyro_bias0: float = math.radians(0.3)  # 0.3 deg/s
    gyro_corr0: float = 0.04
    accel_vrw: float = 0.004
    accel_bias_rw: float = 5e-4
    accel_bias0: float = 0.3
    accel_corr0: float = 0.04
    corr_rw: float = 1e-5
    lever0_mm: tuple = (5.0, 5.0, 40.0)
    lever_rw: float = 1e-3
    psi0_deg: float = 0.1
    psi_rw: float = 5e-5
    dts0_ms: float = 2.0
    dts_rw: float = 0.01
    vel0_mm_s: float = 100.0
    pos0_mm: float = 1.0
    att0_deg: float = 0.5
    dmp_sigma_deg: float = 0.008
    dmp_lag_sigma_ms: float = 0.3
    cov_step_s: float = 0.01
    pos_floor_um: float = 20.0
    pos_noise_fixes: int = 20
    dmp_heading_drift_dpm: float = 0.3
