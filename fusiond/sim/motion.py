"""Stylus motion: minimum-jerk reaches, palpation strokes, tilts and turns, tremor.

The tip position and the Euler angles ``(yaw, pitch, roll)`` (intrinsic Z-Y'-X'',
body -> ENU) are each a chain of quintic (minimum-jerk) segments planned
lazily, plus a tremor made of a few sinusoids per axis.  Everything is
analytic, so velocity, acceleration, angular rate and angular acceleration
are exact at any instant.  Which kind of motion (the motion family: general,
palpation, reach, tilt) is a matter of :class:`~fusiond.sim.config.MotionConfig` values.

Body frame: the raw IMU's axes; body +z runs along the stylus from the tip
towards its back end, so ``q = identity`` is the stylus held vertical ("level":
the accelerometer reads +g on body z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusiond.sim.config import MotionConfig, Workspace

DEG = np.pi / 180.0


@dataclass(frozen=True)
class Kinematics:
    """Rigid-body state of the stylus at K instants.

    Attributes
    ----------
    p, v, a : ndarray [K, 3]
        Tip position (mm), velocity (mm/s), acceleration (mm/s^2), fusion frame.
    ypr : ndarray [K, 3]
        Euler angles (yaw, pitch, roll), degrees.
    q : ndarray [K, 4]
        Orientation body -> ENU, (w, x, y, z).
    R : ndarray [K, 3, 3]
        Rotation matrix body -> ENU.
    w, alpha : ndarray [K, 3]
        Angular rate (rad/s) and angular acceleration (rad/s^2), body frame.
    """

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    ypr: np.ndarray
    q: np.ndarray
    R: np.ndarray
    w: np.ndarray
    alpha: np.ndarray


class PiecewiseQuintic:
    """A D-dimensional chain of minimum-jerk segments ``x(t) = x0 + (x1 - x0) s(tau)``.

    ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5``, ``tau = (t - t_start) / T``: zero
    velocity and acceleration at both ends of every segment, so the chain is C2.
    """

    def __init__(self, t0: float, x0: np.ndarray) -> None:
        self._t: list[float] = []
        self._T: list[float] = []
        self._x0: list[np.ndarray] = []
        self._x1: list[np.ndarray] = []
        self.end = float(t0)
        self.last = np.asarray(x0, dtype=float).copy()
        self._cache = None

    def append(self, T: float, x1) -> None:
        """Add a segment of duration ``T`` s from the current end value to ``x1``."""
        x1 = np.asarray(x1, dtype=float)
        self._t.append(self.end)
        self._T.append(float(T))
        self._x0.append(self.last)
        self._x1.append(x1.copy())
        self.end += float(T)
        self.last = x1.copy()
        self._cache = None

    def segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The planned segments still held: start (s), duration (s), start and end values [N, D]."""
        return np.asarray(self._t), np.asarray(self._T), np.asarray(self._x0), np.asarray(self._x1)

    def trim(self, t_min: float) -> None:
        """Forget segments that end before ``t_min`` (bounded memory for endless runs)."""
        k = 0
        while k < len(self._t) - 1 and self._t[k] + self._T[k] < t_min:
            k += 1
        if k:
            del self._t[:k], self._T[:k], self._x0[:k], self._x1[:k]
            self._cache = None

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value, first and second time derivative at instants ``t`` (s), each [K, D]."""
        if self._cache is None:
            self._cache = (np.asarray(self._t), np.asarray(self._T), np.asarray(self._x0), np.asarray(self._x1))
        ts, T, x0, x1 = self._cache
        i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 1)
        Ti = T[i]
        tau = np.clip((t - ts[i]) / Ti, 0.0, 1.0)
        tau2 = tau * tau
        s = tau2 * tau * (10.0 - 15.0 * tau + 6.0 * tau2)  # s = 10 tau^3 - 15 tau^4 + 6 tau^5
        sd = 30.0 * tau2 * (1.0 - 2.0 * tau + tau2) / Ti  # ds/dt = (30 tau^2 - 60 tau^3 + 30 tau^4) / T
        sdd = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * tau2) / (Ti * Ti)  # (60 tau - 180 tau^2 + 120 tau^3) / T^2
        d = x1[i] - x0[i]
        return x0[i] + d * s[:, None], d * sd[:, None], d * sdd[:, None]


class Tremor:
    """Sum of sinusoids per axis: ``x(t) = sum_i A sin(2 pi f_i t + phi_i)``, rms ``A sqrt(K / 2)``."""

    def __init__(self, rng: np.random.Generator, dims: int, components: int, band_hz: tuple[float, float],
                 rms: float) -> None:
        self.f = rng.uniform(band_hz[0], band_hz[1], (dims, components))
        self.phi = rng.uniform(0.0, 2.0 * np.pi, (dims, components))
        self.A = rms * np.sqrt(2.0 / components)  # so that the per-axis rms equals ``rms``

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value, first and second derivative at ``t`` (s), each [K, dims]."""
        om = 2.0 * np.pi * self.f  # [D, C] rad/s
        arg = om[None] * t[:, None, None] + self.phi[None]
        s, c = np.sin(arg), np.cos(arg)
        x = self.A * s.sum(-1)
        xd = self.A * (om[None] * c).sum(-1)  # d/dt sin = om cos
        xdd = -self.A * (om[None] ** 2 * s).sum(-1)  # d2/dt2 sin = -om^2 sin
        return x, xd, xdd


