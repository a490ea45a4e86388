"""Every simulator parameter, with its nominal value, randomisation range and source.

A session draws each :class:`Range` once per stylus (uniformly in ``[lo, hi]``)
when :attr:`SimConfig.randomize` is true, else takes its ``nominal`` value.
Ranges written ``+-x`` are drawn per axis in ``[-x, x]``.  Sources: "DS" is
the MPU-6000/6050 product specification rev 3.4 (register map rev 4.2),
"SENSORS" the project's sensor fact sheet, "brief" the figures of the task that
asked for them, "(est.)" an engineering estimate.  ``docs/SIMULATOR.md`` lists them
all in one table.

Motion families (:data:`FAMILIES`, :func:`family_config`) are named sets of motion and
lever-arm values covering what a hand does with the stylus: ``general`` (the
defaults), ``palpation``, ``reach`` and ``tilt``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any

import numpy as np

from fusiond.shared import GRAVITY  # noqa: F401  (m/s^2; the simulator's IMU model imports it from here)
from fusiond.validate import ConfigError, require  # noqa: F401  (ConfigError: the simulator's errors)

# DLPF_CFG 0..6: (bandwidth Hz, delay ms), DS register 26 table.
DLPF_ACCEL = ((260.0, 0.0), (184.0, 2.0), (94.0, 3.0), (44.0, 4.9), (21.0, 8.5), (10.0, 13.8), (5.0, 19.0))
DLPF_GYRO = ((256.0, 0.98), (188.0, 1.9), (98.0, 2.8), (42.0, 4.8), (20.0, 8.3), (10.0, 13.4), (5.0, 18.6))
ACCEL_FS_G = (2, 4, 8, 16)  # DS: +-2/4/8/16 g -> 16384/8192/4096/2048 LSB/g
GYRO_FS_DPS = (250, 500, 1000, 2000)  # DS: +-250..2000 deg/s -> 131/65.5/32.8/16.4 LSB/(deg/s)
GYRO_LSB_PER_DPS = {250: 131.0, 500: 65.5, 1000: 32.8, 2000: 16.4}


@dataclass(frozen=True)
class Range:
    """A randomised scalar parameter.

    Parameters
    ----------
    nominal : float
        Value used when randomisation is off.
    lo, hi : float
        Uniform draw bounds when randomisation is on (``lo <= hi``).
    """

    nominal: float
    lo: float
    hi: float

    def draw(self, rng: np.random.Generator, randomize: bool, size: int | None = None) -> Any:
        """One value (or ``size`` values) of this parameter."""
        if not randomize:
            return self.nominal if size is None else np.full(size, float(self.nominal))
        return float(rng.uniform(self.lo, self.hi)) if size is None else rng.uniform(self.lo, self.hi, size)


def sym(x: float) -> Range:
    """A symmetric range ``+-x`` with nominal 0 (biases, tolerances)."""
    return Range(0.0, -x, x)


def fixed(x: float) -> Range:
    """A parameter that is never randomised."""
    return Range(x, x, x)


@dataclass(frozen=True)
class Workspace:
    """Box the stylus tip moves in, mm, fusion frame (ENU, origin at the coil-array centre).

    Default: the coil-array levitation volume of SENSORS (up to 30 x 90 x 120 mm):
    x +-45 mm, y +-60 mm, z 10..40 mm above the array.
    """

    lo: tuple[float, float, float] = (-45.0, -60.0, 10.0)
    hi: tuple[float, float, float] = (45.0, 60.0, 40.0)

    @property
    def center(self) -> tuple[float, float, float]:
        """Centre of the box, mm."""
        return tuple(0.5 * (a + b) for a, b in zip(self.lo, self.hi))


@dataclass(frozen=True)
class MotionConfig:
    """Hand and stylus motion (SENSORS "Hand and stylus motion").

    Position: minimum-jerk (quintic) reaches between random targets, or bursts of
    heart-palpation pressing strokes (down then up, each half a quintic), each
    followed by a pause.  Orientation: quintic moves in Euler angles
    (yaw, pitch, roll) on their own schedule.  Tremor on both.

    The defaults are the ``general`` family; :func:`family_config` gives the others.
    A reach's duration is drawn from ``reach_T_s``, or, with ``reach_speed_mm_s``, set
    from a drawn peak speed (``T = 1.875 D / v``, kept within ``reach_T_s``); likewise
    an orientation move's duration from ``turn_rate_dps`` (``T = peak |w| / rate``).
    """

    family: str = "general"  # label of the family these values are (one of FAMILIES; set by family_config)
    still: bool = False  # hold the tip at the workspace centre, level (q = identity), no tremor
    reach_T_s: tuple[float, float] = (0.3, 1.5)  # SENSORS: segment duration T
    pause_s: tuple[float, float] = (0.0, 0.5)  # SENSORS: pauses between segments
    max_reach_mm: float = 40.0  # (est.) longest single reach; keeps peak accel ~ 5.77 D / T^2 below ~2.6 m/s^2
    min_reach_mm: float = 0.0  # (est.) shortest reach (length uniform in [min, max]); general: 0
    reach_directions: int = 1  # (est.) candidate directions per reach: 1 = one random direction, target
    #   clipped to the workspace (general); n > 1 = the first of n whose whole length fits, else the longest fit
    reach_speed_mm_s: tuple[float, float] | None = None  # peak reach speed range, mm/s; None: T from reach_T_s
    palpation_prob: float = 0.35  # (est.) share of position segments that are palpation bursts
    palpation_strokes: tuple[int, int] = (2, 6)  # (est.) strokes per burst
    palpation_depth_mm: tuple[float, float] = (1.0, 5.0)  # SENSORS: "a few mm"
    palpation_hz: tuple[float, float] = (1.0, 3.0)  # SENSORS: 1-3 Hz
    tilt_deg: tuple[float, float] = (2.0, 20.0)  # brief: a few degrees to ~20 deg of tilt from vertical
    yaw_step_deg: float = 45.0  # (est.) largest yaw turn of one orientation segment
    yaw_span_deg: float = 60.0  # (est.) yaw stays within +-span of the session's start heading
    turn_rate_dps: tuple[float, float] | None = None  # peak body rate range of a turn, deg/s; None: T from reach_T_s
    tremor_hz: tuple[float, float] = (6.0, 12.0)  # SENSORS: physiological tremor band
    tremor_components: int = 4  # sinusoids per axis (their beating gives the tremor's amplitude modulation)
    tremor_rms_um: Range = Range(100.0, 50.0, 200.0)  # SENSORS: 50-200 um rms, per axis
    tremor_rms_deg: Range = Range(0.05, 0.02, 0.1)  # (est.) angular tremor, per Euler angle


@dataclass(frozen=True)
class ImuConfig:
    """The raw MPU-6050 (accelerometer + gyroscope) on the stylus' back end."""

    lever_arm_mm: Range = Range(90.0, 60.0, 120.0)  # brief/(est.): tip -> IMU along the stylus (body +z)
    lever_lateral_mm: Range = sym(3.0)  # (est.) IMU off the stylus axis, body x and y
    dlpf_cfg: int | None = 3  # DS DLPF_CFG (3: accel 44 Hz / 4.9 ms, gyro 42 Hz / 4.8 ms); None: no filter
    accel_fs_g: int = 4  # DS full scale (+-4 g: 8192 LSB/g)
    gyro_fs_dps: int = 500  # DS full scale (+-500 deg/s: 65.5 LSB/(deg/s))
    quantize: bool = True  # int16 register quantisation and saturation at full scale
    accel_noise_ug_rthz: Range = Range(400.0, 340.0, 460.0)  # DS 400 ug/sqrt(Hz); spread (est.) +-15 %
    gyro_noise_dps_rthz: Range = Range(0.005, 0.00425, 0.00575)  # DS 0.005 deg/s/sqrt(Hz); spread (est.)
    calibrated: bool = True  # offsets calibrated at start (residual ranges) instead of the DS initial ranges
    accel_bias_mg_xy: Range = sym(50.0)  # DS zero-g offset x, y (uncalibrated)
    accel_bias_mg_z: Range = sym(80.0)  # DS zero-g offset z (uncalibrated)
    accel_bias_residual_mg: Range = sym(10.0)  # (est.) after offset calibration, all axes
    gyro_bias_dps: Range = sym(20.0)  # DS zero-rate output (uncalibrated)
    gyro_bias_residual_dps: Range = sym(0.2)  # SENSORS (est.) residual after calibration
    accel_bias_rw: Range = Range(1.0e-4, 0.5e-4, 2.0e-4)  # (est.) m/s^2/sqrt(s), bias random walk
    gyro_bias_rw: Range = Range(1.0e-5, 0.5e-5, 2.0e-5)  # (est.) rad/s/sqrt(s) (~0.0006 deg/s/sqrt(s))
    scale_tol: Range = sym(0.03)  # DS scale factor tolerance +-3 %, per axis, both sensors
    cross_axis: Range = sym(0.02)  # DS cross-axis sensitivity +-2 %, per off-diagonal term
    gyro_g_sens_dps_per_g: Range = sym(0.1)  # DS gyro g-sensitivity 0.1 deg/s/g, per matrix term
    ts_jitter_us: Range = Range(20.0, 5.0, 100.0)  # (est.) sd of the controller's time stamp of each sample
    noise: bool = True  # white noise and bias random walk on


