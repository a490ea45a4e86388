"""One stylus's tracker: the paper's four-case IMU tick, fixes placed by sample time.

A :class:`Tracker` owns everything about one stylus ``dev``: a clock aligner
per source (imu, dmp, pos), the rolling feature windows of the two cells, the
position cell's auxiliary window, the pose, a short :class:`TickHistory`
and counters.  It is driven by :class:`fusiond.core.fusion.Fusion`, which
also batches the cell calls of several styluses; the tracker exposes its tick
in three stages for that (``begin`` -> ``orient`` -> ``finish``, with the
cell predictions made between them by the caller).

States
------
``initializing``
    Until there are ``init_min_pos_fixes`` valid position fixes (default 2:
    Gamma needs an increment) and an orientation fix, the newest of each at most
    ``init_max_fix_age_s`` older than the newest IMU sample, and N = m + n - 1
    consecutive IMU samples (m, n of the position model; at least the
    orientation cell's m).  Then the orientation at each of those samples is
    interpolated from the recent DMP fixes (yaw unwrapped), the feature rows
    are computed, Gamma's per-step increments come from the recent stereo fixes
    (``y_prev``: the increments over the two n-step intervals before the
    window's last n steps, linearly interpolated / extrapolated between fixes),
    and the whole PCasLSTM runs once (``PositionModel.initialize``) to fill the
    last unit's auxiliary window, as the paper prescribes.  The initial pose is
    the newest DMP orientation and the newest stereo position extrapolated to
    the tick with the velocity between the two newest fixes; it is published
    with ``m = 3`` (set from measurements).  Ticks before that publish nothing.
``tracking``
    Per IMU tick, the four cases (counted in the status):

    * only IMU: predict both increments; pose = previous pose + increments;
    * a position fix for this tick: predict the orientation increment only,
      take the fixed position;
    * an orientation fix for this tick: predict the position increment only,
      take the fixed orientation;
    * both: take both, predict nothing.

    Orientation increments are ``[dyaw, dpitch, droll]`` deg added in Euler
    angles (yaw kept unwrapped internally, wrapped to [-180, 180) for output;
    the output quaternion is built from the Euler angles).
``degraded``
    As tracking, when no valid stereo fix (``vision``) or no DMP fix
    (``dmp``) has been sampled for more than ``degraded_after_s`` before the
    tick; the tracker keeps predicting from the IMU and says why in
    ``status()["degraded"]``.

Fixes and sample time
---------------------
Every message is placed at its ``ts`` mapped onto the daemon clock by its
source's :class:`~fusiond.core.clock.ClockAligner` (fed ``tx`` when present,
else ``ts``, with the arrival).  With ``tol`` = half the measured IMU period:

* a fix more than ``tol`` after the newest processed tick is *pending*; the
  tick within ``tol`` of it takes it (one of the cases above); a pending fix
  that a tick overtakes by more than ``tol`` (after an IMU gap) is placed
  like a late fix once that tick is done;
* a fix for an instant at or before the newest tick (the usual case for
  vision) is *late*: it re-anchors the track at its instant, interpolating
  between the two ticks around it, and the stored increments since are
  re-applied (:meth:`TickHistory.reanchor`: a constant shift; no cell
  re-runs), so the very next pose benefits; fixes older than the history are
  dropped and counted (``fix_too_old``).  Out-of-order fixes are placed by
  time the same way, and stop at ticks a newer fix already anchored.
* With ``FusionConfig.rewind = False`` every fix is applied on arrival
  instead (the current pose is set to it, whatever its sample time), so a
  benchmark can measure what placing by sample time gains.

Pose flags ``m``: bit 1 (:data:`~fusiond.protocol.M_POS`) is set on a pose
when its position comes from a stereo fix not yet reflected in the previous
pose of this stylus: a fix taken at this tick, or a late fix re-anchored
since the previous pose (the first pose after the rewind carries the flag).
Bit 2 (:data:`~fusiond.protocol.M_ORI`) likewise for DMP fixes.

Deviations from the paper (defaults; ``FusionConfig.paper()`` turns them off)
----------------------------------------------------------------------------
Measured with ``bench/accuracy.py`` (60 s unseen simulated sessions, stereo
latency 35 ms, occlusions on, medians of seeds 2000-2004; docs/LEARNING.md
has the full tables).  The four cases, their counts and the ``m`` flags are
unchanged: a fix still makes its tick (or, late, the next pose) a
``pos_fix`` / ``ori_fix`` pose; what changes is how the state around it is
re-estimated.

* ``reinit_on_fix`` (position): the paper initialises PCasLSTM once and lets
  the last unit run on its own outputs.  Self-fed for a whole session its
  velocity-like auxiliary state wanders: position MAE 5.35 mm against 0.60 mm
  for holding the newest fix (0.56 mm with all the defaults below).  Every stereo fix placed by sample time now
  re-runs the whole cascade (``initialize``, ~0.3 ms, 20 times a second) on
  the last N feature rows with Gamma from the fixes, replaces the auxiliary
  window and the increments of the ticks since the fix
  (:meth:`Tracker._refresh`); the self-fed stretch is then at most one fix
  interval, which is what ``train.py``'s self-fed metric measures.
* ``gamma_smooth_s`` (position): Gamma's ``y_prev`` from a quadratic least
  squares fit through the fixes of the last 0.4 s, not lines between two
  fixes: stereo noise (0.14 mm MAE per fix) and 6-12 Hz tremor aliased by
  the 20 Hz camera make two-fix increments a poor velocity; the training
  labels were a smoothing spline too.
* ``velocity_bias_gain`` (position): an integral correction of the
  re-estimated increments by the fix innovations.  A per-device
  accelerometer bias (+-10 mg after calibration) integrates over the
  cascade's 95 ms window into a steady velocity error (z drift of -11 mm/s
  on seed 2000, signed error -0.85 mm 85 ms after a fix; 0.0 with it).
* ``coast_tau_s`` / ``coast_after_s`` (position): 80 ms after the newest
  stereo fix the auxiliary window decays with a 10 ms time constant, so an
  occlusion (0.1-2 s) coasts to rest instead of integrating a drifting
  velocity (seed 2000 error during occlusions 21-38 mm -> 3-6 mm).
* ``dmp_lag_estimate`` (orientation): the DMP's 5-20 ms latency differs per
  device; :class:`DmpLagEstimator` finds it online (within ~0.3 ms of the
  simulator's, relative to the gyro) and each DMP fix is placed at its stamp
  minus that lag minus the gyro's filter delay (``gyro_delay_ms``, 4.8 ms).
  The shipped orientation cell is trained on labels moved the same way
  (tools/train_shipped.py), so it predicts the increment at the motion's
  instant: its test MAE against the truth per 10 ms went 0.022 -> 0.005 deg.
* ``adaptive_fix_gain`` (position): late stereo fixes are blended per axis
  with ``K = 1 - R / S`` (:meth:`Tracker._fix_gain`), the Kalman gain of a fix
  of measured noise ``R`` against the track; median 0.561 -> 0.557 mm, seed
  2003 (0.56 mm stereo noise) 1.127 -> 1.057 mm.
* ``defer_fix_work`` (timing, both): a DMP datagram, and the cascade refresh
  a stereo fix triggers, are queued in :attr:`Tracker.work` and run in
  :meth:`Tracker.settle` once the next IMU datagram has been ingested (the
  daemon settles after publishing; a batch settles at the start of the next
  IMU datagram), so they never sit between an IMU arrival and its pose.  The
  stereo fix itself re-anchors the track at once.  Live lat p99 1.4 ->
  0.64 ms; position MAE +0.005 mm.
* Tried and left off (measured no better): a fixed ``pos_fix_gain`` (seeds
  2000-2004, adaptive off: 1.0 0.561 mm, 0.8 0.551, 0.6 0.568; the adaptive
  gain, 0.557, is within that spread and follows each device's noise), the
  ``velocity_feedback`` ramp alone (1.16-1.44 mm), ``selffed_bias_gain``
  (removes the self-fed z bias but raises the MAE 0.59 -> 0.59-0.64 mm),
  ``refresh_every`` 3 or 5 (0.558 / 0.553 mm against 0.557, 1.2-1.6x the CPU).

IMU stream rules
----------------
``seq`` (uint32, wrapping) decides: the same ``seq`` as the newest sample is
a duplicate (dropped, ``imu_duplicate``); a sample up to
``restart_seq_back`` behind is late (dropped, ``imu_out_of_order``); further
behind means the sender restarted (re-initialise).  A gap of ``missing``
samples (seq step ``missing + 1``) with ``missing <= max_bridge_samples`` is
bridged: the missing samples are linearly interpolated between their
neighbours (a, g and time) and run as internal ticks (their increments are
applied; they publish no pose); a longer gap, or no IMU datagram for
``imu_timeout_s`` of arrival time, re-initialises (windows and history
cleared, fixes kept).  The tick time is the mapped ``ts``, unless it departs
from the previous tick + seq step * period by more than ``time_jump_us``
(a sender clock jump the aligner has not yet re-converged on): then the
expected time is used (``imu_time_fixups``), for at most ~1.5 s in a row.
"""

