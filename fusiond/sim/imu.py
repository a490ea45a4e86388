"""The raw MPU-6050: specific force and angular rate at the IMU, as the registers read them.

Pipeline per stylus (one call per chunk, state carried across chunks):

1. on the chip's internal 1 kHz grid, the ideal signals at the IMU's mounting point
   ``r`` (body frame, from the tip): ``f = R^T (a_tip + g_up) + alpha x r + w x (w x r)``
   and ``w``;
2. sensor errors that act before the filter: scale factor and cross-axis matrix ``M``,
   gyro g-sensitivity ``G``: ``f' = M_a f``, ``w' = M_g w + G f / g``;
3. the digital low-pass filter of ``DLPF_CFG`` (see :func:`dlpf_design`);
4. decimation to the output rate ``1 kHz / (1 + SMPLRT_DIV)``;
5. turn-on bias plus bias random walk ``b[k] = b[k-1] + sigma_b sqrt(dt) w``, and white
   noise ``sigma_d = density * sqrt(output_rate)`` (the Kalibr discrete model), both added
   at the output rate;
6. int16 quantisation at the configured full scale, saturating at -32768 / 32767, and the
   conversion back to m/s^2 and rad/s the controller does before sending.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal
from scipy.optimize import brentq

from fusiond.sim.config import DLPF_ACCEL, DLPF_GYRO, GRAVITY, GYRO_LSB_PER_DPS, ImuConfig
from fusiond.sim.motion import Kinematics

INTERNAL_HZ = 1000.0  # gyro/accel internal sample rate with the DLPF on (DS)
DEG = math.pi / 180.0


def _x3db(zeta: float) -> float:
    """-3 dB frequency of ``w^2 / (s^2 + 2 zeta w s + w^2)`` in units of ``w``.

    Solves ``(1 - x^2)^2 + (2 zeta x)^2 = 2`` for ``u = x^2``:
    ``u^2 + (4 zeta^2 - 2) u - 1 = 0``.
    """
    b = 4.0 * zeta * zeta - 2.0
    return math.sqrt(0.5 * (-b + math.sqrt(b * b + 4.0)))


def dlpf_design(bandwidth_hz: float, delay_s: float, fs_hz: float = INTERNAL_HZ):
    """A discrete filter with the datasheet's -3 dB bandwidth and low-frequency delay.

    Model: a second-order low-pass ``w^2 / (s^2 + 2 zeta w s + w^2)`` (DC group delay
    ``2 zeta / w``) in series with a pure delay.  When the datasheet delay is below the
    Butterworth one (``pi B D < 1/sqrt(2)``), ``zeta`` is solved so that both the
    bandwidth ``B`` and the delay ``D`` match (``zeta x3db(zeta) = pi B D``) and the pure
    delay is 0; otherwise the filter is a Butterworth (``zeta = 1/sqrt(2)``) at ``B`` and
    the pure delay makes up the rest.  The analog filter is discretised at ``fs_hz`` with
    the bilinear transform, prewarped at ``B``.

    Parameters
    ----------
    bandwidth_hz : float
        -3 dB bandwidth, Hz.
    delay_s : float
        Low-frequency delay, s (0: no filter).
    fs_hz : float
        Filter rate, Hz.

    Returns
    -------
    b, a : ndarray
        Discrete transfer function (``scipy.signal.lfilter`` form).
    pure_delay_s : float
        Delay to apply on top, s (>= 0).
    """
    if delay_s <= 0.0:
        return np.array([1.0]), np.array([1.0]), 0.0
    k = math.pi * bandwidth_hz * delay_s
    zeta_b = 1.0 / math.sqrt(2.0)
    zeta = zeta_b if k >= zeta_b * _x3db(zeta_b) else brentq(lambda z: z * _x3db(z) - k, 1e-3, zeta_b)
    wb = 2.0 * fs_hz * math.tan(math.pi * bandwidth_hz / fs_hz)  # prewarped -3 dB frequency, rad/s
    w = wb / _x3db(zeta)
    b, a = signal.bilinear([w * w], [1.0, 2.0 * zeta * w, w * w], fs=fs_hz)
    gd = float(signal.group_delay((b, a), w=[1e-4], fs=2 * math.pi)[1][0]) / fs_hz  # DC group delay, s
    return b, a, max(0.0, delay_s - gd)


def specific_force(kin: Kinematics, r_body_m: np.ndarray) -> np.ndarray:
    """Specific force (m/s^2, body frame) at body point ``r`` (m from the tip).

    ``f = R^T (a_tip + [0, 0, g]) + alpha x r + w x (w x r)``: the rigid-body acceleration
    of the mounting point, minus gravity ``[0, 0, -g]``, in body axes.
    """
    a_w = kin.a * 1e-3  # mm/s^2 -> m/s^2
    a_w[:, 2] += GRAVITY
    f = np.einsum("kji,kj->ki", kin.R, a_w)  # R^T (a + g_up)
    r = np.broadcast_to(r_body_m, kin.w.shape)
    f += np.cross(kin.alpha, r) + np.cross(kin.w, np.cross(kin.w, r))
    return f


class Mpu6050:
    """One raw MPU-6050 with its drawn errors; call :meth:`read` chunk after chunk.

    Parameters
    ----------
    cfg : ImuConfig
        Parameters and ranges.
    rate_hz : float
        Output rate, Hz (1000 / integer).
    rng : numpy.random.Generator
        Draws the session's parameters here, then every noise sample.
    randomize : bool
        Draw from the ranges (else nominal).
    """

    def __init__(self, cfg: ImuConfig, rate_hz: float, rng: np.random.Generator, randomize: bool) -> None:
        self.cfg = cfg
        self.rate_hz = rate_hz
        self.decim = int(round(INTERNAL_HZ / rate_hz))
        self.rng = rng
        R = lambda r, n=None: r.draw(rng, randomize, n)  # noqa: E731
        self.r_body_m = np.array([R(cfg.lever_lateral_mm), R(cfg.lever_lateral_mm), R(cfg.lever_arm_mm)]) * 1e-3
        if cfg.calibrated:
            ab = R(cfg.accel_bias_residual_mg, 3)
            gb = R(cfg.gyro_bias_residual_dps, 3)
        else:
            ab = np.array([R(cfg.accel_bias_mg_xy), R(cfg.accel_bias_mg_xy), R(cfg.accel_bias_mg_z)])
            gb = R(cfg.gyro_bias_dps, 3)
        self.accel_bias = np.asarray(ab, dtype=float) * 1e-3 * GRAVITY  # mg -> m/s^2
        self.gyro_bias = np.asarray(gb, dtype=float) * DEG  # deg/s -> rad/s

        def mis_matrix() -> np.ndarray:
            m = np.diag(1.0 + np.asarray(R(cfg.scale_tol, 3), dtype=float))  # (1 + s_i) on the diagonal
            off = np.asarray(R(cfg.cross_axis, 6), dtype=float)
            c = np.eye(3)
            c[[0, 0, 1, 1, 2, 2], [1, 2, 0, 2, 0, 1]] = off  # cross-axis terms off the diagonal
            return m @ c

        self.M_a = mis_matrix()
        self.M_g = mis_matrix()
        self.G = np.asarray(R(cfg.gyro_g_sens_dps_per_g, 9), dtype=float).reshape(3, 3) * DEG / GRAVITY  # rad/s per m/s^2
        self.accel_density = R(cfg.accel_noise_ug_rthz) * 1e-6 * GRAVITY  # m/s^2/sqrt(Hz)
        self.gyro_density = R(cfg.gyro_noise_dps_rthz) * DEG  # rad/s/sqrt(Hz)
        self.sigma_a = self.accel_density * math.sqrt(rate_hz)  # sigma_d = density * sqrt(rate)
        self.sigma_g = self.gyro_density * math.sqrt(rate_hz)
        self.accel_rw = R(cfg.accel_bias_rw)
        self.gyro_rw = R(cfg.gyro_bias_rw)
        self.ts_jitter_s = R(cfg.ts_jitter_us) * 1e-6
        if cfg.dlpf_cfg is None:
            self.fa = self.fg = (np.array([1.0]), np.array([1.0]), 0.0)
        else:
            self.fa = dlpf_design(*_bw_delay(DLPF_ACCEL[cfg.dlpf_cfg]))
            self.fg = dlpf_design(*_bw_delay(DLPF_GYRO[cfg.dlpf_cfg]))
        self.accel_lsb = 32768.0 / (cfg.accel_fs_g * GRAVITY)  # LSB per m/s^2 (16384 LSB/g at +-2 g)
        self.gyro_lsb = GYRO_LSB_PER_DPS[cfg.gyro_fs_dps] / DEG  # LSB per rad/s
        self._zi_a = self._zi_g = None
        self._b_a = np.zeros(3)  # bias random-walk state, m/s^2
        self._b_g = np.zeros(3)  # rad/s
        self.params = {
            "lever_arm_mm": (self.r_body_m * 1e3).tolist(),
            "accel_bias_mps2": self.accel_bias.tolist(), "gyro_bias_rps": self.gyro_bias.tolist(),
            "accel_M": self.M_a.tolist(), "gyro_M": self.M_g.tolist(), "gyro_G_rps_per_mps2": self.G.tolist(),
            "accel_noise_density": self.accel_density, "gyro_noise_density": self.gyro_density,
            "accel_sigma_d": self.sigma_a, "gyro_sigma_d": self.sigma_g,
            "accel_bias_rw": self.accel_rw, "gyro_bias_rw": self.gyro_rw,
            "ts_jitter_us": self.ts_jitter_s * 1e6, "dlpf_cfg": cfg.dlpf_cfg,
            "accel_pure_delay_s": self.fa[2], "gyro_pure_delay_s": self.fg[2],
            "accel_fs_g": cfg.accel_fs_g, "gyro_fs_dps": cfg.gyro_fs_dps, "rate_hz": rate_hz,
        }

    @property
    def pure_delays(self) -> tuple[float, float]:
        """Pure delays (s) of the accelerometer and gyro filters, applied by sampling the motion earlier."""
        return self.fa[2], self.fg[2]

    def read(self, kin_a: Kinematics, kin_g: Kinematics) -> tuple[np.ndarray, np.ndarray]:
        """Register readings for one chunk of the internal grid.

        Parameters
        ----------
        kin_a, kin_g : Kinematics
            Motion on the internal grid (J = K * decim instants), delayed by the accelerometer's
            and the gyro's pure delay (the same object when both are 0).

        Returns
        -------
        a : ndarray [K, 3]
            Specific force, m/s^2 (int16 steps when quantised).
        g : ndarray [K, 3]
            Angular rate, rad/s.
        """
        cfg, rng = self.cfg, self.rng
        f_a = specific_force(kin_a, self.r_body_m)
        f_g = f_a if kin_g is kin_a else specific_force(kin_g, self.r_body_m)
        fa = f_a @ self.M_a.T  # f' = M_a f
        wg = kin_g.w @ self.M_g.T + f_g @ self.G.T  # w' = M_g w + G f
        fa = self._filter(fa, "a")
        wg = self._filter(wg, "g")
        fa, wg = fa[:: self.decim], wg[:: self.decim]
        K = len(fa)
        dt = 1.0 / self.rate_hz
        if cfg.noise:
            # b[k] = b[k-1] + sigma_b sqrt(dt) n[k]
            ba = self._b_a + np.cumsum(rng.normal(0.0, self.accel_rw * math.sqrt(dt), (K, 3)), axis=0)
            bg = self._b_g + np.cumsum(rng.normal(0.0, self.gyro_rw * math.sqrt(dt), (K, 3)), axis=0)
            self._b_a, self._b_g = ba[-1], bg[-1]
            fa = fa + self.accel_bias + ba + rng.normal(0.0, self.sigma_a, (K, 3))
            wg = wg + self.gyro_bias + bg + rng.normal(0.0, self.sigma_g, (K, 3))
        else:
            fa = fa + self.accel_bias
            wg = wg + self.gyro_bias
        if cfg.quantize:
            fa = np.clip(np.rint(fa * self.accel_lsb), -32768, 32767) / self.accel_lsb
            wg = np.clip(np.rint(wg * self.gyro_lsb), -32768, 32767) / self.gyro_lsb
        return fa, wg

    def _filter(self, x: np.ndarray, which: str) -> np.ndarray:
        b, a, _ = self.fa if which == "a" else self.fg
        if len(a) == 1:
            return x
        zi = self._zi_a if which == "a" else self._zi_g
        if zi is None:  # start in steady state on the first value (no start-up transient)
            zi = signal.lfilter_zi(b, a)[:, None] * x[0][None, :]
        y, zf = signal.lfilter(b, a, x, axis=0, zi=zi)
        if which == "a":
            self._zi_a = zf
        else:
            self._zi_g = zf
        return y

    def stamp_jitter(self, n: int) -> np.ndarray:
        """Time-stamp errors (s) of ``n`` samples: N(0, sd), clipped to +-3 sd."""
        if self.ts_jitter_s <= 0:
            return np.zeros(n)
        return np.clip(self.rng.normal(0.0, self.ts_jitter_s, n), -3 * self.ts_jitter_s, 3 * self.ts_jitter_s)


def _bw_delay(row: tuple[float, float]) -> tuple[float, float]:
    bw, delay_ms = row
    return bw, delay_ms * 1e-3