@dataclass(frozen=True)
class DmpConfig:
    """The second MPU-6050's Digital Motion Processor (i2cdevlib MotionApps 2.0)."""

    warmup_s: float = 20.0  # controller running this long before the session (0: cold start)
    misalignment_deg: Range = Range(1.5, 0.0, 3.0)  # SENSORS (est.) mounting misalignment to the raw IMU
    latency_ms: Range = Range(10.0, 5.0, 20.0)  # SENSORS (est.): output reflects the orientation this long before ts
    noise_deg: Range = Range(0.002, 0.001, 0.005)  # (est.) white rotation noise per axis, rms; see docs/SIMULATOR.md
    yaw_wander_deg: Range = Range(25.0, 10.0, 40.0)  # SENSORS: tens of degrees after start (sign random)
    yaw_settle_s: Range = Range(12.0, 8.0, 15.0)  # SENSORS: wander lasts ~8-15 s (time constant = settle / 3)
    yaw_drift_deg_min: Range = Range(0.3, 0.1, 0.5)  # SENSORS: then ~0.1-0.5 deg/min (sign random)
    quantize: bool = True  # the FIFO's int32 Q30 words, read as `reading` says
    reading: str = "q30"  # "q30": all 32 bits / 2^30, renormalised (the firmware); "hi16": high 16 bits / 16384 (i2cdevlib)
    noise: bool = True
    read_delay_us: Range = Range(600.0, 300.0, 1500.0)  # (est.) FIFO read + packing before tx


