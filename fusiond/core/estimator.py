"""The physics-first estimator: strapdown propagation, Kalman updates, gating, honest covariance.

One :class:`Estimator` per stylus.  It is an error-state extended Kalman
filter (the formulation of Sola, *Quaternion kinematics for the error-state
Kalman filter*, 2017) whose nominal state is propagated by strapdown from the
raw IMU on every tick, and whose 38-dimensional error covariance is
propagated over short intervals and updated by every DMP and stereo fix.
Its noise figures (sensor noise, priors, process noise) are a
:class:`~fusiond.core.noise.NoiseModel`.

Frames and symbols
------------------
``W`` the fusion frame (ENU, the cameras' calibration); ``D`` the DMP's own
world (gravity-aligned, heading set at start, drifting in yaw); ``B`` the raw
IMU's axes; ``C`` the DMP chip's axes (mounted a few degrees off ``B``).

Nominal state (the mean)
~~~~~~~~~~~~~~~~~~~~~~~~
=========  =====  =================================================================
``q``       4     orientation of ``C`` in ``W`` (w, x, y, z); published orientation
``b_g``     3     gyro bias, rad/s, ``B``
``E_g``     9     gyro correction: ``w_C = (I + E_g)(g - b_g)`` absorbs the gyro's
                  scale factors, cross-axis terms and the ``B -> C`` mounting
``p``       3     position of the accelerometer, mm, ``W``
``v``       3     its velocity, mm/s, ``W``
``b_a``     3     accelerometer bias, m/s^2, ``B``
``E_a``     9     accelerometer correction: ``f_C = (I + E_a)(f - b_a)`` (scale,
                  cross-axis, mounting)
``r``       3     the tip relative to the accelerometer, mm, ``C`` (lever arm)
``psi``     1     yaw of ``D`` relative to ``W``, rad (the DMP's heading drift)
``dts``     1     stereo time offset, ms (camera stamp and clock-mapping bias)
=========  =====  =================================================================

Strapdown per IMU tick (``dt`` s, gyro ``g`` rad/s, specific force ``f`` m/s^2)::

    u     = (g_prev + g) / 2 - b_g                      trapezoid over the step
    w     = (I + E_g) u                                 rad/s, C
    q    <- q Exp(w dt)                                 right-multiplied increment
    a     = 1000 (R(q) (I + E_a)(f - b_a) - G e_z)     mm/s^2, W: gravity removed
    p    <- p + v dt + (a_prev + a) dt^2 / 4           trapezoid
    v    <- v + (a_prev + a) dt / 2
    tip   = p + R(q) r                                  the lever arm, rotated

The tip's kinematics follow without differentiating the gyro: its
acceleration ``a + R (alpha x r + w x (w x r))`` (the angular rate and its
derivative acting on the lever arm) is exactly the second derivative of
``p + R r``.  Tracking the accelerometer's point and rotating the lever arm
avoids the noisy angular acceleration.

Error state (38): ``[dtheta, dp, dv, dpsi, dr, ddts, db_g, db_a, dE_g, dE_a]``
with ``R_true = R Exp(dtheta)``.  Its dynamics, linearised at the nominal
state (``U(x)`` is the 3x9 matrix with ``U(x) vec(M) = M x``)::

    dtheta' = -[w]x dtheta - (I + E_g) db_g + U(u) dE_g
    dp'     = dv
    dv'     = 1000 (-R [f_C]x dtheta - R (I + E_a) db_a + R U(f - b_a) dE_a)

and every other block is a random walk (biases) or constant (corrections,
lever arm, yaw offset, time offset) with a small process noise.  Over an
interval ``T`` (at most ``cov_step_s``, or up to a measurement) the
covariance is propagated once, with the Jacobian ``A`` at the interval's end,
``F = I + A T``, ``P <- F P F^T + Qd`` (:meth:`Estimator.propagate_cov` uses that
only 9 rows of ``A`` are not zero), so the mean is exact strapdown per tick while
the covariance costs one step per interval (about 100 per second).

Measurements
~~~~~~~~~~~~
A measurement for instant ``t_m`` is applied at the IMU tick ``k`` nearest
to it (:mod:`fusiond.core.timeline` does the placement and the rewind),
with ``dt = t_m - t_k`` (s, |dt| <= half a period) bridged in the model:

* DMP quaternion ``q_m`` (orientation of ``C`` in ``D``)::

      h = Rz(-psi) R Exp(w dt)          r = Log(h^T R_m)
      H: dtheta I,  dpsi -h^T e_z       noise sigma_dmp^2 + (|w| sigma_lag)^2

* stereo tip ``z`` (mm, ``W``), sampled ``dts`` ms before its stamp says::

      h = p + v dt' + R Exp(w dt') r,   dt' = dt + dts / 1000
      H: dp I, dv dt' I, dtheta -[R' r]x R, dr R',  ddts v_tip / 1000   (R' = R Exp(w dt'))

Each innovation is gated: ``d^2 = y^T S^-1 y`` above ``gate_chi2`` (the
chi-square quantile for 3 degrees of freedom) is rejected and counted.  The
update is ``P = P - K S K^T``, symmetrised.

Everything here is pure: time and data come in as arguments; no clock, no
socket, no torch.  Units: mm, mm/s, m/s^2, rad, rad/s, s, ms for ``dts``.
"""

from __future__ import annotations

import math
import os
from array import array
from typing import TYPE_CHECKING

import numpy as np

from fusiond.core.poses import qexp, qlog, qmul, qrot_matrix
from fusiond.shared import GRAVITY  # m/s^2, standard gravity

if TYPE_CHECKING:
    from fusiond.core.noise import NoiseModel