from __future__ import annotations

import bisect
import inspect
import math
from dataclasses import dataclass

import numpy as np

from fusiond.core.clock import ClockAligner
from fusiond.core.history import APPLIED, TOO_OLD, TickHistory
from fusiond.protocol import M_ORI, M_POS, quat_to_ypr_deg

__all__ = ["Tracker", "PoseEstimate", "ypr_to_quat", "INITIALIZING", "TRACKING", "DEGRADED", "CASES"]

INITIALIZING = "initializing"
TRACKING = "tracking"
DEGRADED = "degraded"

CASES = ("imu_only", "pos_fix", "ori_fix", "both")

# begin() results
NONE = 0  # nothing more to do for this datagram
TICK = 1  # a tick is in progress: call orient() then finish()

_DEG = 180.0 / math.pi
_RAD = math.pi / 180.0
_U32 = 0xFFFFFFFF
_HALF_U32 = 1 << 31
_PERIOD_MEAN_N = 20  # IMU steps averaged for the first period estimate; an EMA follows
_FIX_KEEP = 12  # recent valid fixes kept per kind (for Gamma and initialisation)
_SEQ_KEEP = 16  # recent fix seqs kept per source (duplicate detection)


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    """One fused pose, produced per processed IMU tick (re-exported by :mod:`fusiond.core.fusion`).

    Attributes
    ----------
    dev : int
        Stylus id.
    imu_seq : int
        ``seq`` of the IMU datagram of this tick.
    ts_us : int
        The IMU sample instant on the daemon clock (UNIX epoch), us.
    p : tuple of 3 float
        Tip position, mm, ENU fusion frame.
    q : tuple of 4 float
        Orientation (w, x, y, z), body -> ENU.
    ypr : tuple of 3 float
        ``[yaw, pitch, roll]`` deg, intrinsic Z-Y'-X'', yaw in [-180, 180).
    m : int
        Flags: :data:`~fusiond.protocol.M_POS` (1) position from a stereo fix
        at this tick, :data:`~fusiond.protocol.M_ORI` (2) orientation from a
        DMP fix (see the module docstring for late fixes).
    arrival_us : int
        Arrival of the IMU datagram on the daemon clock, us.
    """

    dev: int
    imu_seq: int
    ts_us: int
    p: tuple[float, float, float]
    q: tuple[float, float, float, float]
    ypr: tuple[float, float, float]
    m: int
    arrival_us: int