@dataclass(frozen=True)
class StereoConfig:
    """Two rectified cameras tracking the stylus' red tip marker."""

    width_px: int = 640  # SENSORS: 640 x 480 with 60 deg horizontal FOV -> f ~ 554 px
    height_px: int = 480
    hfov_deg: Range = Range(60.0, 56.0, 64.0)  # SENSORS nominal; spread (est.)
    baseline_mm: Range = Range(150.0, 100.0, 200.0)  # SENSORS example B = 0.15 m; range (est.)
    distance_mm: Range = Range(400.0, 300.0, 500.0)  # SENSORS example Z = 0.4 m; range (est.)
    elevation_deg: Range = Range(45.0, 30.0, 60.0)  # (est.) rig looks down at the workspace centre
    azimuth_deg: Range = sym(20.0)  # (est.) rig heading about the south (-y) side
    centroid_px: Range = Range(0.1, 0.05, 0.3)  # SENSORS: centroid precision, per image coordinate
    latency_ms: Range = Range(35.0, 20.0, 60.0)  # brief/SENSORS: exposure -> send (tx - ts)
    latency_jitter_ms: float = 3.0  # (est.) per-frame sd of the latency
    occlusions_per_min: Range = Range(3.0, 0.0, 8.0)  # (est.) Poisson rate of occlusion gaps
    occlusion_s: tuple[float, float] = (0.1, 2.0)  # SENSORS: gap durations, uniform
    markers: int = 2  # markers used for a fix, reported as ``n``
    noise: bool = True