try:  # the covariance step and the Kalman update compiled (setup.py); the methods below are the reference
    from fusiond.core import _ekf
except ImportError:  # not built (no C compiler at install): the pure-Python path, slower
    _ekf = None
if os.environ.get("FUSIOND_PURE_PYTHON"):  # for comparing the two paths, and a fallback if the build misbehaves
    _ekf = None

__all__ = ["Estimator", "N_ERR", "GRAVITY", "M_LEVER", "M_DTS", "KERNEL"]

KERNEL = "c" if _ekf is not None else "python"  # which hot path this process runs (status, start-up log)

# error-state layout: the states with dynamics first (attitude, position, velocity), then those the
# measurements see (yaw offset, lever arm, stereo time offset), then the calibration random walks
XTH, XP, XV, XPSI, XLR, XDTS, XBG, XBA, XEG, XEA = (
    slice(0, 3), slice(3, 6), slice(6, 9), 9, slice(10, 13), 13, slice(14, 17), slice(17, 20), slice(20, 29),
    slice(29, 38))
N_ERR = 38
_DEG = math.pi / 180.0


# ----------------------------------------------------------------------------
# small matrix helpers


def _skew(v) -> np.ndarray:
    return np.array(((0.0, -v[2], v[1]), (v[2], 0.0, -v[0]), (-v[1], v[0], 0.0)))


def _inv3(S: np.ndarray) -> np.ndarray:
    """Inverse of a 3x3 matrix by cofactors (hot path: ~5x numpy.linalg.inv at this size)."""
    (a, b, c), (d, e, f), (g, h, i) = S.tolist()
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    k = 1.0 / (a * A + b * B + c * C)  # 1 / det
    return np.array(((A * k, (c * h - b * i) * k, (b * f - c * e) * k),
                     (B * k, (a * i - c * g) * k, (c * d - a * f) * k),
                     (C * k, (b * g - a * h) * k, (a * e - b * d) * k)))


# ----------------------------------------------------------------------------
# the filter


# mean layout (plain floats in a list; hot path): the error state's order, the quaternion in place of
# dtheta, so mean index = error index + 1 past the attitude
_Q, _P, _V, _PSI, _LR, _DTS, _BG, _BA, _EG, _EA = 0, 4, 7, 10, 11, 14, 15, 18, 21, 30
_NM = 39
_SNAP_PARTS = (9, 3, 3, 3, 3, 3, 3, 3, 3)  # a snapshot's R, w, u, fc, fb, a_prev, g_prev, w_end, alpha
_SNAP_MEAN = _NM + sum(_SNAP_PARTS)  # float64 values before P in a snapshot's buffer
M_LEVER = slice(_LR, _LR + 3)  # the lever arm's place in :attr:`Estimator.m`
M_DTS = _DTS  # the stereo time offset's
_CAL_ERR = slice(9, N_ERR)  # the calibration's error rows: kept across re-initialisations
_KIN = 9  # attitude, position, velocity: the first 9 error rows (reset on re-initialisation)
_NDYN = 9  # the rows of A that are not zero: attitude, position, velocity
_I3 = np.eye(3)
# the flat indices in B (9 x N_ERR) of A T's non-zero entries, in the order propagate_cov computes them
_B_IDX = np.array([r * N_ERR + c for r, c in (
    [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]  # dtheta: -[w]x
    + [(i, 14 + j) for i in range(3) for j in range(3)]  # db_g
    + [(i, 20 + 3 * i + k) for i in range(3) for k in range(3)]  # dE_g: U(u)
    + [(3 + i, 6 + i) for i in range(3)]  # dp: dv
    + [(6 + i, j) for i in range(3) for j in range(3)]  # dv: dtheta
    + [(6 + i, 17 + j) for i in range(3) for j in range(3)]  # dv: db_a
    + [(6 + r, 29 + 3 * j + k) for r in range(3) for j in range(3) for k in range(3)])])  # dv: dE_a
# the flat indices in P of the process noise: the diagonal, then position-velocity and velocity-position
_Q_IDX = np.array([i * (N_ERR + 1) for i in range(N_ERR)] + [(3 + i) * N_ERR + 6 + i for i in range(3)]
                  + [(6 + i) * N_ERR + 3 + i for i in range(3)])


