"""Fake runtime cells with plain physics, and a small analytic session generator.

The fakes implement the Runtime cells interface of ``fusiond.core.cells``
(``OrientationCell``, ``PositionModel``, ``CellSet``) without ONNX, so the
fusion core can be tested on its own:

* :class:`FakeOrientationCell` integrates the gyro into Euler-angle
  increments, ``[dyaw, dpitch, droll] = E(pitch, roll) * omega * dt``
  (trapezoid over the last two samples), with pitch and roll read from the
  orientation the caller passes to ``features`` (layout ``ag_up``);
* :class:`FakePositionModel` is velocity-carrying integration of the
  rotated, gravity-compensated specific force (layout ``enu``): the step
  increment ``d_t = d_{t-1} + a_{t-1} dt^2`` (``aux[-1]`` is ``d_{t-1}``).

:func:`synth_session` produces Imu / Dmp / Pos datagram messages of an
analytic trajectory (sinusoidal position and Euler angles), with separate
controller clocks (offset and drift), transmission and network delays, and
options for drops, duplicates, occlusions and clock jumps; the truth is
available as functions of the daemon-clock time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fusiond.core.features import feature_row
from fusiond.core.poses import ypr_to_quat
from fusiond.protocol.messages import Dmp, Imu, Pos
from fusiond.shared import GRAVITY

T0 = 1_700_000_000_000_000  # daemon clock at the session start, us


class FakeOrientationCell:
    """Gyro integration into Euler-angle increments (deg per IMU step)."""

    name = "fake-orientation"
    sha256 = "0" * 64

    def __init__(self, m: int = 4, rate_hz: float = 200.0) -> None:
        self.m = m
        self.dt = 1.0 / rate_hz
        self.calls = 0
        self.batch_sizes: list[int] = []

    def features(self, a, g, q, out=None):
        return feature_row("ag_up", a, g, q, out)

    def predict(self, windows: np.ndarray) -> np.ndarray:
        w = np.asarray(windows, dtype=np.float64)
        assert w.ndim == 3 and w.shape[1] == self.m and w.shape[2] == 9, w.shape
        self.calls += 1
        self.batch_sizes.append(w.shape[0])
        g = 0.5 * (w[:, -1, 3:6] + w[:, -2, 3:6])  # trapezoid over the step
        up = w[:, -1, 6:9]  # R^T e_z = (-sin p, sin r cos p, cos r cos p)
        pitch = np.arcsin(np.clip(-up[:, 0], -1, 1))
        roll = np.arctan2(up[:, 1], up[:, 2])
        sr, cr = np.sin(roll), np.cos(roll)
        gx, gy, gz = g[:, 0], g[:, 1], g[:, 2]
        yaw_rate = (gy * sr + gz * cr) / np.cos(pitch)  # dyaw/dt = (w_y sin r + w_z cos r) / cos p
        pitch_rate = gy * cr - gz * sr  # dpitch/dt = w_y cos r - w_z sin r
        roll_rate = gx + yaw_rate * np.sin(pitch)  # droll/dt = w_x + dyaw/dt sin p
        return (np.stack([yaw_rate, pitch_rate, roll_rate], axis=1) * self.dt * 180.0 / math.pi).astype(np.float32)


class FakePositionModel:
    """Velocity-carrying integration of ENU gravity-free acceleration (mm per IMU step)."""

    name = "fake-position"
    sha256 = "1" * 64

    def __init__(self, m: int = 4, n: int = 4, k: int = 2, gamma: str = "uniform_velocity", rate_hz: float = 200.0):
        self.m, self.n, self.k, self.gamma = m, n, k, gamma
        self.dt = 1.0 / rate_hz
        self.calls = 0
        self.init_calls = 0
        self.last_gamma = None
        self.batch_sizes: list[int] = []

    def features(self, a, g, q, out=None):
        return feature_row("enu", a, g, q, out)

    def predict(self, windows: np.ndarray, aux: np.ndarray) -> np.ndarray:
        w = np.asarray(windows, dtype=np.float64)
        x = np.asarray(aux, dtype=np.float64)
        assert w.shape[1:] == (self.m, 6) and x.shape[1:] == (self.m, 3), (w.shape, x.shape)
        self.calls += 1
        self.batch_sizes.append(w.shape[0])
        acc = w[:, -2, 0:3]  # a at the previous sample: d_t - d_{t-1} = a_{t-1} dt^2
        return (x[:, -1] + acc * self.dt * self.dt * 1000.0).astype(np.float32)

    def initialize(self, windows: np.ndarray, gamma_steps: np.ndarray) -> np.ndarray:
        w = np.asarray(windows, dtype=np.float64)
        gam = np.asarray(gamma_steps, dtype=np.float64)
        N = self.m + self.n - 1
        assert w.shape[1:] == (N, 6) and gam.shape[1:] == (N, 3), (w.shape, gam.shape)
        self.init_calls += 1
        self.last_gamma = gam.copy()
        # Gamma's mean over the y1 interval (entries m-n .. m-1) is the step at its centre c1
        lo, hi = max(self.m - self.n, 0), max(self.m, 1)
        d = gam[:, lo:hi].mean(axis=1)
        c1 = (2 * self.m - 3 - self.n) / 2.0
        steps = np.zeros((w.shape[0], N, 3))
        e0 = max(int(math.ceil(c1)), 0)
        steps[:, e0] = d
        for e in range(e0 + 1, N):
            steps[:, e] = steps[:, e - 1] + w[:, e - 1, 0:3] * self.dt * self.dt * 1000.0
        return steps[:, N - self.m :].astype(np.float32)


@dataclass(frozen=True)
class FakeCellSet:
    orientation: FakeOrientationCell
    position: FakePositionModel


def fake_cells(m: int = 4, n: int = 4, rate_hz: float = 200.0, gamma: str = "uniform_velocity") -> FakeCellSet:
    return FakeCellSet(FakeOrientationCell(m, rate_hz), FakePositionModel(m, n, 2, gamma, rate_hz))


# ----------------------------------------------------------------------------
# analytic motion


@dataclass(frozen=True)
class Motion:
    """p(t) = c + A sin(2 pi f t + phi) per axis (mm); Euler angles likewise (deg)."""

    c: tuple = (0.0, 0.0, 25.0)
    amp: tuple = (20.0, 15.0, 5.0)
    freq: tuple = (0.5, 0.7, 1.1)
    phase: tuple = (0.0, 1.0, 2.0)
    ang0: tuple = (30.0, 8.0, -5.0)  # yaw, pitch, roll offsets, deg
    ang_amp: tuple = (40.0, 5.0, 4.0)
    ang_freq: tuple = (0.3, 0.4, 0.5)
    still: bool = False

    def _s(self, t, amp, f, ph):
        if self.still:
            return 0.0 * np.asarray(t), 0.0 * np.asarray(t), 0.0 * np.asarray(t)
        w = 2 * math.pi * f
        return amp * np.sin(w * t + ph), amp * w * np.cos(w * t + ph), -amp * w * w * np.sin(w * t + ph)

    def position(self, t):
        """(p mm, v mm/s, a mm/s^2) at t seconds since start, arrays [..., 3]."""
        out = [self._s(t, self.amp[i], self.freq[i], self.phase[i]) for i in range(3)]
        p = np.stack([self.c[i] + out[i][0] for i in range(3)], -1)
        v = np.stack([out[i][1] for i in range(3)], -1)
        a = np.stack([out[i][2] for i in range(3)], -1)
        return p, v, a

    def angles(self, t):
        """(ypr deg, ypr rate deg/s)."""
        out = [self._s(t, self.ang_amp[i], self.ang_freq[i], 0.3 * i) for i in range(3)]
        ang = np.stack([self.ang0[i] + out[i][0] for i in range(3)], -1)
        rate = np.stack([out[i][1] for i in range(3)], -1)
        return ang, rate

    def imu(self, t):
        """(specific force m/s^2 body, angular rate rad/s body) at t s."""
        _, _, acc = self.position(t)
        ang, rate = self.angles(t)
        yaw, pitch, roll = np.radians(ang)
        dy, dp, dr = np.radians(rate)
        # body rates of intrinsic Z-Y'-X'' angles
        wx = dr - dy * np.sin(pitch)
        wy = dp * np.cos(roll) + dy * np.cos(pitch) * np.sin(roll)
        wz = -dp * np.sin(roll) + dy * np.cos(pitch) * np.cos(roll)
        q = ypr_to_quat(*ang)
        r = _rot(q)
        f_enu = acc / 1000.0 + np.array([0.0, 0.0, GRAVITY])
        f_body = r.T @ f_enu  # f = R^T (a + g up)
        return tuple(float(x) for x in f_body), (float(wx), float(wy), float(wz))


def _rot(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@dataclass
class SynthSession:
    """Messages in arrival order: ``items`` = [(msg, arrival_us)]; truth by daemon time."""

    items: list
    motion: Motion
    t0_us: int = T0
    imu_times: dict = field(default_factory=dict)  # dev -> {seq: true sample instant us}

    def truth_p(self, t_us) -> np.ndarray:
        return self.motion.position((np.asarray(t_us, dtype=np.float64) - self.t0_us) / 1e6)[0]

    def truth_ypr(self, t_us) -> np.ndarray:
        return self.motion.angles((np.asarray(t_us, dtype=np.float64) - self.t0_us) / 1e6)[0]


def synth_session(
    duration_s: float = 3.0,
    rate_hz: float = 200.0,
    dev: int = 0,
    seed: int = 0,
    motion: Motion = Motion(),
    vision_latency_us: int = 40_000,
    dmp_latency_us: int = 3_000,
    drop_imu: tuple = (),
    duplicate_imu: tuple = (),
    occlude: tuple = (),
    vision_clock_jump: tuple | None = None,
    imu_clock_jump: tuple | None = None,
    t0_us: int = T0,
    start_us: int = 0,
    pos_seq0: int = 0,
    imu_seq0: int = 0,
) -> SynthSession:
    """Simulated controllers for an analytic motion.

    Parameters
    ----------
    drop_imu : IMU seqs (relative to ``imu_seq0``) never sent.
    duplicate_imu : IMU seqs sent twice (the copy 1 ms later).
    occlude : (start_s, end_s) intervals where the stereo sends ``p: nil``.
    vision_clock_jump, imu_clock_jump : (at_s, jump_us): the controller clock
        jumps by ``jump_us`` at ``at_s``.
    start_us : daemon time of the first sample, relative to ``t0_us``.
    """
    rng = np.random.default_rng(seed)
    items = []
    off_i, drift_i = 12_345_678 + dev * 1000, 30e-6
    off_v, drift_v = 98_765_432, -20e-6

    def clk_i(t_us):
        s = t_us - t0_us
        j = imu_clock_jump[1] if imu_clock_jump and s >= imu_clock_jump[0] * 1e6 else 0
        return int(s + off_i + drift_i * s + j)

    def clk_v(t_us):
        s = t_us - t0_us
        j = vision_clock_jump[1] if vision_clock_jump and s >= vision_clock_jump[0] * 1e6 else 0
        return int(s + off_v + drift_v * s + j)

    period = 1e6 / rate_hz
    n = int(duration_s * rate_hz)
    imu_times = {}
    dmp_seq = 0
    dmp_every = max(1, int(round(rate_hz / 100.0)))
    for k in range(n):
        t = t0_us + start_us + int(round(k * period))
        a, g = motion.imu((t - t0_us) / 1e6)
        seq = (imu_seq0 + k) & 0xFFFFFFFF
        imu_times[seq] = t
        ts = clk_i(t)
        arr = t + 300 + int(rng.integers(0, 400))
        if k not in drop_imu:
            msg = Imu(dev, seq, ts, a, g, ts + 200)
            items.append((arr, 0, msg))
            if k in duplicate_imu:
                items.append((arr + 1000, 1, msg))
        if k % dmp_every == 0:
            ypr = motion.angles((t - t0_us) / 1e6)[0]
            q = ypr_to_quat(*ypr)
            ts_d = clk_i(t)
            arr_d = t + dmp_latency_us + 300 + int(rng.integers(0, 400))
            items.append((arr_d, 2, Dmp(dev, dmp_seq, ts_d, q, ts_d + dmp_latency_us)))
            dmp_seq += 1
    # stereo: exposures at 20 Hz, offset from the IMU grid
    nv = int(duration_s * 20)
    for k in range(nv):
        te = t0_us + start_us + 1_700 + k * 50_000
        s = (te - t0_us) / 1e6
        seen = not any(lo <= s < hi for lo, hi in occlude)
        p = tuple(float(x) for x in motion.position(s)[0]) if seen else None
        ts_v = clk_v(te)
        lat = vision_latency_us + int(rng.integers(-5_000, 5_000))
        arr = te + lat + 300 + int(rng.integers(0, 400))
        items.append((arr, 3, Pos(dev, pos_seq0 + k, ts_v, p, ts_v + lat, 0.2 if seen else None, 2 if seen else 0)))
    items.sort(key=lambda e: (e[0], e[1]))
    return SynthSession([(msg, arr) for arr, _, msg in items], motion, t0_us, {dev: imu_times})


def merge(*sessions: SynthSession) -> list:
    """Interleave several sessions' items by arrival."""
    allitems = [it for s in sessions for it in s.items]
    allitems.sort(key=lambda e: e[1])
    return allitems