@dataclass(frozen=True)
class ControllerClockConfig:
    """One controller's clock: ``c(t) = boot + (t - t0) (1 + drift)``, microseconds."""

    boot_s: Range = Range(600.0, 10.0, 14400.0)  # (est.) controller uptime at session start, s
    drift_ppm: Range = sym(50.0)  # brief: crystal drift +-50 ppm
    restart_at_s: float | None = None  # session time of a clock restart (tests), None: never
    restart_to_s: float = 2.0  # clock value right after the restart, s (a fresh boot)
    restart_silent_s: float = 0.0  # a reboot's downtime: nothing is sent for this long before restart_at_s, s
    restart_seq: int | None = None  # seq counters start again here at the restart (0: a reboot); None: they continue


@dataclass(frozen=True)
class NetworkConfig:
    """LAN from a controller to the daemon."""

    base_delay_us: Range = Range(300.0, 100.0, 1000.0)  # (est.) switched Ethernet + stack
    jitter_us: Range = Range(100.0, 20.0, 500.0)  # (est.) mean of the exponential extra delay
    proc_jitter_us: float = 50.0  # (est.) mean of the exponential extra processing delay before tx
    loss: Range = Range(5e-4, 0.0, 2e-3)  # (est.) datagram lost (drop; the seq still advances)
    duplicate: Range = Range(1e-4, 0.0, 5e-4)  # (est.) datagram delivered twice
    imu_proc_us: Range = Range(400.0, 200.0, 1000.0)  # (est.) inertial controller: sample -> tx