class Estimator:
    """The strapdown error-state Kalman filter of one stylus (see the module docstring).

    Parameters
    ----------
    noise : NoiseModel
        Sensor noise, priors and process noise (:class:`fusiond.core.noise.NoiseModel`).
    lever_mm : sequence of 3 float
        Prior tip position relative to the accelerometer, mm, body axes (the stylus
        design value; body +z runs from the tip to the back end, so about (0, 0, -90)).
    pos_sigma_mm : float
        Stereo fix noise per axis, mm.
    gate_chi2 : float
        Innovations with ``d^2`` above this are rejected (0: no gate).

    Attributes
    ----------
    m : list of float
        The mean (layout in the module docstring).
    P : ndarray [N_ERR, N_ERR]
        Error covariance.
    """

    __slots__ = ("noise", "m", "P", "R", "w", "u", "fc", "fb", "a_prev", "g_prev", "gate", "Rpos",
                 "qc", "_q1", "_q2", "_q3", "_B", "_I", "started", "lever0", "f", "r_alpha", "_r_floor", "_r_floor_var", "_Hpos", "w_end", "alpha", "step_rot",
                 "step_dp")

    def __init__(self, noise: NoiseModel, lever_mm, pos_sigma_mm: float, gate_chi2: float) -> None:
        self.noise = noise
        self.gate = float(gate_chi2)
        self.Rpos = np.eye(3) * float(pos_sigma_mm) ** 2
        self.r_alpha = 1.0 / noise.pos_noise_fixes if noise.pos_noise_fixes else 0.0
        self._r_floor_var = (1e-3 * noise.pos_floor_um) ** 2 * self.r_alpha  # mm^2, added to the diagonal
        self._r_floor = np.eye(3) * self._r_floor_var
        self._Hpos = np.zeros((3, XDTS + 1))  # the compiled stereo update's Jacobian (written by it, read after)
        self.lever0 = tuple(float(x) for x in lever_mm)
        self.m = [0.0] * _NM
        self.m[_Q] = 1.0
        self.m[_LR:_LR + 3] = self.lever0
        self.P = np.zeros((N_ERR, N_ERR))
        n = noise
        cal = np.zeros(N_ERR)
        cal[XBG] = n.gyro_bias0 ** 2
        cal[XEG] = n.gyro_corr0 ** 2
        cal[XBA] = n.accel_bias0 ** 2
        cal[XEA] = n.accel_corr0 ** 2
        cal[XLR] = np.square(n.lever0_mm)
        cal[XPSI] = (n.psi0_deg * _DEG) ** 2
        cal[XDTS] = n.dts0_ms ** 2
        self.P[_CAL_ERR, _CAL_ERR] = np.diag(cal[_CAL_ERR])
        # continuous process noise PSD per error state
        qc = np.zeros(N_ERR)
        qc[XTH] = n.gyro_arw ** 2
        qc[XBG] = n.gyro_bias_rw ** 2
        qc[XEG] = n.corr_rw ** 2
        qc[XV] = (1000.0 * n.accel_vrw) ** 2
        qc[XBA] = n.accel_bias_rw ** 2
        qc[XEA] = n.corr_rw ** 2
        qc[XLR] = n.lever_rw ** 2
        qc[XPSI] = n.psi_rw ** 2
        qc[XDTS] = n.dts_rw ** 2
        self.qc = qc
        # Qd = q1 T + q2 T^2 / 2 + q3 T^3 / 3 at _Q_IDX (the velocity random walk integrated twice)
        self._q1 = np.concatenate([qc, np.zeros(6)])
        self._q2 = np.concatenate([np.zeros(N_ERR), np.full(6, qc[6])])
        self._q3 = np.zeros(N_ERR + 6)
        self._q3[3:6] = qc[6]
        self._B = np.zeros((_NDYN, N_ERR))  # A T, the attitude, position and velocity rows
        self.R = qrot_matrix((1.0, 0.0, 0.0, 0.0))
        self.w = (0.0, 0.0, 0.0)
        self.u = (0.0, 0.0, 0.0)
        self.fc = (0.0, 0.0, GRAVITY)
        self.fb = (0.0, 0.0, GRAVITY)
        self.a_prev = (0.0, 0.0, 0.0)
        self.g_prev = (0.0, 0.0, 0.0)
        self.f = (0.0, 0.0, GRAVITY)
        self.w_end = (0.0, 0.0, 0.0)
        self.alpha = (0.0, 0.0, 0.0)
        self.step_rot = (0.0, 0.0, 0.0)  # the last step's rotation vector w dt, rad, C
        self.step_dp = (0.0, 0.0, 0.0)  # and the accelerometer's displacement, mm, W
        self.started = False

    # ------------------------------------------------------------------
    # start, snapshots

    def start(self, q, tip_mm, v_mm_s, f, g) -> None:
        """Begin a track: orientation ``q`` (C in W), tip position (mm), velocity (mm/s); last IMU sample ``f, g``.

        The calibration part of the state (biases, corrections, lever arm, offsets)
        and its covariance are kept from an earlier track of this stylus; attitude,
        position and velocity restart from their priors.
        """
        m, n = self.m, self.noise
        k = 1.0 / math.sqrt(sum(float(c) * float(c) for c in q))  # a DMP quaternion is unit to ~1e-4 only
        q = tuple(float(c) * k for c in q)
        m[_Q:_Q + 4] = q
        self.R = qrot_matrix(q)
        lr = m[_LR:_LR + 3]
        R = self.R
        m[_P:_P + 3] = [tip_mm[i] - (R[3 * i] * lr[0] + R[3 * i + 1] * lr[1] + R[3 * i + 2] * lr[2]) for i in range(3)]
        m[_V:_V + 3] = v_mm_s
        P = self.P
        P[:_KIN, :] = 0.0
        P[:, :_KIN] = 0.0
        d = np.zeros(_KIN)
        d[XTH] = (n.att0_deg * _DEG) ** 2
        d[XP] = n.pos0_mm ** 2
        d[XV] = n.vel0_mm_s ** 2
        P[:_KIN, :_KIN] = np.diag(d)
        # p = tip - R r: the accelerometer's position is as uncertain as the lever arm makes it,
        # P_pp = s^2 I + R P_rr R^T, P_pr = -R P_rr (else one fix would "measure" the lever arm)
        Rm = np.array(self.R).reshape(3, 3)
        Prr = P[XLR, XLR]
        P[XP, XP] += Rm @ Prr @ Rm.T
        P[XP, XLR] = -Rm @ Prr
        P[XLR, XP] = P[XP, XLR].T
        self.g_prev = (float(g[0]), float(g[1]), float(g[2]))
        self.w_end = tuple(self.g_prev[i] - m[_BG + i] for i in range(3))
        self.alpha = (0.0, 0.0, 0.0)
        self.f = (float(f[0]), float(f[1]), float(f[2]))
        self._forces(self.f)
        self.a_prev = self._accel()
        self.started = True

    def forget(self, names) -> None:
        """Return calibration states to their priors (mean and covariance, no cross-covariance).

        ``names``: any of ``"yaw_offset"`` (the DMP's heading reference), ``"gyro_bias"``,
        ``"accel_bias"``, ``"stereo_offset"``.  For a controller restart: the DMP's yaw reference
        restarts with it, a power-cycled MPU-6050 comes up with other turn-on biases, and the
        re-aligned clock moves the stereo time offset by its new minimum-latency bias.
        """
        n = self.noise
        table = {"yaw_offset": (slice(_PSI, _PSI + 1), slice(XPSI, XPSI + 1), (n.psi0_deg * _DEG) ** 2),
                 "gyro_bias": (slice(_BG, _BG + 3), XBG, n.gyro_bias0 ** 2),
                 "accel_bias": (slice(_BA, _BA + 3), XBA, n.accel_bias0 ** 2),
                 "stereo_offset": (slice(_DTS, _DTS + 1), slice(XDTS, XDTS + 1), n.dts0_ms ** 2)}
        P = self.P
        for name in names:
            ms, es, var = table[name]
            self.m[ms] = [0.0] * (ms.stop - ms.start)
            P[es, :] = 0.0
            P[:, es] = 0.0
            k = np.arange(es.start, es.stop)
            P[k, k] = var

    def snapshot(self) -> tuple:
        """Everything a rewind must restore, a copy: ``(buffer, f, Rpos)``.

        ``buffer``: the float64 values of ``m``, ``R``, ``w``, ``u``, ``fc``, ``fb``, ``a_prev``,
        ``g_prev``, ``w_end``, ``alpha`` and then ``P`` (row-major), in one bytes object; ``f`` and
        ``Rpos`` by reference (they are replaced, never changed in place).  One object rather than
        ~50 (a list of floats, nine tuples, ``P``'s bytes): a snapshot is taken at every covariance
        step and fix tick and freed cold as the history moves on; an ``ndarray.copy`` of ``P`` went through
        numpy's generic copy (~10k instructions a time).  Compiled when built (``_ekf.snapshot``,
        and ``_ekf.run_span`` for the snapshots of its covariance steps), the same bytes.
        """
        if _ekf is not None:
            return _ekf.snapshot(self.m, self.R, self.w, self.u, self.fc, self.fb, self.a_prev, self.g_prev,
                                 self.w_end, self.alpha, self.P, self.f, self.Rpos)
        mean = array("d", self.m)
        for part in (self.R, self.w, self.u, self.fc, self.fb, self.a_prev, self.g_prev, self.w_end, self.alpha):
            mean.extend(part)
        return (mean.tobytes() + self.P.tobytes(), self.f, self.Rpos)

    def restore(self, snap: tuple) -> None:
        """Return to a :meth:`snapshot` (its values are copied, so the snapshot stays valid)."""
        buf, self.f, self.Rpos = snap
        if _ekf is not None:
            (self.R, self.w, self.u, self.fc, self.fb, self.a_prev, self.g_prev, self.w_end,
             self.alpha) = _ekf.restore(buf, self.m, self.P)
            return
        v = memoryview(buf)
        d = v[:_SNAP_MEAN * 8].cast("d").tolist()
        self.m[:] = d[:_NM]
        parts = []
        i = _NM
        for n in _SNAP_PARTS:
            parts.append(tuple(d[i:i + n]))
            i += n
        self.R, self.w, self.u, self.fc, self.fb, self.a_prev, self.g_prev, self.w_end, self.alpha = parts
        memoryview(self.P).cast("B")[:] = v[_SNAP_MEAN * 8:]  # P is C-contiguous float64: the bytes back in place

    # ------------------------------------------------------------------
    # strapdown (mean, per tick)

    def _forces(self, f) -> None:
        """``f_b = f - b_a`` and ``f_C = (I + E_a) f_b`` from the specific force (m/s^2)."""
        m = self.m
        b0, b1, b2 = f[0] - m[_BA], f[1] - m[_BA + 1], f[2] - m[_BA + 2]
        e = m[_EA:_EA + 9]
        self.fb = (b0, b1, b2)
        self.fc = (b0 + e[0] * b0 + e[1] * b1 + e[2] * b2,
                   b1 + e[3] * b0 + e[4] * b1 + e[5] * b2,
                   b2 + e[6] * b0 + e[7] * b1 + e[8] * b2)

    def _accel(self):
        """``a = 1000 (R f_C - G e_z)``, mm/s^2, W."""
        R, c = self.R, self.fc
        return (1000.0 * (R[0] * c[0] + R[1] * c[1] + R[2] * c[2]),
                1000.0 * (R[3] * c[0] + R[4] * c[1] + R[5] * c[2]),
                1000.0 * (R[6] * c[0] + R[7] * c[1] + R[8] * c[2] - GRAVITY))

    def propagate(self, dt: float, f, g) -> None:
        """One IMU step of ``dt`` s with specific force ``f`` (m/s^2) and angular rate ``g`` (rad/s), body B.

        Compiled when built (``_ekf.strapdown``, the same arithmetic), :meth:`_propagate_py` otherwise.
        """
        if _ekf is None:
            self._propagate_py(dt, f, g)
            return
        (self.R, self.u, self.w, self.w_end, self.alpha, self.fb, self.fc, self.a_prev, self.step_rot,
         self.step_dp) = _ekf.strapdown(self.m, self.g_prev, g, f, self.w_end, self.a_prev, dt)
        self.g_prev = (g[0], g[1], g[2])
        self.f = f

    def run_span(self, dts: list, fs: list, gs: list, rots: list, ts: list, j0: int, j1: int, t_cov: int,
                 step_us: int, rej: tuple, base: int, snap_k: list, snap_v: list, fix_last: bool = False) -> int:
        """Ticks ``j0 .. j1-1`` of the lists with no fix and no correction, as :class:`~fusiond.core.timeline.Timeline` runs them.

        Per tick the mean step (:meth:`propagate`, its rotation into ``rots[j]``); at a tick due a
        covariance step (``ts[j] - t_cov >= step_us``, us) the step over ``T = (ts[j] - t_cov) 1e-6`` s
        (:meth:`propagate_cov`), ``t_cov = ts[j]``, and the tick's snapshot appended: ``base + j`` to
        ``snap_k``, ``(snapshot, ts[j], rej)`` to ``snap_v``.  With ``fix_last`` the last tick carries
        fixes: its mean step and its covariance step whatever the interval, no snapshot (the caller
        applies the fixes and takes it).  Returns the new ``t_cov``.  One compiled call for the span
        (``_ekf.run_span``: the same kernels in the same order, so the same state), or the calls of the
        methods when the kernel is not built.
        """
        if _ekf is None:
            for j in range(j0, j1):
                self._propagate_py(dts[j], fs[j], gs[j])
                rots[j] = self.step_rot
                t = ts[j]
                fixed = fix_last and j == j1 - 1
                if fixed or t - t_cov >= step_us:
                    self._propagate_cov_py((t - t_cov) * 1e-6)
                    t_cov = t
                    if not fixed:
                        snap_k.append(base + j)
                        snap_v.append((self.snapshot(), t, rej))
            return t_cov
        t_cov, r = _ekf.run_span(self.m, self.g_prev, self.w_end, self.a_prev, dts, fs, gs, rots, ts, j0, j1, t_cov,
                                 step_us, self.P, self._q1, self._q2, self._q3, self.Rpos, rej, base, snap_k, snap_v,
                                 fix_last)
        if r is not None:
            (self.R, self.u, self.w, self.w_end, self.alpha, self.fb, self.fc, self.a_prev, self.step_rot,
             self.step_dp) = r
            g = gs[j1 - 1]
            self.g_prev = (g[0], g[1], g[2])
            self.f = fs[j1 - 1]
        return t_cov

    def _propagate_py(self, dt: float, f, g) -> None:
        """The strapdown step of :meth:`propagate` (module docstring), the reference."""
        m = self.m
        gp = self.g_prev
        u0 = 0.5 * (gp[0] + g[0]) - m[_BG]  # u = (g_prev + g) / 2 - b_g
        u1 = 0.5 * (gp[1] + g[1]) - m[_BG + 1]
        u2 = 0.5 * (gp[2] + g[2]) - m[_BG + 2]
        e = m[_EG:_EG + 9]
        w0 = u0 + e[0] * u0 + e[1] * u1 + e[2] * u2  # w = (I + E_g) u
        w1 = u1 + e[3] * u0 + e[4] * u1 + e[5] * u2
        w2 = u2 + e[6] * u0 + e[7] * u1 + e[8] * u2
        g0, g1, g2 = g[0] - m[_BG], g[1] - m[_BG + 1], g[2] - m[_BG + 2]
        we = (g0 + e[0] * g0 + e[1] * g1 + e[2] * g2,  # the rate at this sample, (I + E_g)(g - b_g)
              g1 + e[3] * g0 + e[4] * g1 + e[5] * g2,
              g2 + e[6] * g0 + e[7] * g1 + e[8] * g2)
        wp = self.w_end
        self.alpha = ((we[0] - wp[0]) / dt, (we[1] - wp[1]) / dt, (we[2] - wp[2]) / dt)  # rad/s^2
        self.w_end = we
        q = qmul((m[0], m[1], m[2], m[3]), qexp(w0 * dt, w1 * dt, w2 * dt))  # q <- q Exp(w dt)
        s = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        q = (q[0] * s, q[1] * s, q[2] * s, q[3] * s)
        m[0], m[1], m[2], m[3] = q
        self.R = qrot_matrix(q)
        self.u = (u0, u1, u2)
        self.w = (w0, w1, w2)
        self.g_prev = (g[0], g[1], g[2])
        self.f = f
        self._forces(f)
        a = self._accel()
        ap = self.a_prev
        h = 0.5 * dt
        m0, m1, m2 = h * (ap[0] + a[0]), h * (ap[1] + a[1]), h * (ap[2] + a[2])  # dv = (a_prev + a) dt / 2
        d0, d1, d2 = (m[_V] + 0.5 * m0) * dt, (m[_V + 1] + 0.5 * m1) * dt, (m[_V + 2] + 0.5 * m2) * dt
        m[_P] += d0  # p += v dt + (a_prev + a) dt^2 / 4
        m[_P + 1] += d1
        m[_P + 2] += d2
        self.step_rot = (w0 * dt, w1 * dt, w2 * dt)
        self.step_dp = (d0, d1, d2)
        m[_V] += m0
        m[_V + 1] += m1
        m[_V + 2] += m2
        self.a_prev = a

    def apply_correction(self, dtheta, dp) -> None:
        """Add a learned correction to the tick just propagated: ``q <- q Exp(dtheta)`` (rad, C), ``p <- p + dp`` (mm, W).

        The residual cells' output (:mod:`fusiond.core.residual`): what the strapdown increment
        of this tick missed, by their training.
        """
        m = self.m
        if dtheta is not None:
            q = qmul((m[0], m[1], m[2], m[3]), qexp(float(dtheta[0]), float(dtheta[1]), float(dtheta[2])))
            s = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            m[0], m[1], m[2], m[3] = q[0] * s, q[1] * s, q[2] * s, q[3] * s
            self.R = qrot_matrix((m[0], m[1], m[2], m[3]))
            self.a_prev = self._accel()
        if dp is not None:
            m[_P] += float(dp[0])
            m[_P + 1] += float(dp[1])
            m[_P + 2] += float(dp[2])

    # ------------------------------------------------------------------
    # covariance (per interval)

    def propagate_cov(self, T: float) -> None:
        """Propagate ``P`` over the last ``T`` s (compiled when built; :meth:`_propagate_cov_py` otherwise)."""
        if _ekf is not None:
            _ekf.propagate_cov(self.P, self.m, self.R, self.w, self.u, self.fc, self.fb, T, self._q1, self._q2,
                               self._q3)
        else:
            self._propagate_cov_py(T)

    def _propagate_cov_py(self, T: float) -> None:
        """Propagate ``P`` over the last ``T`` s with the Jacobian at the current state (module docstring).

        Only the attitude, position and velocity rows of ``A`` are not zero, so with
        ``B = A T`` (those 9 rows) the first-order step ``F = I + B`` costs 9 x 38 products::

            P <- P + B P + (B P)^T + B P B^T + Qd

        with ``Qd`` the white-noise integrals: ``Qc T`` on the diagonal, and for the
        velocity random walk ``q`` the double integrator's ``q T^3 / 3`` (position) and
        ``q T^2 / 2`` (position-velocity).  The second-order and cross terms left out are
        below 1e-3 of those kept for ``T`` <= 10 ms and rates of a few rad/s.
        """
        if T <= 0.0:
            return
        m = self.m
        w0, w1, w2 = self.w
        c0, c1, c2 = self.fc
        u0, u1, u2 = self.u
        f0, f1, f2 = self.fb
        e = m[_EG:_EG + 9]
        a = m[_EA:_EA + 9]
        k = 1000.0 * T
        R = self.R
        rows = ((R[0], R[1], R[2]), (R[3], R[4], R[5]), (R[6], R[7], R[8]))
        # the non-zero entries of B = A T in the order of _B_IDX (plain floats: one array write, hot path)
        v = [w2 * T, -w1 * T, -w2 * T, w0 * T, w1 * T, -w0 * T,  # dtheta' = -[w]x dtheta
             -T * (1.0 + e[0]), -T * e[1], -T * e[2], -T * e[3], -T * (1.0 + e[4]), -T * e[5],  # - (I + E_g) db_g
             -T * e[6], -T * e[7], -T * (1.0 + e[8]),
             u0 * T, u1 * T, u2 * T, u0 * T, u1 * T, u2 * T, u0 * T, u1 * T, u2 * T,  # + U(u) dE_g
             T, T, T]  # dp' = dv
        for r0, r1, r2 in rows:  # dv' = 1000 (-R [f_C]x dtheta ...
            v += (-k * (r1 * c2 - r2 * c1), -k * (r2 * c0 - r0 * c2), -k * (r0 * c1 - r1 * c0))
        for r0, r1, r2 in rows:  # ... - R (I + E_a) db_a ...
            v += (-k * (r0 * (1.0 + a[0]) + r1 * a[3] + r2 * a[6]), -k * (r0 * a[1] + r1 * (1.0 + a[4]) + r2 * a[7]),
                  -k * (r0 * a[2] + r1 * a[5] + r2 * (1.0 + a[8])))
        for r0, r1, r2 in rows:  # ... + R U(f_b) dE_a): R[r, j] f_b[k] at column 3j + k
            k0, k1, k2 = k * r0, k * r1, k * r2
            v += (k0 * f0, k0 * f1, k0 * f2, k1 * f0, k1 * f1, k1 * f2, k2 * f0, k2 * f1, k2 * f2)
        B = self._B
        B.ravel()[_B_IDX] = v
        P = self.P
        X = B @ P  # B P: the rows of the dynamic states
        P[:_NDYN, :] += X
        P[:, :_NDYN] += X.T
        P[:_NDYN, :_NDYN] += X @ B.T
        # Qd: Qc T on the diagonal, and the double integrator's q T^3 / 3 (position), q T^2 / 2 (position-velocity)
        P.ravel()[_Q_IDX] += self._q1 * T + self._q2 * (T * T / 2.0) + self._q3 * (T ** 3 / 3.0)

    # ------------------------------------------------------------------
    # measurements

    def _update(self, H: np.ndarray, y: np.ndarray, Rm: np.ndarray) -> float | None:
        """Kalman update with innovation ``y``; returns its ``d^2``, or None when gated out (nothing changed).

        Compiled when built (``_ekf.update``), :meth:`_update_py` otherwise; the error
        estimate is then added to the mean (:meth:`_inject`).
        """
        if _ekf is not None:
            r = _ekf.update(self.P, H, y, Rm, self.gate)
        else:
            r = self._update_py(H, y, Rm)
        if r is None:
            return None
        self._inject(r[1])
        return r[0]

    def _update_py(self, H: np.ndarray, y: np.ndarray, Rm: np.ndarray):
        """The update of ``P`` (in place); ``(d^2, dx)`` with ``dx`` the error estimate (list), or None when gated out.

        ``H`` (3 x k) covers the first ``k`` error states only (the layout puts every state a
        measurement sees first), so ``P H^T`` is ``P[:, :k] H^T``.
        """
        k = H.shape[1]
        P = self.P
        PHt = P[:, :k] @ H.T
        Si = _inv3(H @ PHt[:k] + Rm)
        d2 = float(y @ Si @ y)  # Mahalanobis distance of the innovation
        if self.gate > 0.0 and d2 > self.gate:
            return None
        K = PHt @ Si
        P -= K @ PHt.T  # P <- P - K S K^T = (I - K H) P
        P += P.T  # symmetrised: P <- (P + P^T) / 2
        P *= 0.5
        return d2, (K @ y).tolist()

    def _inject(self, d: list) -> None:
        """Add the error estimate ``d`` (N_ERR floats) to the mean (attitude through ``q <- q Exp(dtheta)``).

        Compiled when built (``_ekf.inject``), :meth:`_inject_py` otherwise.
        """
        if _ekf is None:
            self._inject_py(d)
        else:
            self.R, self.fb, self.fc, self.a_prev = _ekf.inject(self.m, d, self.f)

    def _inject_py(self, d: list) -> None:
        """The reference of :meth:`_inject`."""
        m = self.m
        q = qmul((m[0], m[1], m[2], m[3]), qexp(d[0], d[1], d[2]))
        s = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        m[0], m[1], m[2], m[3] = q[0] * s, q[1] * s, q[2] * s, q[3] * s
        for k in range(3, N_ERR):  # mean index = error index + 1
            m[k + 1] += d[k]
        self.R = qrot_matrix((m[0], m[1], m[2], m[3]))
        self._forces(self.f)  # the state changed: the sample's derived quantities follow it
        self.a_prev = self._accel()

    def update_orientation(self, q_m, dt: float, lag_sigma_s: float | None = None, D=None,
                           back: float = 0.0) -> float | None:
        """A DMP quaternion ``q_m`` (C in D) for the instant ``dt`` s after the current tick.

        With ``D`` (wxyz) the fix is for an instant ``back`` s before the current tick: ``D`` is
        the strapdown rotation from the tick nearest that instant to the current one, and
        ``dt`` the instant minus that earlier tick.  Then (``C = D^-1 Exp(w dt)``)::

            h = Rz(-psi) R C          H: dtheta R(C)^T,  db_g R(C)^T (I + E_g) back

        (``R_true C = R C Exp(R(C)^T dtheta)``; the attitude error back then differs from
        today's by what the gyro bias error turned since, ``dtheta' = -(I + E_g) db_g``).

        Returns the innovation's ``d^2``, or None when the gate rejected it.  Compiled when
        built (``_ekf.dmp_update``, the same model), :meth:`_orientation_model_py` otherwise.
        """
        w = self.w
        n = self.noise
        lag = n.dmp_lag_sigma_ms * 1e-3 if lag_sigma_s is None else lag_sigma_s
        var = (n.dmp_sigma_deg * _DEG) ** 2 + (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]) * lag * lag
        if _ekf is None:
            H, y = self._orientation_model_py(q_m, dt, D, back)
            return self._update(H, y, np.eye(3) * var)
        r = _ekf.dmp_update(self.P, self.m, w, q_m, dt, D, back, var, self.gate)
        if r is None:
            return None
        self._inject(r[1])
        return r[0]

    def _orientation_model_py(self, q_m, dt: float, D, back: float):
        """``(H, y)`` of a DMP fix (:meth:`update_orientation`), the reference."""
        m = self.m
        w = self.w
        c = qexp(w[0] * dt, w[1] * dt, w[2] * dt)
        if D is not None:
            c = qmul((D[0], -D[1], -D[2], -D[3]), c)  # C = D^-1 Exp(w dt)
        q = qmul((m[0], m[1], m[2], m[3]), c)  # R Exp(w dt), or R C
        half = -0.5 * m[_PSI]
        h = qmul((math.cos(half), 0.0, 0.0, math.sin(half)), q)  # h = Rz(-psi) R Exp(w dt)
        hinv = (h[0], -h[1], -h[2], -h[3])
        y = np.array(qlog(qmul(hinv, tuple(q_m))))  # r = Log(h^T R_m)
        Rh = qrot_matrix(h)
        if D is None:
            H = np.zeros((3, XPSI + 1))
            H[:, XTH] = _I3
        else:
            H = np.zeros((3, XBG.stop))
            Ct = np.array(qrot_matrix(c)).reshape(3, 3).T
            H[:, XTH] = Ct
            H[:, XBG] = (Ct @ (_I3 + np.array(m[_EG:_EG + 9]).reshape(3, 3))) * back
        H[:, XPSI] = (-Rh[6], -Rh[7], -Rh[8])  # -h^T e_z: the world up axis in C
        return H, y

    def tip(self, dt: float = 0.0):
        """Tip position (mm, W) ``dt`` s after the current tick: ``p + v dt + R Exp(w dt) r``."""
        m = self.m
        w = self.w
        R = qrot_matrix(qmul((m[0], m[1], m[2], m[3]), qexp(w[0] * dt, w[1] * dt, w[2] * dt))) if dt else self.R
        r0, r1, r2 = m[_LR], m[_LR + 1], m[_LR + 2]
        return (m[_P] + m[_V] * dt + R[0] * r0 + R[1] * r1 + R[2] * r2,
                m[_P + 1] + m[_V + 1] * dt + R[3] * r0 + R[4] * r1 + R[5] * r2,
                m[_P + 2] + m[_V + 2] * dt + R[6] * r0 + R[7] * r1 + R[8] * r2)

    def tip_velocity(self):
        """Tip velocity (mm/s, W): ``v + R (w x r)``."""
        m = self.m
        w = self.w
        r0, r1, r2 = m[_LR], m[_LR + 1], m[_LR + 2]
        c0, c1, c2 = w[1] * r2 - w[2] * r1, w[2] * r0 - w[0] * r2, w[0] * r1 - w[1] * r0  # w x r
        R = self.R
        return (m[_V] + R[0] * c0 + R[1] * c1 + R[2] * c2,
                m[_V + 1] + R[3] * c0 + R[4] * c1 + R[5] * c2,
                m[_V + 2] + R[6] * c0 + R[7] * c1 + R[8] * c2)

    def update_position(self, z, dt: float) -> tuple[float | None, np.ndarray]:
        """A stereo tip fix ``z`` (mm, W) for the instant ``dt`` s after the current tick.

        The fix noise ``R`` (3x3, mm^2) is learned from the post-fit residuals
        ``e = z - h(x+)``, whose covariance is ``R - H P+ H^T``::

            R <- (1 - a) R + a (e e^T + H P+ H^T),   a = 1 / pos_noise_fixes

        (residual-based adaptive estimation), which follows a rig's anisotropic noise
        (depth several times the lateral) without configuration.

        Returns ``(d2, y)``: the innovation's ``d^2`` (None when gated out) and the innovation (mm).
        Compiled when built (``_ekf.pos_update`` and ``_ekf.pos_noise``, the same model),
        :meth:`_update_position_py` otherwise.
        """
        if _ekf is None:
            return self._update_position_py(z, dt)
        H = self._Hpos
        r, y = _ekf.pos_update(self.P, self.m, self.R, self.w, z, dt, self.Rpos, self.gate, H)
        if r is None:
            return None, y
        self._inject(r[1])
        if self.r_alpha > 0.0:
            Rn = self.Rpos.copy()  # a new array: snapshots hold the one before
            _ekf.pos_noise(Rn, self.P, H, self.m, self.R, self.w, z, dt, self.r_alpha, self._r_floor_var)
            self.Rpos = Rn
        return r[0], y

    def _update_position_py(self, z, dt: float) -> tuple[float | None, np.ndarray]:
        """The reference of :meth:`update_position`."""
        m = self.m
        dtp = dt + m[_DTS] * 1e-3  # the sample instant, corrected by the stereo time offset
        h = self.tip(dtp)
        y = np.array((z[0] - h[0], z[1] - h[1], z[2] - h[2]))
        R = np.array(self.R).reshape(3, 3)
        w = self.w
        Rp = np.array(qrot_matrix(qmul((m[0], m[1], m[2], m[3]), qexp(w[0] * dtp, w[1] * dtp, w[2] * dtp)))).reshape(3, 3)
        rw = Rp @ np.array(m[_LR:_LR + 3])  # the lever arm in W at the fix's instant
        vt = self.tip_velocity()
        H = np.zeros((3, XDTS + 1))
        H[:, XP] = _I3
        H[:, XV] = _I3 * dtp
        H[:, XTH] = -(_skew(rw) @ R)  # d(R Exp(dtheta) Exp(w dt) r) = -[R' r]x R dtheta
        H[:, XLR] = Rp
        H[:, XDTS] = (vt[0] * 1e-3, vt[1] * 1e-3, vt[2] * 1e-3)  # mm per ms of time offset
        d2 = self._update(H, y, self.Rpos)
        if d2 is not None and self.r_alpha > 0.0:
            h = self.tip(dt + m[_DTS] * 1e-3)
            e = np.array((z[0] - h[0], z[1] - h[1], z[2] - h[2]))  # post-fit residual
            k = H.shape[1]
            Rn = (1.0 - self.r_alpha) * self.Rpos + self.r_alpha * (np.outer(e, e) + H @ self.P[:k, :k] @ H.T)
            self.Rpos = 0.5 * (Rn + Rn.T) + self._r_floor
        return d2, y

    # ------------------------------------------------------------------
    # outputs

    def orientation(self):
        """Orientation of C in W (w, x, y, z) at the current tick, w >= 0."""
        m = self.m
        return (m[0], m[1], m[2], m[3]) if m[0] >= 0.0 else (-m[0], -m[1], -m[2], -m[3])

    def ahead(self, d: float):
        """Tip position (mm) and orientation ``d`` s after the current tick, extrapolated to second order.

        ``phi = w d + alpha d^2 / 2`` from the rate at the sample and its change per step,
        ``q(d) = q Exp(phi)``, ``tip(d) = p + v d + a d^2 / 2 + R(q(d)) r``.  Used to
        publish the pose at the IMU sample's instant from a state that lags it by the
        sensors' filter delay.
        """
        if _ekf is not None:
            return _ekf.ahead(self.m, self.w_end, self.alpha, self.a_prev, d)  # the same, compiled
        return self._ahead_py(d)

    def _ahead_py(self, d: float):
        """The reference of :meth:`ahead`."""
        m = self.m
        w, al = self.w_end, self.alpha
        h = 0.5 * d * d
        q = qmul((m[0], m[1], m[2], m[3]), qexp(w[0] * d + al[0] * h, w[1] * d + al[1] * h, w[2] * d + al[2] * h))
        if q[0] < 0.0:
            q = (-q[0], -q[1], -q[2], -q[3])
        R = qrot_matrix(q)
        a = self.a_prev
        r0, r1, r2 = m[_LR], m[_LR + 1], m[_LR + 2]
        tip = (m[_P] + m[_V] * d + a[0] * h + R[0] * r0 + R[1] * r1 + R[2] * r2,
               m[_P + 1] + m[_V + 1] * d + a[1] * h + R[3] * r0 + R[4] * r1 + R[5] * r2,
               m[_P + 2] + m[_V + 2] * d + a[2] * h + R[6] * r0 + R[7] * r1 + R[8] * r2)
        return tip, q

    def inflate_attitude(self, deg: float) -> None:
        """Widen the attitude covariance (a track that lost its DMP fixes: re-acquire)."""
        for i in range(3):
            self.P[i, i] += (deg * _DEG) ** 2

    def inflate_kinematics(self, pos_mm: float, vel_mm_s: float) -> None:
        """Widen the position and velocity covariance (a track that lost its fixes: re-acquire)."""
        P = self.P
        for i in range(3):
            P[3 + i, 3 + i] += pos_mm ** 2
            P[6 + i, 6 + i] += vel_mm_s ** 2