def ypr_to_quat(yaw: float, pitch: float, roll: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of intrinsic Z-Y'-X'' Euler angles in degrees.

    q = q_z(yaw) * q_y(pitch) * q_x(roll), the inverse of
    :func:`fusiond.protocol.quat_to_ypr_deg`.
    """
    hy, hp, hr = 0.5 * yaw * _RAD, 0.5 * pitch * _RAD, 0.5 * roll * _RAD
    cy, sy = math.cos(hy), math.sin(hy)
    cp, sp = math.cos(hp), math.sin(hp)
    cr, sr = math.cos(hr), math.sin(hr)
    return (
        cr * cp * cy + sr * sp * sy,  # w
        sr * cp * cy - cr * sp * sy,  # x
        cr * sp * cy + sr * cp * sy,  # y
        cr * cp * sy - sr * sp * cy,  # z
    )


def _wrap180(x: float) -> float:
    """Angle in degrees wrapped into [-180, 180)."""
    return (x + 180.0) % 360.0 - 180.0


def _accepts_out(fn) -> bool:
    try:
        return "out" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


class _Ring:
    """Rolling window of the last ``size`` rows, contiguous without copying.

    Each row is written twice (at ``i`` and ``i + size``) so that the window,
    oldest row first, is always the contiguous slice ``buf[pos:pos + size]``.
    """

    __slots__ = ("size", "buf", "pos", "count")

    def __init__(self, size: int, width: int) -> None:
        self.size = size
        self.buf = np.zeros((2 * size, width), dtype=np.float32)
        self.pos = 0
        self.count = 0

    def push(self, row) -> None:
        p = self.pos
        self.buf[p] = row
        self.buf[p + self.size] = row
        self.pos = p + 1 if p + 1 < self.size else 0
        self.count += 1

    def fill(self, rows: np.ndarray) -> None:
        """Replace the content by the last ``size`` of ``rows`` (oldest first)."""
        rows = rows[-self.size :]
        k = rows.shape[0]
        self.buf[self.size - k : self.size] = rows
        self.buf[2 * self.size - k :] = rows
        self.pos = 0
        self.count = k

    def window(self) -> np.ndarray:
        return self.buf[self.pos : self.pos + self.size]

    def last(self) -> np.ndarray:
        return self.buf[self.pos + self.size - 1]


class _Fixes:
    """The newest few valid fixes of one kind, sorted by sample time."""

    __slots__ = ("t", "v")

    def __init__(self) -> None:
        self.t: list[int] = []
        self.v: list[np.ndarray] = []

    def add(self, t: int, v: np.ndarray) -> None:
        i = bisect.bisect_right(self.t, t)
        self.t.insert(i, t)
        self.v.insert(i, v)
        if len(self.t) > _FIX_KEEP:
            del self.t[0], self.v[0]

    def smooth_at(self, ts, span_us: float, deg: int = 2, resid: np.ndarray | None = None) -> np.ndarray | None:
        """Least-squares polynomial (degree ``deg``) through the fixes of the last ``span_us``, at ``ts`` [K, 3].

        None when fewer than ``deg + 2`` fixes lie in the span (fall back to :meth:`at`).  With ``resid``
        ([3], written in place), also the residual variance of the fit per axis (NaN without spare points).
        """
        t = self.t
        if len(t) < deg + 2:
            return None
        t_new = t[-1]
        i = bisect.bisect_left(t, t_new - span_us)
        if len(t) - i < deg + 2:
            return None
        x = (np.asarray(t[i:], dtype=np.float64) - t_new) * 1e-6  # s, newest fix at 0
        y = np.stack(self.v[i:])
        X = np.vander(x, deg + 1)
        coef = np.linalg.solve(X.T @ X, X.T @ y)  # normal equations of min sum |p(x_i) - y_i|^2, [deg+1, 3]
        xs = (np.asarray(ts, dtype=np.float64) - t_new) * 1e-6
        if resid is not None:
            fit = X @ coef
            dof = len(x) - deg - 1
            if dof > 0:
                resid[:] = ((y - fit) ** 2).sum(axis=0) / dof  # unbiased residual variance per axis
            else:
                resid[:] = np.nan
        return np.vander(xs, deg + 1) @ coef

    def newest_t(self) -> int | None:
        return self.t[-1] if self.t else None

    def at(self, t: float) -> np.ndarray:
        """Linear interpolation between fixes; linear extrapolation beyond the two end fixes."""
        ts, vs = self.t, self.v
        if len(ts) == 1:
            return vs[0].copy()
        i = bisect.bisect_right(ts, t)
        i = min(max(i, 1), len(ts) - 1)
        t0, t1 = ts[i - 1], ts[i]
        if t1 == t0:
            return vs[i].copy()
        alpha = (t - t0) / (t1 - t0)
        return vs[i - 1] + alpha * (vs[i] - vs[i - 1])  # v(t) = v0 + (t - t0)/(t1 - t0) (v1 - v0)


class DmpLagEstimator:
    """Online estimate of the DMP's time lag behind the raw gyroscope, by matching rotations.

    The DMP quaternion stamped ``t`` describes the orientation some 5-20 ms
    earlier (its filtering and FIFO wait), a lag that differs per device and
    that nothing in one session's messages states.  The raw gyroscope is
    integrated per IMU tick, ``G(t) = sum g dt`` (rad, body frame); for every
    ``baseline``-th DMP fix the body-frame rotation since the fix ``baseline``
    fixes before, ``r = rotvec(q_0^-1 q_1)``, is compared with the gyro
    rotation over the same interval moved back by each candidate lag ``L``,

        S(L) <- forget * S(L) + |r - (G(t_1 - L) - G(t_0 - L))|^2

    and the lag is the minimiser of ``S`` (parabolic refinement between the
    1 ms candidates); the interval compared ends two DMP fixes back, so
    the gyro is known past it for every candidate.  The mounting misalignment of the two chips rotates ``r``
    by at most a few degrees and a gyro bias adds the same offset to every
    candidate, so neither moves the minimum.  The lag is relative to the raw
    gyro samples (which themselves lag the motion by their low-pass filter).

    Parameters
    ----------
    lo_us, hi_us, step_us : int
        Candidate lags, us.
    baseline : int
        DMP fixes per compared interval.
    keep : int
        Gyro integral samples kept (ticks).
    forget : float
        Exponential forgetting of ``S`` per compared interval.
    min_updates : int
        Intervals before the estimate is used (``lag_us`` is ``prior_us`` until then).
    prior_us : float
        Lag used before the estimate is ready, us.
    """

    __slots__ = ("cands", "S", "updates", "t", "G", "pos", "size", "count", "gx", "gy", "gz", "t_prev",
                 "g_prev", "fixes", "baseline", "forget", "min_updates", "lag_us", "_since")

    def __init__(self, lo_us: int = -5000, hi_us: int = 30000, step_us: int = 1000, baseline: int = 5,
                 keep: int = 128, forget: float = 0.998, min_updates: int = 40, prior_us: float = 0.0) -> None:
        self.cands = np.arange(lo_us, hi_us + 1, step_us, dtype=np.float64)
        self.S = np.zeros(self.cands.size)
        self.updates = 0
        self.size = keep
        self.t = np.zeros(2 * keep)
        self.G = np.zeros((3, 2 * keep))
        self.pos = 0
        self.count = 0
        self.gx = self.gy = self.gz = 0.0
        self.t_prev: int | None = None
        self.g_prev = (0.0, 0.0, 0.0)
        self.fixes: list = []
        self.baseline = baseline
        self.forget = forget
        self.min_updates = min_updates
        self.lag_us = float(prior_us)
        self._since = 0

    @property
    def ready(self) -> bool:
        """True once ``min_updates`` intervals were compared."""
        return self.updates >= self.min_updates

    def gyro(self, t_us: int, g) -> None:
        """One IMU tick: integrate the gyro (trapezoid), rad, and store ``G(t)``."""
        if self.t_prev is not None:
            dt = (t_us - self.t_prev) * 1e-6
            if dt <= 0:
                return
            gp = self.g_prev
            h = 0.5 * dt
            self.gx += h * (gp[0] + g[0])  # G += (g_prev + g) dt / 2
            self.gy += h * (gp[1] + g[1])
            self.gz += h * (gp[2] + g[2])
        self.t_prev = t_us
        self.g_prev = (g[0], g[1], g[2])
        p, k = self.pos, self.size
        for i in (p, p + k):
            self.t[i] = t_us
            self.G[0, i] = self.gx
            self.G[1, i] = self.gy
            self.G[2, i] = self.gz
        self.pos = p + 1 if p + 1 < k else 0
        self.count += 1

    def dmp(self, t_us: int, q) -> None:
        """One DMP fix (sample instant ``t_us`` on the daemon clock, ``q`` wxyz); may update ``lag_us``."""
        fx = self.fixes
        if fx and t_us <= fx[-1][0]:
            return  # out of order: ignored
        fx.append((t_us, q))
        if len(fx) > self.baseline + 3:
            del fx[0]
        self._since += 1
        # once settled (500 intervals, ~25 s), compare every 4th interval only: a quarter of the cost
        every = self.baseline if self.updates < 500 else 4 * self.baseline
        if len(fx) <= self.baseline + 2 or self._since < every or self.count < self.size:
            return
        self._since = 0
        # the interval ends two fixes back: the gyro has then been seen up past t1 - lo_us
        (t0, q0), (t1, q1) = fx[0], fx[-3]
        w0, x0, y0, z0 = q0
        w1, x1, y1, z1 = q1
        # q_rel = conj(q0) q1
        w = w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1
        x = w0 * x1 - x0 * w1 - y0 * z1 + z0 * y1
        y = w0 * y1 + x0 * z1 - y0 * w1 - z0 * x1
        z = w0 * z1 - x0 * y1 + y0 * x1 - z0 * w1
        if w < 0:
            w, x, y, z = -w, -x, -y, -z
        sn = math.sqrt(x * x + y * y + z * z)
        f = 2.0 * math.atan2(sn, w) / sn if sn > 1e-12 else 2.0  # rotvec = 2 atan2(|v|, w) v / |v|
        r = np.array((f * x, f * y, f * z))
        tw = self.t[self.pos : self.pos + self.size]
        a, b = t0 - self.cands, t1 - self.cands
        if a[-1] < tw[0] or b[0] > tw[-1]:
            return  # the gyro history does not cover the interval
        d = np.empty((3, self.cands.size))
        for c in range(3):
            gw = self.G[c, self.pos : self.pos + self.size]
            d[c] = np.interp(b, tw, gw) - np.interp(a, tw, gw)  # G(t1 - L) - G(t0 - L)
        self.S = self.forget * self.S + ((r[:, None] - d) ** 2).sum(axis=0)
        self.updates += 1
        if self.updates >= self.min_updates:
            j = int(np.argmin(self.S))
            lag = self.cands[j]
            if 0 < j < self.cands.size - 1:
                s0, s1, s2 = self.S[j - 1], self.S[j], self.S[j + 1]
                den = s0 - 2.0 * s1 + s2
                if den > 0:
                    lag += 0.5 * (s0 - s2) / den * (self.cands[1] - self.cands[0])  # parabola vertex
            self.lag_us = float(lag)


class Tracker:
    """Tracker of one stylus (see the module docstring for the rules).

    Parameters
    ----------
    dev : int
        Stylus id.
    config : FusionConfig
        The fusion configuration (passed whole).
    cells : CellSet
        ``orientation`` (OrientationCell) and ``position`` (PositionModel).
    gamma_fn : callable
        ``gamma_steps(kind, y_prev [B, 2, 3], n, N, rng) -> [B, N, 3]``.
    clock_config : ClockConfig
        For the three clock aligners.
    """

    def __init__(self, dev: int, config, cells, gamma_fn, clock_config) -> None:
        self.dev = dev
        self.cfg = config
        self._ocell = cells.orientation
        self._pcell = cells.position
        self._gamma_fn = gamma_fn
        self.m_o = int(self._ocell.m)
        self.m_p = int(self._pcell.m)
        self.n_p = int(self._pcell.n)
        self.N = self.m_p + self.n_p - 1
        self.n_raw = max(self.N, self.m_o)
        self.clk_imu = ClockAligner(clock_config)
        self.clk_dmp = ClockAligner(clock_config)
        self.clk_pos = ClockAligner(clock_config)
        self._rng = np.random.default_rng(config.seed + dev)

        probe = ((0.0, 0.0, 9.80665), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
        f_o = int(np.asarray(self._ocell.features(*probe)).shape[-1])
        f_p = int(np.asarray(self._pcell.features(*probe)).shape[-1])
        self._o_out = _accepts_out(self._ocell.features)
        self._p_out = _accepts_out(self._pcell.features)
        self._orow = np.zeros(f_o, dtype=np.float32)
        self._prow = np.zeros(f_p, dtype=np.float32)
        self.o_ring = _Ring(self.m_o, f_o)
        self.p_ring = _Ring(self.m_p, f_p)
        self.pN_ring = _Ring(self.N, f_p)  # the last N position feature rows, for re-initialising on fixes
        self.aux = _Ring(self.m_p, 3)
        # raw samples while initializing: t, a, g
        self._raw_t = np.zeros(self.n_raw, dtype=np.int64)
        self._raw_ag = np.zeros((self.n_raw, 6), dtype=np.float64)
        self._raw_count = 0

        rate = float(config.max_imu_rate_hz)
        self.history = TickHistory(max(4, int(math.ceil(config.history_s * rate)) + 2))
        self._degraded_us = int(config.degraded_after_s * 1e6)
        self._init_age_us = int(config.init_max_fix_age_s * 1e6)
        self._init_min_fixes = min(int(config.init_min_pos_fixes), _FIX_KEEP)
        self._timeout_us = int(config.imu_timeout_s * 1e6)
        self._future_us = int(config.max_future_s * 1e6)
        self._jump_us = int(config.time_jump_us)
        self._rewind = bool(config.rewind)
        self._vgain = float(config.velocity_feedback)
        self._alpha = float(config.pos_fix_gain)
        self._adaptive = bool(config.adaptive_fix_gain)
        self._kmin = float(config.fix_gain_min)
        self._ema = 1.0 / float(config.fix_noise_fixes)
        self._R = np.zeros(3)  # mm^2, stereo fix noise variance per axis (running)
        self._S = np.zeros(3)  # mm^2, innovation variance per axis (running)
        self._n_innov = 0
        self._resid = np.zeros(3)
        tau = float(config.coast_tau_s)
        # aux rows decay by exp(-D / tau) per tick while vision is absent (D the nominal IMU period)
        self._coast_k = math.exp(-1.0 / (tau * float(config.nominal_imu_rate_hz))) if tau > 0 else 1.0
        self._coast_after_us = int(config.coast_after_s * 1e6)
        self._reinit_fix = bool(config.reinit_on_fix)
        self._smooth_us = float(config.gamma_smooth_s) * 1e6
        self._bgain = float(config.velocity_bias_gain)
        self.lag = DmpLagEstimator(prior_us=config.dmp_lag_prior_ms * 1e3) if config.dmp_lag_estimate else None
        self._gdelay_us = float(config.gyro_delay_ms) * 1e3
        self._vcorr = np.zeros(3)  # mm per IMU step added to the refreshed increments
        self._sgain = float(config.selffed_bias_gain) if self._reinit_fix else 0.0
        self._vself = np.zeros(3, dtype=np.float32)  # mm per IMU step added to the self-fed increments
        self._since_refresh = 0
        self._ticks_selffed = 0
        self._t_refresh: int | None = None
        self._every = int(config.refresh_every) if self._reinit_fix else 0
        self._defer = bool(config.defer_fix_work)
        # deferred fix work (defer_fix_work): [due_after, kind, a, b], kind 0 a cascade refresh for
        # the fix at a (us), kind 1 a DMP datagram a arrived at b; due once imu_packets > due_after
        self.work: list[list] = []
        self._t_fix_p: int | None = None  # sample instant of the previous position fix applied
        self._yprev = np.zeros((1, 2, 3), dtype=np.float32)

        self.state = INITIALIZING
        self.degraded: tuple[str, ...] = ()
        self.p = np.zeros(3)  # mm, ENU
        self.ypr = np.zeros(3)  # deg, yaw unwrapped
        self.q = (1.0, 0.0, 0.0, 0.0)
        self._dypr_last = np.zeros(3)
        self._flag = 0  # fix flags owed to the next pose (late fixes re-anchored)

        self._seq: int | None = None
        self._ts_last: int | None = None  # sender ts of the previous IMU sample, us
        self._t_last: int | None = None  # newest processed IMU sample instant (daemon clock, us)
        self._arr_last: int | None = None
        self._period = 1e6 / float(config.nominal_imu_rate_hz)  # us, measured EMA
        self._period_n = 0
        self._fixups_run = 0
        self._max_fixups = int(1.5 * rate)
        self._a_last = (0.0, 0.0, 0.0)
        self._g_last = (0.0, 0.0, 0.0)

        self.pos_fixes = _Fixes()
        self.ori_fixes = _Fixes()
        self._pend: tuple[list, list] = ([], [])  # pending fixes (t, value) per kind, sorted by t
        self._late: list = []  # (kind, t, value) overtaken pending fixes to place after the tick
        self._recent_seq = {"dmp": [], "pos": []}
        self.last_t = {"imu": None, "dmp": None, "pos": None}  # newest sample instant per source

        # tick in progress
        self._t_cur = 0
        self._seq_cur = 0
        self._arr_cur = 0
        self._a = self._a_last
        self._g = self._g_last
        self._take = [None, None]
        self.need_o = False
        self.need_p = False
        self._publish = True

        self.counts = {
            "ticks": 0,
            "poses": 0,
            "imu_packets": 0,
            "dmp_packets": 0,
            "pos_packets": 0,
            "imu_duplicate": 0,
            "imu_out_of_order": 0,
            "imu_missing": 0,
            "imu_bridged": 0,
            "imu_time_fixups": 0,
            "dmp_duplicate": 0,
            "pos_duplicate": 0,
            "pos_nil": 0,
            "fix_too_old": 0,
            "fix_too_far_ahead": 0,
            "rewinds_pos": 0,
            "rewinds_ori": 0,
            "reinitializations": 0,
            "initializations": 0,
            "refreshes": 0,
        }
        self.cases = dict.fromkeys(CASES, 0)

    # ------------------------------------------------------------------
    # properties used by Fusion

    @property
    def imu_period_us(self) -> float | None:
        """The IMU period measured from the stream, us (None until its first running mean is complete)."""
        return self._period if self._period_n >= _PERIOD_MEAN_N else None

    @property
    def tol_us(self) -> float:
        """Fix-to-tick matching tolerance: half the measured IMU period, us."""
        return 0.5 * self._period

    def o_window(self) -> np.ndarray:
        """Orientation cell input ``[m_o, F_o]`` (view)."""
        return self.o_ring.window()

    def p_window(self) -> np.ndarray:
        """Position cell input ``[m_p, F_p]`` (view)."""
        return self.p_ring.window()

    def aux_window(self) -> np.ndarray:
        """Position cell auxiliary input ``[m_p, 3]`` (view)."""
        return self.aux.window()

    # ------------------------------------------------------------------
    # fixes

    def _dup(self, source: str, seq: int) -> bool:
        recent = self._recent_seq[source]
        if seq in recent:
            return True
        recent.append(seq)
        if len(recent) > _SEQ_KEEP:
            del recent[0]
        return False

    def on_dmp(self, msg, arrival_us: int) -> None:
        """Ingest one DMP orientation (an orientation fix); with ``defer_fix_work``, after the next pose."""
        if self._defer:
            self._defer_work(1, msg, arrival_us)
        else:
            self._on_dmp(msg, arrival_us)

    def _on_dmp(self, msg, arrival_us: int) -> None:
        c = self.counts
        c["dmp_packets"] += 1
        clk = self.clk_dmp
        clk.update(msg.ts if msg.tx is None else msg.tx, arrival_us)
        if self._dup("dmp", msg.seq):
            c["dmp_duplicate"] += 1
            return
        t = clk.to_local(msg.ts)
        lag = self.lag
        if lag is not None:
            lag.dmp(t, msg.q)
            t = int(t - lag.lag_us - self._gdelay_us)  # the DMP content describes the motion this long before its stamp
        y, pi, r = quat_to_ypr_deg(msg.q)
        v = np.array((y, pi, r))
        self.ori_fixes.add(t, v)
        if self.last_t["dmp"] is None or t > self.last_t["dmp"]:
            self.last_t["dmp"] = t
        if self.state != INITIALIZING:
            self._place(1, t, v)

    def on_pos(self, msg, arrival_us: int) -> None:
        """Ingest one stereo position (a position fix, or an occlusion when ``p`` is nil)."""
        c = self.counts
        c["pos_packets"] += 1
        clk = self.clk_pos
        clk.update(msg.ts if msg.tx is None else msg.tx, arrival_us)
        if self._dup("pos", msg.seq):
            c["pos_duplicate"] += 1
            return
        if msg.p is None:
            c["pos_nil"] += 1
            return
        t = clk.to_local(msg.ts)
        v = np.array(msg.p, dtype=np.float64)
        self.pos_fixes.add(t, v)
        if self.last_t["pos"] is None or t > self.last_t["pos"]:
            self.last_t["pos"] = t
        if self.state != INITIALIZING:
            self._place(0, t, v)

    def _feedback(self, t_f: int, c: np.ndarray) -> None:
        """Optional velocity feedback: aux rows += gain * c / K, K steps since the previous position fix."""
        t0 = self._t_fix_p
        if t0 is None or t_f > t0:
            self._t_fix_p = t_f
        if self._vgain == 0.0 or t0 is None or t_f <= t0:
            return
        k = (t_f - t0) / self._period
        if k >= 1.0:
            self.aux.buf += (self._vgain / k) * c  # d_j <- d_j + gain c / K (both halves of the ring)

    def _fix_gain(self):
        """Gain of the next stereo fix: ``pos_fix_gain``, or per axis ``K = 1 - R / S`` from the measured noise.

        ``S`` is the running mean square of the fix innovations (track minus
        fix at the fix instant, ``S = P + R``), ``R`` that of the residuals of
        the quadratic through the recent fixes (the fixes' own noise), so
        ``K = P / (P + R)`` is the Kalman gain of a fix with variance ``R``
        against a prediction with variance ``P``; clipped to
        ``[fix_gain_min, 1]``, and 1 until 20 innovations were seen.
        """
        if not self._adaptive or self._n_innov < 20:
            return self._alpha
        k = 1.0 - self._R / np.maximum(self._S, 1e-12)  # K = 1 - R / S = P / (P + R)
        return np.clip(k, self._kmin, 1.0)

    def _refresh(self, t_f: int) -> None:
        """Re-run the whole PCasLSTM after a position fix at ``t_f``: fresh aux window, re-estimated recent steps.

        Gamma comes from the fixes (``y_prev`` over the two n-step intervals
        before the last n ticks, as at initialisation); the cascade's
        estimates of the last ``m`` steps replace the auxiliary window, and
        those of the ticks after ``t_f`` replace the increments the history
        had applied there (the current position moves by their difference).
        """
        ring = self.pN_ring
        h = self.history
        nh = h.n
        if ring.count < self.N or nh < 2:
            return
        t_end = float(h.t[nh - 1])
        span = self.n_p * self._period
        pf = self.pos_fixes
        res = self._resid
        sm = pf.smooth_at((t_end - 3 * span, t_end - 2 * span, t_end - span), self._smooth_us,
                          resid=res) if self._smooth_us else None
        if sm is not None and self._adaptive and np.isfinite(res[0]):
            self._R += self._ema * (res - self._R)  # R <- R + a (resid^2 - R): the fixes' noise variance
        if sm is None:
            p3, p2, p1 = pf.at(t_end - 3 * span), pf.at(t_end - 2 * span), pf.at(t_end - span)
        else:
            p3, p2, p1 = sm
        yp = self._yprev
        yp[0, 0] = p2 - p3  # y_prev = [P(t-2nD) - P(t-3nD), P(t-nD) - P(t-2nD)]
        yp[0, 1] = p1 - p2
        gam = self._gamma_fn(self._pcell.gamma, yp, self.n_p, self.N, self._rng)
        out = np.asarray(self._pcell.initialize(ring.window()[None], gam))[0]  # [m, 3] last m steps
        if self._bgain:
            out = out + self._vcorr  # dy_j <- dy_j + v_b (mm per step)
        self.counts["refreshes"] += 1
        j = int(np.searchsorted(h.t[:nh], t_f, side="right"))  # first tick after the fix
        k = min(nh - j, out.shape[0], nh - 1)
        if k > 0:
            new = out[-k:].astype(np.float64)
            d = new - h.step[0, nh - k : nh]
            ov = min(self._since_refresh, k)
            if self._sgain and ov > 0:
                # v_s <- v_s + g mean(dy_cascade - dy_selffed) over the self-fed ticks the cascade re-estimated
                self._vself += self._sgain * d[k - ov :].mean(axis=0)
            h.val[0, nh - k : nh] += np.cumsum(d, axis=0)  # y_i <- y_i + sum_{l <= i} (dy_new_l - dy_old_l)
            h.step[0, nh - k : nh] = new
            self.p += d.sum(axis=0)
        self.aux.fill(out.astype(np.float32))
        self._since_refresh = 0
        self._ticks_selffed = 0
        self._t_refresh = int(t_end)

    _WORK_MAX = 64  # deferred items at most (IMU stream stopped): beyond, the oldest runs at once

    def _defer_work(self, kind: int, a, b) -> None:
        w = self.work
        w.append([self.counts["imu_packets"], kind, a, b])
        if len(w) > self._WORK_MAX:
            self._run_work(w.pop(0))

    def _run_work(self, item) -> None:
        _, kind, a, b = item
        if kind == 1:
            self._on_dmp(a, b)
        elif self.state != INITIALIZING:
            self._refresh(a)

    def settle(self) -> None:
        """Run the deferred fix work (``defer_fix_work``) whose next IMU datagram has come.

        Rule: work deferred after the stylus's c-th IMU datagram runs once the
        (c+1)-th has been ingested: here, right after that tick's pose, or at
        the start of the next IMU datagram.  It depends only on the order of
        the datagrams, so one-by-one ingest + settle and batched ingest +
        settle give the same poses.
        """
        w = self.work
        n = self.counts["imu_packets"]
        while w and w[0][0] < n:
            self._run_work(w.pop(0))

    def _place(self, kind: int, t: int, v: np.ndarray) -> None:
        """Place a fix (0 position mm, 1 orientation ypr deg) by its sample time."""
        cur = self.p if kind == 0 else self.ypr
        if not self._rewind:  # apply on arrival, whatever its sample time
            c = v - cur
            if kind == 1:
                c[0] = _wrap180(c[0])
            cur += c
            if kind == 1:
                self.q = ypr_to_quat(*self.ypr)
            else:
                self._feedback(t, c)
            self.history.set_last(kind, cur)
            self._flag |= M_POS if kind == 0 else M_ORI
            return
        t_last = self._t_last
        tol = 0.5 * self._period
        if t > t_last + tol:
            if t - t_last > self._future_us:
                self.counts["fix_too_far_ahead"] += 1
                return
            pend = self._pend[kind]
            if not pend or t >= pend[-1][0]:
                pend.append((t, v))
            else:
                bisect.insort(pend, (t, v), key=lambda e: e[0])
            return
        if kind == 1:
            code, c = self.history.reanchor(1, t, v, tol, True)
            shift = c
        else:
            t0 = self._t_fix_p
            # the velocity correction's ramp over the ticks since the fix: gain c / (t_f - t_prev_fix) per us
            rg = self._vgain / (t - t0) if self._vgain and t0 is not None and t - t0 >= self._period else 0.0
            gain = self._fix_gain()
            code, c, shift = self.history.reanchor(0, t, v, tol, False, gain, rg, True)
            if self._adaptive and code != TOO_OLD:
                self._S += self._ema * (c * c - self._S)  # S <- S + a (c^2 - S): innovation variance
                self._n_innov += 1
        if code == TOO_OLD:
            self.counts["fix_too_old"] += 1
            return
        self.counts["rewinds_pos" if kind == 0 else "rewinds_ori"] += 1
        if code == APPLIED:
            cur += shift
            if kind == 1:
                self.q = ypr_to_quat(*self.ypr)
            elif self._reinit_fix:
                t0 = self._t_fix_p
                if self._bgain and t0 is not None and t - t0 >= self._period:
                    # v_b <- v_b + g c / K: integral action on a persistent velocity error (accelerometer bias)
                    self._vcorr += (self._bgain * self._period / (t - t0)) * c
                self._t_fix_p = t if t0 is None or t > t0 else t0
                if self._defer:
                    # run after the next tick's pose (settle), off the path from IMU arrival to pose
                    w, n = self.work, self.counts["imu_packets"]
                    if w and w[-1][0] == n and w[-1][1] == 0:
                        w[-1][2] = max(w[-1][2], t)  # one refresh covers both fixes (the newer one's, as on arrival)
                    else:
                        self._defer_work(0, t, None)
                else:
                    self._refresh(t)
            else:
                self._feedback(t, c)
            self._flag |= M_POS if kind == 0 else M_ORI

    # ------------------------------------------------------------------
    # IMU tick, stage 1

    def _reinit(self) -> None:
        self.state = INITIALIZING
        self.degraded = ()
        self._raw_count = 0
        self.o_ring.count = 0
        self.p_ring.count = 0
        self.pN_ring.count = 0
        self.aux.count = 0
        self.history.clear()
        self.work = [it for it in self.work if it[1] == 1]  # refreshes of the old track go; DMP data stays
        self._pend[0].clear()
        self._pend[1].clear()
        self._late.clear()
        self._flag = 0
        self.counts["reinitializations"] += 1

    def begin(self, msg, arrival_us: int, out: list) -> int:
        """Stage 1 of an IMU tick: stream checks, gaps, initialisation, the orientation feature row.

        Returns :data:`TICK` when a tracking tick is in progress (the caller
        then supplies the orientation prediction if ``need_o``, calls
        :meth:`orient`, the position prediction if ``need_p``, and
        :meth:`finish`), else :data:`NONE`.  Poses produced on the way (the
        initial pose) are appended to ``out``.
        """
        c = self.counts
        if self.work and self.work[0][0] < c["imu_packets"]:
            self.settle()  # not settled after the previous datagram (batched): run it now, before this tick
        c["imu_packets"] += 1
        clk = self.clk_imu
        clk.update(msg.ts if msg.tx is None else msg.tx, arrival_us)
        t_map = clk.to_local(msg.ts)
        seq = msg.seq
        prev = self._seq
        step = 1
        if prev is not None:
            d = (seq - prev) & _U32
            if d == 0:
                c["imu_duplicate"] += 1
                return NONE
            if d >= _HALF_U32:
                if (1 << 32) - d <= self.cfg.restart_seq_back:
                    c["imu_out_of_order"] += 1
                    return NONE
                self._reinit()  # sender restart: far behind
                prev = None
            elif d - 1 > self.cfg.max_bridge_samples:
                c["imu_missing"] += d - 1
                self._reinit()
                prev = None
            else:
                step = d
            if prev is not None and arrival_us - self._arr_last > self._timeout_us:
                self._reinit()
                prev = None
        if prev is None:
            t = t_map
            if self._t_last is not None and t <= self._t_last:
                t = self._t_last + 1
            self._fixups_run = 0
        else:
            t = self._tick_time(t_map, step, (msg.ts - self._ts_last) / step)
        self._seq = seq
        self._ts_last = msg.ts
        self._arr_last = arrival_us
        a, g = msg.a, msg.g
        if step > 1:
            c["imu_missing"] += step - 1
            self._bridge(step, t, a, g, out)
        self._a_last, self._g_last = a, g
        self._t_last = t
        self.last_t["imu"] = t
        if self.lag is not None:
            self.lag.gyro(t, g)
        if self.state == INITIALIZING:
            self._push_raw(t, a, g)
            self._try_init(seq, arrival_us, out)
            return NONE
        self._start_tick(t, seq, arrival_us, a, g, True)
        return TICK

    def _tick_time(self, t_map: int, step: int, dt: float) -> int:
        """The tick's daemon-clock instant from the mapped ``ts`` (see 'IMU stream rules').

        The IMU period is measured on the sender's own clock (``dt``: ts step
        per sample, us): the mapped instants move while the clock aligner
        converges (at start they gave 250-700 us for a 1 kHz stream for the
        first ~1000 samples), the sender's sample clock does not (its drift
        against the daemon clock is ~1e-4).
        """
        t_prev = self._t_last
        expected = t_prev + step * self._period
        if abs(t_map - expected) > self._jump_us and self._fixups_run < self._max_fixups:
            self._fixups_run += 1
            self.counts["imu_time_fixups"] += 1
            return int(expected)
        self._fixups_run = 0
        if 0 < dt < 1e6:
            k = self._period_n
            if k < _PERIOD_MEAN_N:  # running mean over the first samples, then an EMA
                self._period = dt if k == 0 else self._period + (dt - self._period) / (k + 1)
                self._period_n = k + 1
            else:
                self._period += 0.01 * (dt - self._period)  # period <- period + 0.01 (dt - period)
        return t_map if t_map > t_prev else t_prev + 1

    def _bridge(self, step: int, t: int, a, g, out: list) -> None:
        """Run the ``step - 1`` missing samples, interpolated between the neighbours, as internal ticks."""
        t0 = self._t_last
        a0, g0 = self._a_last, self._g_last
        self.counts["imu_bridged"] += step - 1
        for k in range(1, step):
            w = k / step  # x_k = x_0 + k/step (x_1 - x_0)
            ak = (a0[0] + w * (a[0] - a0[0]), a0[1] + w * (a[1] - a0[1]), a0[2] + w * (a[2] - a0[2]))
            gk = (g0[0] + w * (g[0] - g0[0]), g0[1] + w * (g[1] - g0[1]), g0[2] + w * (g[2] - g0[2]))
            tk = int(round(t0 + w * (t - t0)))
            self._t_last = tk
            if self.state == INITIALIZING:
                self._push_raw(tk, ak, gk)
                continue
            self._start_tick(tk, self._seq_cur, self._arr_cur, ak, gk, False)
            dypr = self._ocell.predict(self.o_window()[None])[0] if self.need_o else None
            self.orient(dypr)
            dp = self._pcell.predict(self.p_window()[None], self.aux_window()[None])[0] if self.need_p else None
            self.finish(dp)

    def _push_raw(self, t: int, a, g) -> None:
        k = self._raw_count % self.n_raw
        self._raw_t[k] = t
        self._raw_ag[k] = (a[0], a[1], a[2], g[0], g[1], g[2])
        self._raw_count += 1

    def _start_tick(self, t: int, seq: int, arrival_us: int, a, g, publish: bool) -> None:
        self._t_cur = t
        self._seq_cur = seq
        self._arr_cur = arrival_us
        self._a, self._g = a, g
        self._publish = publish
        take = self._take
        take[0] = take[1] = None
        tol = 0.5 * self._period
        for kind in (0, 1):
            pend = self._pend[kind]
            while pend and pend[0][0] <= t + tol:
                tf, v = pend.pop(0)
                if tf >= t - tol:
                    take[kind] = v
                else:
                    self._late.append((kind, tf, v))
        if self._o_out:
            row = self._ocell.features(a, g, self.q, out=self._orow)
        else:
            row = self._ocell.features(a, g, self.q)
        self.o_ring.push(row)
        self.need_o = take[1] is None

    # ------------------------------------------------------------------
    # stages 2 and 3

    def orient(self, dypr) -> None:
        """Stage 2: apply the orientation increment (deg) or take the orientation fix; position feature row."""
        v = self._take[1]
        ypr = self.ypr
        if v is None:
            self._dypr_last[:] = dypr
            ypr += self._dypr_last  # ypr_t = ypr_{t-1} + [dyaw, dpitch, droll]
        else:
            ypr[0] = ypr[0] + _wrap180(v[0] - ypr[0])  # unwrap the fix's yaw next to the track's
            ypr[1] = v[1]
            ypr[2] = v[2]
        self.q = ypr_to_quat(ypr[0], ypr[1], ypr[2])
        if self._p_out:
            row = self._pcell.features(self._a, self._g, self.q, out=self._prow)
        else:
            row = self._pcell.features(self._a, self._g, self.q)
        self.p_ring.push(row)
        self.pN_ring.push(row)
        self.need_p = self._take[0] is None or self._alpha < 1.0

    def finish(self, dp):
        """Stage 3: apply the position increment (mm) or take the fix; history, flags, state; the pose.

        Returns the :class:`~fusiond.core.fusion.PoseEstimate` of the tick, or
        None for an internal (bridged) tick.
        """
        take_p, take_o = self._take
        p = self.p
        aux = self.aux
        t = self._t_cur
        if take_p is None:
            if self._sgain:
                dp = dp + self._vself  # the self-fed cell's bias relative to the cascade, removed
                self._since_refresh += 1
            aux.push(dp)
            p += aux.last()  # p_t = p_{t-1} + [dx, dy, dz]
            self._ticks_selffed += 1
            lp = self.last_t["pos"]
            if self._coast_k < 1.0 and (lp is None or t - lp > self._coast_after_us):
                aux.buf *= self._coast_k  # coasting without vision: d_j <- d_j exp(-D / tau)
        else:
            if dp is None:
                aux.push(aux.last().copy())  # no prediction this tick: the velocity-like state is held
            else:
                aux.push(dp)
            pred = p + aux.last()
            c = take_p - pred  # innovation of the fix
            if self._alpha == 1.0:
                p[:] = take_p  # the paper: the fix is the position
            else:
                p[:] = pred + self._alpha * c  # p = p_pred + alpha (p_fix - p_pred)
            self._feedback(t, c)
        h = self.history
        h.push(t, p, self.ypr, aux.last(), self._dypr_last, take_p is not None, take_o is not None)
        if self._late:
            late = self._late
            self._late = []
            for kind, tf, v in late:
                self._place(kind, tf, v)
        m = self._flag
        self._flag = 0
        if take_p is not None:
            m |= M_POS
        if take_o is not None:
            m |= M_ORI
        cs = self.cases
        if take_p is None:
            cs["imu_only" if take_o is None else "ori_fix"] += 1
        else:
            cs["pos_fix" if take_o is None else "both"] += 1
        self.counts["ticks"] += 1
        if self._every and self._ticks_selffed >= self._every and self._t_refresh is not None \
                and (self.last_t["pos"] is not None and t - self.last_t["pos"] <= self._coast_after_us):
            self._refresh(self._t_refresh)  # mid-interval: re-estimate the self-fed ticks with the whole cascade
        self._update_state(t)
        if not self._publish:
            self._flag |= m  # an internal tick owes its fixes to the next published pose
            return None
        self.counts["poses"] += 1
        return self._pose(m)

    def _pose(self, m: int) -> "PoseEstimate":
        p, ypr = self.p, self.ypr
        return PoseEstimate(
            self.dev,
            self._seq_cur,
            self._t_cur,
            (float(p[0]), float(p[1]), float(p[2])),
            self.q,
            (_wrap180(float(ypr[0])), float(ypr[1]), float(ypr[2])),
            m,
            self._arr_cur,
        )

    def _update_state(self, t: int) -> None:
        lim = self._degraded_us
        lp, lo = self.last_t["pos"], self.last_t["dmp"]
        bad_v = lp is None or t - lp > lim
        bad_o = lo is None or t - lo > lim
        if bad_v or bad_o:
            self.state = DEGRADED
            self.degraded = ("vision",) * bad_v + ("dmp",) * bad_o
        elif self.state != TRACKING:
            self.state = TRACKING
            self.degraded = ()

    # ------------------------------------------------------------------
    # initialisation

    def _try_init(self, seq: int, arrival_us: int, out: list) -> None:
        if self._raw_count < self.n_raw:
            return
        t = self._t_last
        tp, to = self.pos_fixes.newest_t(), self.ori_fixes.newest_t()
        if tp is None or to is None or len(self.pos_fixes.t) < self._init_min_fixes:
            return
        if t - tp > self._init_age_us or t - to > self._init_age_us:
            return
        self._initialize(seq, arrival_us, out)

    def _initialize(self, seq: int, arrival_us: int, out: list) -> None:
        """Fill the windows from the raw samples, run the whole PCasLSTM once, publish the initial pose."""
        nr = self.n_raw
        order = (np.arange(nr) + self._raw_count) % nr  # oldest first
        ts = self._raw_t[order]
        ag = self._raw_ag[order]
        # orientation at every sample from the DMP fixes (yaw unwrapped along the fixes)
        fx = self.ori_fixes
        yaw_unwrapped = np.unwrap(np.array([v[0] for v in fx.v]) * _RAD) * _DEG
        unwrapped = _Fixes()
        for tf, v, yw in zip(fx.t, fx.v, yaw_unwrapped):
            unwrapped.add(tf, np.array((yw, v[1], v[2])))
        # hold (no extrapolation) outside the DMP fixes: orientation is not extrapolated from two fixes
        t_lo, t_hi = unwrapped.t[0], unwrapped.t[-1]
        yprs = [unwrapped.at(min(max(float(tk), t_lo), t_hi)) for tk in ts]
        qs = [ypr_to_quat(*y) for y in yprs]
        o_rows = np.stack(
            [np.asarray(self._ocell.features(ag[k, :3], ag[k, 3:], qs[max(k - 1, 0)]), dtype=np.float32) for k in range(nr)]
        )
        p_rows = np.stack(
            [np.asarray(self._pcell.features(ag[k, :3], ag[k, 3:], qs[k]), dtype=np.float32) for k in range(nr)]
        )
        self.o_ring.fill(o_rows)
        self.p_ring.fill(p_rows)
        self.pN_ring.fill(p_rows)
        # Gamma from the stereo fixes: y_prev = [P(t-2nD) - P(t-3nD), P(t-nD) - P(t-2nD)], D the IMU period
        t_end = float(ts[-1])
        span = self.n_p * self._period
        pf = self.pos_fixes
        p3, p2, p1 = pf.at(t_end - 3 * span), pf.at(t_end - 2 * span), pf.at(t_end - span)
        y_prev = np.array([[p2 - p3, p1 - p2]], dtype=np.float32)
        gam = self._gamma_fn(self._pcell.gamma, y_prev, self.n_p, self.N, self._rng)
        win = np.ascontiguousarray(p_rows[-self.N :][None], dtype=np.float32)
        aux0 = np.asarray(self._pcell.initialize(win, np.ascontiguousarray(gam, dtype=np.float32)))[0]
        self.aux.fill(aux0.astype(np.float32))
        # initial pose
        self.ypr[:] = yprs[-1]
        self.ypr[0] = _wrap180(self.ypr[0])
        self.q = ypr_to_quat(*self.ypr)
        p_new = pf.v[-1].copy()
        if len(pf.t) >= 2 and 0 < pf.t[-1] - pf.t[-2] <= 4 * span:
            vel = (pf.v[-1] - pf.v[-2]) / (pf.t[-1] - pf.t[-2])  # mm/us between the two newest fixes
            p_new += vel * (t_end - pf.t[-1])  # p = p_f + v (t - t_f)
        self.p[:] = p_new
        self._dypr_last[:] = 0.0
        self.history.clear()
        self._t_fix_p = None
        self.history.push(int(ts[-1]), self.p, self.ypr, self.aux.last(), self._dypr_last, False, False)
        self._pend[0].clear()
        self._pend[1].clear()
        self.state = TRACKING
        self.counts["initializations"] += 1
        self.counts["ticks"] += 1
        self._update_state(int(ts[-1]))
        self._seq_cur, self._t_cur, self._arr_cur = seq, int(ts[-1]), arrival_us
        self._flag = 0
        self.counts["poses"] += 1
        out.append(self._pose(M_POS | M_ORI))

    # ------------------------------------------------------------------
    # status

    def status(self, now_us: int) -> dict:
        """This stylus's status (see :meth:`fusiond.core.fusion.Fusion.status`)."""

        def age(t):
            return None if t is None else round((now_us - t) / 1000.0, 3)

        def clk(c: ClockAligner) -> dict:
            return {"offset_us": c.offset_us, "drift_ppm": round(c.drift_ppm, 3), "ready": c.ready, "resets": c.resets}

        c = self.counts
        return {
            "state": self.state,
            "degraded": list(self.degraded),
            "ticks": c["ticks"],
            "poses": c["poses"],
            "cases": dict(self.cases),
            "last_fix_age_ms": {"imu": age(self.last_t["imu"]), "dmp": age(self.last_t["dmp"]), "pos": age(self.last_t["pos"])},
            "clock": {"imu": clk(self.clk_imu), "dmp": clk(self.clk_dmp), "pos": clk(self.clk_pos)},
            "imu_period_us": round(self._period, 2),
            "packets": {"imu": c["imu_packets"], "dmp": c["dmp_packets"], "pos": c["pos_packets"]},
            "drops": {
                k: c[k]
                for k in (
                    "imu_duplicate", "imu_out_of_order", "imu_missing", "imu_bridged", "imu_time_fixups",
                    "dmp_duplicate", "pos_duplicate", "pos_nil", "fix_too_old", "fix_too_far_ahead",
                )
            },
            "rewinds": {"pos": c["rewinds_pos"], "ori": c["rewinds_ori"]},
            "initializations": c["initializations"],
            "reinitializations": c["reinitializations"],
            "refreshes": c["refreshes"],
            "dmp_lag_ms": None if self.lag is None else round(self.lag.lag_us / 1000.0, 2),
        }