def euler_to_quat(ypr_rad: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of intrinsic Z-Y'-X'' angles, [K, 3] rad -> [K, 4].

    ``q = qz(yaw) * qy(pitch) * qx(roll)``.
    """
    h = 0.5 * ypr_rad
    cy, sy = np.cos(h[:, 0]), np.sin(h[:, 0])
    cp, sp = np.cos(h[:, 1]), np.sin(h[:, 1])
    cr, sr = np.cos(h[:, 2]), np.sin(h[:, 2])
    return np.stack([cy * cp * cr + sy * sp * sr,
                     cy * cp * sr - sy * sp * cr,
                     cy * sp * cr + sy * cp * sr,
                     sy * cp * cr - cy * sp * sr], axis=-1)


def euler_to_matrix(ypr_rad: np.ndarray) -> np.ndarray:
    """Rotation matrices ``R = Rz(yaw) Ry(pitch) Rx(roll)``, [K, 3] rad -> [K, 3, 3]."""
    cy, sy = np.cos(ypr_rad[:, 0]), np.sin(ypr_rad[:, 0])
    cp, sp = np.cos(ypr_rad[:, 1]), np.sin(ypr_rad[:, 1])
    cr, sr = np.cos(ypr_rad[:, 2]), np.sin(ypr_rad[:, 2])
    R = np.empty((len(ypr_rad), 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def body_rates(ypr: np.ndarray, d1: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body angular rate and acceleration from Z-Y'-X'' angles and their derivatives (all rad).

    w_x = droll - dyaw sin(pitch)
    w_y = dpitch cos(roll) + dyaw cos(pitch) sin(roll)
    w_z = -dpitch sin(roll) + dyaw cos(pitch) cos(roll)
    and ``alpha = d w / dt`` differentiated term by term (body-frame derivative, equal to
    the inertial one expressed in body axes because ``w x w = 0``).
    """
    th, ph = ypr[:, 1], ypr[:, 2]
    psd, thd, phd = d1[:, 0], d1[:, 1], d1[:, 2]
    psdd, thdd, phdd = d2[:, 0], d2[:, 1], d2[:, 2]
    st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
    w = np.stack([phd - psd * st,
                  thd * cp + psd * ct * sp,
                  -thd * sp + psd * ct * cp], axis=-1)
    alpha = np.stack([
        phdd - psdd * st - psd * thd * ct,
        thdd * cp - thd * phd * sp + psdd * ct * sp - psd * thd * st * sp + psd * phd * ct * cp,
        -thdd * sp - thd * phd * cp + psdd * ct * cp - psd * thd * st * cp - psd * phd * ct * sp,
    ], axis=-1)
    return w, alpha


_TAU = np.linspace(0.0, 1.0, 41)
_S = _TAU**3 * (10.0 - 15.0 * _TAU + 6.0 * _TAU**2)  # s(tau) of a quintic
_SD = 30.0 * _TAU**2 * (1.0 - _TAU) ** 2  # T ds/dt = 30 tau^2 (1 - tau)^2, peak 1.875 at tau = 1/2


def _peak_rate_times_T(ypr0_deg: np.ndarray, ypr1_deg: np.ndarray) -> float:
    """Peak body angular rate (rad/s) times the duration T (s) of a quintic move in Euler angles.

    ``w(tau) = E(angles(tau)) (x1 - x0) (ds/dt)`` with ``ds/dt = s'(tau) / T``, so
    ``max |w| = max_tau |E (x1 - x0)| s'(tau) / T``; evaluated on 41 values of tau.
    """
    x0, x1 = ypr0_deg * DEG, ypr1_deg * DEG
    d = x1 - x0
    ang = x0 + d * _S[:, None]
    w, _ = body_rates(ang, np.broadcast_to(d, ang.shape) * _SD[:, None], np.zeros_like(ang))
    return float(np.linalg.norm(w, axis=1).max())


class StylusMotion:
    """One stylus' trajectory, planned lazily from its own random generator.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of every motion draw (segments, tremor).
    cfg : MotionConfig
        Motion parameters.
    workspace : Workspace
        Tip box, mm.
    randomize : bool
        Draw the tremor amplitudes from their ranges (else nominal).
    """

    def __init__(self, rng: np.random.Generator, cfg: MotionConfig, workspace: Workspace, randomize: bool) -> None:
        self.cfg = cfg
        self.lo = np.asarray(workspace.lo, dtype=float)
        self.hi = np.asarray(workspace.hi, dtype=float)
        self.still = cfg.still
        self._rng_pos = np.random.default_rng(rng.integers(2**63))
        self._rng_ori = np.random.default_rng(rng.integers(2**63))
        center = np.asarray(workspace.center, dtype=float)
        if self.still:
            self.params = {"family": cfg.family, "still": True, "p0_mm": center.tolist(), "ypr0_deg": [0.0, 0.0, 0.0]}
            self._p0, self._ypr0 = center, np.zeros(3)
            return
        margin = np.minimum(2.0, 0.25 * (self.hi - self.lo))
        self._plo, self._phi = self.lo + margin, self.hi - margin
        p0 = rng.uniform(self._plo, self._phi)
        self.yaw0 = float(rng.uniform(-180.0, 180.0))
        ypr0 = np.array([self.yaw0, *self._tilt(self._rng_ori)])
        self.pos = PiecewiseQuintic(0.0, p0)
        self.ori = PiecewiseQuintic(0.0, ypr0)
        rms_mm = cfg.tremor_rms_um.draw(rng, randomize) * 1e-3
        rms_deg = cfg.tremor_rms_deg.draw(rng, randomize)
        self.tremor_p = Tremor(rng, 3, cfg.tremor_components, cfg.tremor_hz, rms_mm)
        self.tremor_o = Tremor(rng, 3, cfg.tremor_components, cfg.tremor_hz, rms_deg)
        self.params = {"family": cfg.family, "still": False, "p0_mm": p0.tolist(), "ypr0_deg": ypr0.tolist(),
                       "tremor_rms_um": rms_mm * 1e3, "tremor_rms_deg": rms_deg}

    # -- planning --------------------------------------------------------------

    def _tilt(self, rng: np.random.Generator) -> tuple[float, float]:
        mag = rng.uniform(*self.cfg.tilt_deg)
        az = rng.uniform(0.0, 2.0 * np.pi)
        return mag * np.cos(az), mag * np.sin(az)  # (pitch, roll) deg

    def _plan_position(self) -> None:
        rng, c, seg = self._rng_pos, self.cfg, self.pos
        if rng.random() < c.palpation_prob:
            strokes = int(rng.integers(c.palpation_strokes[0], c.palpation_strokes[1] + 1))
            depth = rng.uniform(*c.palpation_depth_mm)
            half = 0.5 / rng.uniform(*c.palpation_hz)  # down half a period, up half a period
            top = seg.last.copy()
            bottom = top.copy()
            bottom[2] = max(self.lo[2], top[2] - depth)
            for _ in range(strokes):
                seg.append(half, bottom)
                seg.append(half, top)
        elif c.reach_directions == 1 and c.reach_speed_mm_s is None:  # general: today's draws, in today's order
            d = rng.normal(size=3)
            d *= rng.uniform(c.min_reach_mm, c.max_reach_mm) / np.linalg.norm(d)
            seg.append(rng.uniform(*c.reach_T_s), np.clip(seg.last + d, self._plo, self._phi))
        else:
            u = rng.normal(size=(c.reach_directions, 3))
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            length = rng.uniform(c.min_reach_mm, c.max_reach_mm)
            room = self._room(seg.last, u)  # how far each direction can go inside the box, mm
            fits = np.flatnonzero(room >= length)
            k = int(fits[0]) if len(fits) else int(np.argmax(room))
            length = min(length, float(room[k]))
            target = np.clip(seg.last + length * u[k], self._plo, self._phi)
            if c.reach_speed_mm_s is None:
                T = rng.uniform(*c.reach_T_s)
            else:
                v = rng.uniform(*c.reach_speed_mm_s)
                T = float(np.clip(1.875 * length / v, *c.reach_T_s))  # peak speed v = 1.875 D / T
            seg.append(T, target)
        pause = rng.uniform(*c.pause_s)
        if pause > 0:
            seg.append(pause, seg.last)

    def _room(self, p: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Distance (mm) from ``p`` along each unit direction ``u`` [N, 3] to the planning box's wall."""
        with np.errstate(divide="ignore", invalid="ignore"):
            wall = np.where(u > 0, (self._phi - p) / u, np.where(u < 0, (self._plo - p) / u, np.inf))
        return np.maximum(wall.min(axis=1), 0.0)

    def _plan_orientation(self) -> None:
        rng, c, seg = self._rng_ori, self.cfg, self.ori
        yaw = seg.last[0] + rng.uniform(-c.yaw_step_deg, c.yaw_step_deg)
        yaw = float(np.clip(yaw, self.yaw0 - c.yaw_span_deg, self.yaw0 + c.yaw_span_deg))
        if c.turn_rate_dps is None:  # general: today's draws, in today's order (T before the tilt)
            T = rng.uniform(*c.reach_T_s)
            target = np.array([yaw, *self._tilt(rng)])
        else:
            target = np.array([yaw, *self._tilt(rng)])
            rate = rng.uniform(*c.turn_rate_dps) * DEG
            T = float(np.clip(_peak_rate_times_T(seg.last, target) / rate, *c.reach_T_s))  # peak |w| = rate
        seg.append(T, target)
        pause = rng.uniform(*c.pause_s)
        if pause > 0:
            seg.append(pause, seg.last)

    def _ensure(self, t_max: float) -> None:
        while self.pos.end <= t_max:
            self._plan_position()
        while self.ori.end <= t_max:
            self._plan_orientation()

    def trim(self, t_min: float) -> None:
        """Forget the plan before ``t_min`` s (instants before it can no longer be evaluated exactly)."""
        if not self.still:
            self.pos.trim(t_min)
            self.ori.trim(t_min)

    # -- evaluation ------------------------------------------------------------

    def angles(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Euler angles (deg) and their first and second derivatives at ``t`` (s), each [K, 3]."""
        t = np.asarray(t, dtype=float)
        if self.still:
            z = np.zeros((len(t), 3))
            return z + self._ypr0, z, z.copy()
        self._ensure(float(t.max(initial=0.0)))
        x, xd, xdd = self.ori.evaluate(t)
        tx, txd, txdd = self.tremor_o.evaluate(t)
        return x + tx, xd + txd, xdd + txdd

    def orientation(self, t: np.ndarray) -> np.ndarray:
        """Orientation quaternions (w, x, y, z) at ``t`` (s), [K, 4] (continuous in time)."""
        return euler_to_quat(self.angles(t)[0] * DEG)

    def position(self, t: np.ndarray) -> np.ndarray:
        """Tip positions (mm) at ``t`` (s), [K, 3]."""
        t = np.asarray(t, dtype=float)
        if self.still:
            return np.zeros((len(t), 3)) + self._p0
        self._ensure(float(t.max(initial=0.0)))
        return self.pos.evaluate(t)[0] + self.tremor_p.evaluate(t)[0]

    def evaluate(self, t: np.ndarray) -> Kinematics:
        """Full kinematics at instants ``t`` (s since session start)."""
        t = np.asarray(t, dtype=float)
        if self.still:
            z = np.zeros((len(t), 3))
            p, v, a = z + self._p0, z, z
        else:
            self._ensure(float(t.max(initial=0.0)))
            p, v, a = self.pos.evaluate(t)
            tp, tv, ta = self.tremor_p.evaluate(t)
            p, v, a = p + tp, v + tv, a + ta
        ypr, d1, d2 = self.angles(t)
        r = ypr * DEG
        w, alpha = body_rates(r, d1 * DEG, d2 * DEG)
        return Kinematics(p=p, v=v, a=a, ypr=ypr, q=euler_to_quat(r), R=euler_to_matrix(r), w=w, alpha=alpha)