@dataclass(frozen=True)
class SimConfig:
    """Whole simulator configuration (frozen; pass it whole).

    Parameters
    ----------
    imu_rate_hz : float
        Raw IMU output rate, Hz: 1000 / (1 + SMPLRT_DIV), so 1000 / rate must be
        an integer (1000, 500, 250, 200, 125, 100, ...).  Default 200.
    dmp_rate_hz : float
        DMP output rate, 200 / (1 + div) Hz; default 100.
    stereo_rate_hz : float
        Camera frame rate, Hz; default 20.
    workspace : Workspace
        Tip workspace box, mm.
    randomize : bool
        Draw every :class:`Range` per stylus (True) or use the nominal values.
    chunk_s : float
        Generation chunk, s (results depend on it; keep the default for reproducibility).
    """

    imu_rate_hz: float = 200.0
    dmp_rate_hz: float = 100.0
    stereo_rate_hz: float = 20.0
    workspace: Workspace = field(default_factory=Workspace)
    randomize: bool = True
    chunk_s: float = 1.0
    motion: MotionConfig = field(default_factory=MotionConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    dmp: DmpConfig = field(default_factory=DmpConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)
    inertial_clock: ControllerClockConfig = field(default_factory=ControllerClockConfig)
    visual_clock: ControllerClockConfig = field(default_factory=ControllerClockConfig)
    inertial_net: NetworkConfig = field(default_factory=NetworkConfig)
    visual_net: NetworkConfig = field(default_factory=NetworkConfig)

    def __post_init__(self) -> None:
        def need(ok: bool, key: str, why: str) -> None:
            require(ok, key, why, owner="SimConfig")

        div = 1000.0 / self.imu_rate_hz if self.imu_rate_hz > 0 else 0.0
        need(0 < self.imu_rate_hz <= 1000.0 and abs(div - round(div)) < 1e-9, "imu_rate_hz",
             f"{self.imu_rate_hz} Hz is not 1000 / (1 + SMPLRT_DIV) Hz (e.g. 1000, 500, 250, 200, 125, 100)")
        ddiv = 200.0 / self.dmp_rate_hz if self.dmp_rate_hz > 0 else 0.0
        need(0 < self.dmp_rate_hz <= 200.0 and abs(ddiv - round(ddiv)) < 1e-9, "dmp_rate_hz",
             f"{self.dmp_rate_hz} Hz is not 200 / (1 + div) Hz (e.g. 200, 100, 50)")
        need(self.chunk_s > 0, "chunk_s", "must be > 0")
        for key, rate in (("imu_rate_hz", self.imu_rate_hz), ("dmp_rate_hz", self.dmp_rate_hz),
                          ("stereo_rate_hz", self.stereo_rate_hz)):
            n = rate * self.chunk_s
            need(n >= 1 and abs(n - round(n)) < 1e-9, key,
                 f"chunk_s * {key} must be a whole number of samples (got {n:g}; change chunk_s)")
        need(0 < self.stereo_rate_hz <= 240.0, "stereo_rate_hz", "must be in (0, 240] Hz")
        need(all(a < b for a, b in zip(self.workspace.lo, self.workspace.hi)), "workspace", "needs lo < hi per axis")
        need(self.imu.dlpf_cfg is None or 0 <= self.imu.dlpf_cfg <= 6, "imu.dlpf_cfg", "must be 0..6 or None")
        need(self.imu.accel_fs_g in ACCEL_FS_G, "imu.accel_fs_g", f"must be one of {ACCEL_FS_G}")
        need(self.imu.gyro_fs_dps in GYRO_FS_DPS, "imu.gyro_fs_dps", f"must be one of {GYRO_FS_DPS}")
        need(self.dmp.warmup_s >= 0, "dmp.warmup_s", "must be >= 0")
        need(self.dmp.reading in ("q30", "hi16"), "dmp.reading",
             f"must be 'q30' (the firmware) or 'hi16' (i2cdevlib's dmpGetQuaternion), got {self.dmp.reading!r}")
        need(self.motion.tremor_components >= 1, "motion.tremor_components", "must be >= 1")
        need(0 < self.motion.reach_T_s[0] <= self.motion.reach_T_s[1], "motion.reach_T_s",
             "durations must be > 0 with lo <= hi")
        need(self.motion.family in FAMILIES, "motion.family",
             f"unknown family {self.motion.family!r}; valid: {', '.join(FAMILIES)}")
        need(0 <= self.motion.min_reach_mm <= self.motion.max_reach_mm, "motion.min_reach_mm",
             "must be in [0, max_reach_mm]")
        need(self.motion.reach_directions >= 1, "motion.reach_directions", "must be >= 1")
        for key in ("reach_speed_mm_s", "turn_rate_dps"):
            r = getattr(self.motion, key)
            need(r is None or 0 < r[0] <= r[1], f"motion.{key}", "must be None or (lo, hi) with 0 < lo <= hi")
        for name in ("inertial_clock", "visual_clock"):
            ck = getattr(self, name)
            need(ck.restart_silent_s >= 0, f"{name}.restart_silent_s", "must be >= 0 s")
            need(ck.restart_seq is None or (isinstance(ck.restart_seq, int) and ck.restart_seq >= 0),
                 f"{name}.restart_seq", "must be None or an integer >= 0")
        for name in ("motion", "imu", "dmp", "stereo", "inertial_clock", "visual_clock", "inertial_net", "visual_net"):
            sub = getattr(self, name)
            for f in fields(sub):
                v = getattr(sub, f.name)
                if isinstance(v, Range):
                    need(v.lo <= v.hi, f"{name}.{f.name}", f"range lo={v.lo} > hi={v.hi}")

    # -- derived configurations -------------------------------------------------

    def at_rest(self) -> "SimConfig":
        """This configuration with the stylus held still and level (tip at the workspace centre)."""
        return replace(self, motion=replace(self.motion, still=True))

    def noise_free(self) -> "SimConfig":
        """This configuration with every sensor imperfection off.

        No noise, bias, scale or cross-axis error, g-sensitivity, DLPF, quantisation,
        time-stamp jitter, DMP latency / misalignment / yaw wander, stereo noise,
        occlusion, loss or duplicates.  Clocks keep their offsets and drifts.
        """
        z = fixed(0.0)
        imu = replace(self.imu, dlpf_cfg=None, quantize=False, noise=False, calibrated=True,
                      accel_bias_residual_mg=z, gyro_bias_residual_dps=z, scale_tol=z, cross_axis=z,
                      gyro_g_sens_dps_per_g=z, ts_jitter_us=z)
        dmp = replace(self.dmp, misalignment_deg=z, latency_ms=z, noise=False, yaw_wander_deg=z,
                      yaw_drift_deg_min=z, quantize=False)
        stereo = replace(self.stereo, noise=False, occlusions_per_min=z)
        inet = replace(self.inertial_net, loss=z, duplicate=z)
        vnet = replace(self.visual_net, loss=z, duplicate=z)
        return replace(self, imu=imu, dmp=dmp, stereo=stereo, inertial_net=inet, visual_net=vnet)


FAMILIES = ("general", "palpation", "reach", "tilt")  # motion families, in a fixed order

_LEVER_50_150 = Range(100.0, 50.0, 150.0)  # brief: tip -> IMU 50-150 mm for every non-general family
# Each family: the MotionConfig values it sets (the rest stay the base's) and its lever arm.
# Sources as in the class comments; docs/SIMULATOR.md "Motion families" has the table.
_FAMILY_MOTION: dict[str, dict[str, Any]] = {
    "general": {},
    "palpation": {
        "palpation_prob": 0.8,  # (est.) mostly pressing-stroke bursts
        "palpation_strokes": (3, 8),  # (est.)
        "min_reach_mm": 3.0,  # brief: short reaches, a few mm ...
        "max_reach_mm": 15.0,  # brief: ... to ~15 mm
        "reach_directions": 16,  # (est.)
        "reach_speed_mm_s": (10.0, 40.0),  # (est.) slow
        "tilt_deg": (2.0, 10.0),  # brief: small tilts
        "yaw_step_deg": 15.0,  # (est.) small yaw turns
        "yaw_span_deg": 30.0,  # (est.)
        "turn_rate_dps": (5.0, 30.0),  # (est.) slow turns
    },
    "reach": {
        "palpation_prob": 0.0,  # (est.) reaches only
        "min_reach_mm": 40.0,  # brief: reaches of 40 ...
        "max_reach_mm": 120.0,  # brief: ... up to 120 mm
        "reach_directions": 64,  # (est.) so long reaches fit the workspace instead of being clipped
        "reach_speed_mm_s": (150.0, 380.0),  # brief 150-400 mm/s, top less ~20 mm/s for tremor (est.)
    },
    "tilt": {
        "tilt_deg": (5.0, 44.5),  # brief: up to 45 deg, less 0.5 deg for angular tremor (est.)
        "yaw_step_deg": 90.0,  # (est.) large turns
        "yaw_span_deg": 150.0,  # (est.)
        "turn_rate_dps": (60.0, 285.0),  # brief: up to 300 deg/s, top less ~15 deg/s for tremor (est.)
    },
}
_FAMILY_KNOBS = sorted({k for v in _FAMILY_MOTION.values() for k in v})


def family_config(name: str, base: SimConfig | None = None) -> SimConfig:
    """The configuration of motion family ``name``.

    Parameters
    ----------
    name : str
        One of :data:`FAMILIES`: ``"general"`` (today's motion: reaches up to 40 mm,
        tilts 2-20 deg, lever arm 60-120 mm), ``"palpation"`` (gentle palpation: mostly
        pressing-stroke bursts, short slow reaches of 3-15 mm, tilts 2-10 deg, slow small
        turns), ``"reach"`` (long fast reaches of 40-120 mm at peak speeds 150-380 mm/s)
        or ``"tilt"`` (tilts up to 44.5 deg and turns at peak rates of 60-285 deg/s).
        Every family but ``general`` draws its lever arm in 50-150 mm.
    base : SimConfig, optional
        Configuration to start from (default ``SimConfig()``); everything a family does
        not set is kept (rates, sensors, ``still``, ...).

    Returns
    -------
    SimConfig
        ``base`` with the family's motion values (the others at their ``general``
        defaults), lever arm and ``motion.family = name``.  ``family_config("general")``
        equals ``SimConfig()``.

    Raises
    ------
    ConfigError
        ``name`` is not a family (the message names the valid ones).
    """
    if name not in _FAMILY_MOTION:
        raise ConfigError(None, "family", f"motion family {name!r} unknown; valid: {', '.join(FAMILIES)}")
    base = SimConfig() if base is None else base
    general = MotionConfig()
    values = {k: getattr(general, k) for k in _FAMILY_KNOBS}
    values.update(_FAMILY_MOTION[name])
    lever = ImuConfig().lever_arm_mm if name == "general" else _LEVER_50_150
    return replace(base, motion=replace(base.motion, family=name, **values),
                   imu=replace(base.imu, lever_arm_mm=lever))


LAB_STEREO_LATENCY_MS = 35.0  # "lab timing" of the README's headline and docs/LEARNING.md (bench/accuracy.py)
LAB_OCCLUSIONS_PER_MIN = 3.0


def lab_timing(base: SimConfig | None = None, stereo_latency_ms: float = LAB_STEREO_LATENCY_MS,
               occlusions_per_min: float = LAB_OCCLUSIONS_PER_MIN) -> SimConfig:
    """``base`` with the stereo latency and the occlusion rate fixed instead of drawn.

    The README's headline figures and ``bench/accuracy.py`` use "lab timing":
    every stereo fix 35 ms late (exposure to send) and a Poisson rate of 3
    occlusions a minute (each 0.1-2 s); every other parameter is still drawn
    from its range.  ``fusiond simulate`` writes these conditions by default.

    Parameters
    ----------
    base : SimConfig, optional
        Configuration to start from (default ``SimConfig()``, whose stereo latency
        is drawn in 20-60 ms and occlusion rate in 0-8 a minute).
    stereo_latency_ms : float
        Exposure -> send latency of every stereo frame, ms (>= 0).
    occlusions_per_min : float
        Poisson rate of occlusion gaps, per minute (>= 0).

    Returns
    -------
    SimConfig

    Raises
    ------
    ConfigError
        A negative latency or rate (the message names it).
    """
    if not stereo_latency_ms >= 0:
        raise ConfigError(None, "stereo_latency_ms", f"stereo latency must be >= 0 ms, got {stereo_latency_ms}")
    if not occlusions_per_min >= 0:
        raise ConfigError(None, "occlusions_per_min", f"occlusions per minute must be >= 0, got {occlusions_per_min}")
    base = SimConfig() if base is None else base
    return replace(base, stereo=replace(base.stereo, latency_ms=fixed(float(stereo_latency_ms)),
                                        occlusions_per_min=fixed(float(occlusions_per_min))))


def timing_summary(cfg: SimConfig) -> str:
    """A configuration's stereo timing in words, e.g. ``"stereo 35 ms late, 3 occlusions/min"``."""
    lat, occ = cfg.stereo.latency_ms, cfg.stereo.occlusions_per_min
    drawn = lambda r: cfg.randomize and r.lo != r.hi  # noqa: E731
    lat_text = f"stereo {lat.lo:g}-{lat.hi:g} ms late (drawn)" if drawn(lat) else f"stereo {lat.nominal:g} ms late"
    occ_text = (f"{occ.lo:g}-{occ.hi:g} occlusions/min (drawn)" if drawn(occ)
                else f"{occ.nominal:g} occlusions/min")
    return f"{lat_text}, {occ_text}"


def config_to_dict(obj: Any) -> Any:
    """A JSON-friendly nested dict of a configuration (for metadata)."""
    if is_dataclass(obj):
        return {f.name: config_to_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, tuple):
        return [config_to_dict(x) for x in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj
