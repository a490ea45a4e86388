"""The second MPU-6050's Digital Motion Processor: orientation at 100 Hz.

Model of the quaternion the inertial controller reads at instant ``t`` (its ``ts``)::

    q_dmp(t) = qz(e(t)) * q_true(t - latency) * q_mis * exp(n(t) / 2)

* ``latency``: the DMP's internal filtering and FIFO wait; the packet read at ``t``
  describes the orientation ``latency`` earlier (SENSORS (est.) 5-20 ms).
* ``q_mis``: the DMP chip's mounting misalignment to the raw IMU (which defines the
  body frame), a fixed rotation of 0-3 deg about a random axis.
* ``e(t)``: yaw error about the vertical.  Without a magnetometer the DMP's yaw wanders
  after its start, ``A (1 - exp(-s / tau))`` with ``s`` the time since the DMP started
  (``tau`` = settle time / 3, so ~95 % of ``A`` is reached within the settle time), then
  drifts at ``r``: ``w(s) = A (1 - exp(-s / tau)) + r s``.  The DMP was started
  ``warmup_s`` before the session and the fusion frame's heading was set from it at the
  session start (a calibration), so ``e(t) = w(warmup + t) - w(warmup)``; ``warmup_s = 0``
  is a cold start and shows the whole wander.
* ``n``: white rotation noise, rms ``noise_deg`` per axis.
* Output quantisation as the firmware reads it (``fw::dmp_quaternion``): the FIFO holds
  the components as int32 in Q30 (``round(q 2^30)``), the firmware divides all 32 bits by
  2^30 and renormalises (:func:`q30_read`; the datagram then carries float32).  The
  reading of i2cdevlib's MotionApps 2.0 ``dmpGetQuaternion(Quaternion*)``, the high 16
  bits over 16384 (:func:`hi16_read`), is what the simulator did before the firmware used
  the full words; ``DmpConfig.reading = "hi16"`` brings it back.
  The quaternion's sign is kept continuous in time, as the DMP's own state is.
"""

from __future__ import annotations

import math

import numpy as np

from fusiond.sim.config import DmpConfig

DEG = math.pi / 180.0


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p * q`` of (w, x, y, z) quaternions, broadcasting over leading axes."""
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([pw * qw - px * qx - py * qy - pz * qz,
                     pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw], axis=-1)


def quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Quaternion of rotation vectors ``v`` (rad), [..., 3] -> [..., 4]."""
    ang = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * ang
    s = np.where(ang > 1e-12, np.sin(half) / np.where(ang > 1e-12, ang, 1.0), 0.5)  # sin(|v|/2)/|v| -> 1/2
    return np.concatenate([np.cos(half), v * s], axis=-1)


def q30_words(q: np.ndarray) -> np.ndarray:
    """The DMP's FIFO words of quaternions ``q`` [..., 4]: int32 Q30, ``round(q 2^30)`` saturated."""
    return np.clip(np.rint(q * 2.0**30), -(2.0**31), 2.0**31 - 1).astype(np.int64)


def q30_read(q: np.ndarray) -> np.ndarray:
    """The firmware's reading of the DMP's quaternion (``fw::dmp_quaternion``): all 32 bits.

    ``v = int32(q 2^30) / 2^30``, then ``v / |v|`` (the firmware renormalises; a packet far
    from unit norm is rejected there, which a simulated one never is).  The error against
    ``q`` is below 1e-9 per component.
    """
    v = q30_words(q).astype(np.float64) / 2.0**30
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def hi16_read(q: np.ndarray) -> np.ndarray:
    """i2cdevlib's MotionApps 2.0 reading: ``(int32(q 2^30) >> 16) / 16384`` (truncates by up to 6e-5)."""
    return (q30_words(q) >> 16).astype(np.float64) / 16384.0


class Dmp:
    """One DMP with its drawn errors.

    Parameters
    ----------
    cfg : DmpConfig
        Parameters and ranges.
    rng : numpy.random.Generator
        Draws the session's parameters here, then every noise sample.
    randomize : bool
        Draw from the ranges (else nominal).
    """

    def __init__(self, cfg: DmpConfig, rng: np.random.Generator, randomize: bool) -> None:
        self.cfg, self.rng = cfg, rng
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        mis = cfg.misalignment_deg.draw(rng, randomize)
        self.q_mis = quat_from_rotvec(axis * mis * DEG)
        self.latency_s = cfg.latency_ms.draw(rng, randomize) * 1e-3
        self.noise_rad = cfg.noise_deg.draw(rng, randomize) * DEG if cfg.noise else 0.0
        sign = 1.0 if rng.random() < 0.5 else -1.0
        self.wander_deg = sign * cfg.yaw_wander_deg.draw(rng, randomize)
        self.tau_s = cfg.yaw_settle_s.draw(rng, randomize) / 3.0
        sign = 1.0 if rng.random() < 0.5 else -1.0
        self.drift_deg_s = sign * cfg.yaw_drift_deg_min.draw(rng, randomize) / 60.0
        self.read_delay_s = cfg.read_delay_us.draw(rng, randomize) * 1e-6
        self._last = None
        self.params = {"misalignment_deg": mis, "misalignment_axis": axis.tolist(), "q_mis": self.q_mis.tolist(),
                       "latency_ms": self.latency_s * 1e3, "noise_deg": self.noise_rad / DEG,
                       "yaw_wander_deg": self.wander_deg, "yaw_tau_s": self.tau_s,
                       "yaw_drift_deg_min": self.drift_deg_s * 60.0, "warmup_s": cfg.warmup_s,
                       "read_delay_us": self.read_delay_s * 1e6}

    def yaw_error_deg(self, t: np.ndarray) -> np.ndarray:
        """Yaw error ``e(t)`` (deg) at session times ``t`` (s)."""
        def w(s):
            if self.tau_s > 0:
                return self.wander_deg * (1.0 - np.exp(-s / self.tau_s)) + self.drift_deg_s * s  # A(1-e^{-s/tau}) + r s
            return self.wander_deg + self.drift_deg_s * s
        W = self.cfg.warmup_s
        return w(W + np.asarray(t, dtype=float)) - w(W)

    def read(self, t: np.ndarray, q_true_delayed: np.ndarray) -> np.ndarray:
        """Quaternions (w, x, y, z) read at session times ``t`` (s).

        Parameters
        ----------
        t : ndarray [K]
            Read instants, s since the session start.
        q_true_delayed : ndarray [K, 4]
            True orientation at ``t - latency_s``.
        """
        half = 0.5 * self.yaw_error_deg(t) * DEG
        qz = np.stack([np.cos(half), np.zeros_like(half), np.zeros_like(half), np.sin(half)], axis=-1)
        q = quat_mul(qz, quat_mul(q_true_delayed, self.q_mis))
        if self.noise_rad > 0:
            q = quat_mul(q, quat_from_rotvec(self.rng.normal(0.0, self.noise_rad, (len(t), 3))))
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        # continuous sign: s_k = s_{k-1} sign(q_k . q_{k-1})
        prev = np.concatenate([[self._last if self._last is not None else (q[0] if q[0, 0] >= 0 else -q[0])], q[:-1]])
        flips = np.sign(np.einsum("ki,ki->k", q, prev))
        flips[flips == 0] = 1.0
        q = q * np.cumprod(flips)[:, None]
        self._last = q[-1].copy()
        if self.cfg.quantize:
            q = hi16_read(q) if self.cfg.reading == "hi16" else q30_read(q)
        return q
