"""The learned cascade as a tracker's pose engine: the paper's four-case tick with the ONNX cells.

``FusionConfig(estimator="cascade")`` (and :meth:`FusionConfig.paper`).  Per IMU tick:

* only IMU: the cells predict both increments; pose = previous pose + increments;
* a stereo fix for this tick: predict the orientation increment only, take the fixed position;
* a DMP fix for this tick: predict the position increment only, take the fixed orientation;
* both: take both, predict nothing.

Orientation increments are ``[dyaw, dpitch, droll]`` deg added in Euler angles (yaw kept
unwrapped internally); position increments mm.  Fixes for past instants (the usual case for
vision) re-anchor the track through :class:`~fusiond.core.history.TickHistory`: a constant
shift of the ticks since the fix (no cell re-runs).

Initialisation (the paper): N = m + n - 1 raw IMU samples, the orientation at each from the
DMP fixes (yaw unwrapped), the feature rows, Gamma from the stereo fixes, and the whole
PCasLSTM run once (``PositionModel.initialize``) to fill the last unit's auxiliary window.

Deviations from the paper (defaults; ``FusionConfig.paper()`` turns them off), measured in
docs/LEARNING.md:

* ``reinit_on_fix``: every stereo fix placed by sample time re-runs the whole cascade on the
  last N feature rows with Gamma from the fixes (:meth:`CascadeEngine.refresh`);
* ``gamma_smooth_s``: Gamma's ``y_prev`` from a least-squares quadratic through the fixes of
  the last 0.4 s instead of lines between two fixes;
* ``velocity_bias_gain``: an integral correction of the re-estimated increments by the fix
  innovations (a per-device accelerometer bias);
* ``coast_tau_s`` / ``coast_after_s``: the auxiliary (velocity-like) window decays while no
  stereo fix comes, so occlusions coast to rest;
* ``adaptive_fix_gain``: late stereo fixes blended per axis with ``K = 1 - R / S``, the Kalman
  gain of a fix of measured noise ``R`` against the track;
* ``defer_fix_work``: the refresh a stereo fix triggers runs after the next tick's pose.

(The experiment flags measured no better and left off, ``velocity_feedback``,
``pos_fix_gain``, ``selffed_bias_gain`` and ``refresh_every``, were removed; their figures
stay in docs/LEARNING.md.)
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from fusiond.core.buffers import FIX_KEEP, RecentFixes, Ring
from fusiond.core.history import APPLIED, TOO_OLD, TickHistory
from fusiond.core.poses import wrap180, ypr_to_quat
from fusiond.protocol.messages import M_ORI, M_POS

__all__ = ["CascadeEngine"]

_DEG = 180.0 / math.pi
_RAD = math.pi / 180.0


class CascadeEngine:
    """The cascade cells' pose state of one stylus, driven by its :class:`~fusiond.core.tracker.Tracker`.

    Parameters
    ----------
    host : Tracker
        Read for the stream state it owns: ``period`` (us), ``last_t``, ``pos_fixes``,
        ``ori_fixes``, ``counts`` (the engine adds ``refreshes``, ``rewinds_pos``,
        ``rewinds_ori``, ``fix_too_old``, ``fix_too_far_ahead``).
    config : FusionConfig
    cells : CellSet
    gamma_fn : callable
        ``gamma_steps(kind, y_prev [B, 2, 3], n, N, rng) -> [B, N, 3]``.
    rng : numpy.random.Generator
        For the ``random`` Gamma.
    """

    one_stage = False  # the cells' stages between begin and finish (run_ticks)
    merges = False  # its cells step one IMU period: a merged sample (overload) is bridged, saving nothing

    def __init__(self, host, config, cells, gamma_fn, rng) -> None:
        self.host = host
        self._ocell = cells.orientation
        self._pcell = cells.position
        self._gamma_fn = gamma_fn
        self._rng = rng
        self.m_o = int(self._ocell.m)
        self.m_p = int(self._pcell.m)
        self.n_p = int(self._pcell.n)
        self.N = self.m_p + self.n_p - 1
        self.n_raw = max(self.N, self.m_o)
        probe = ((0.0, 0.0, 9.80665), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
        f_o = int(np.asarray(self._ocell.features(*probe)).shape[-1])
        f_p = int(np.asarray(self._pcell.features(*probe)).shape[-1])
        self._orow = np.zeros(f_o, dtype=np.float32)
        self._prow = np.zeros(f_p, dtype=np.float32)
        self.o_ring = Ring(self.m_o, f_o)
        self.p_ring = Ring(self.m_p, f_p)
        self.pN_ring = Ring(self.N, f_p)  # the last N position feature rows, for re-initialising on fixes
        self.aux = Ring(self.m_p, 3)
        self._raw_t = np.zeros(self.n_raw, dtype=np.int64)
        self._raw_ag = np.zeros((self.n_raw, 6), dtype=np.float64)
        self._raw_count = 0

        rate = float(config.max_imu_rate_hz)
        self.history = TickHistory(max(4, int(math.ceil(config.history_s * rate)) + 2))
        self._init_min_fixes = min(int(config.init_min_pos_fixes), FIX_KEEP)
        self._future_us = int(config.max_future_s * 1e6)
        self._rewind = bool(config.rewind)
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
        self._defer = bool(config.defer_fix_work)
        self._vcorr = np.zeros(3)  # mm per IMU step added to the refreshed increments
        self._t_fix_p: int | None = None  # sample instant of the previous position fix applied
        self._yprev = np.zeros((1, 2, 3), dtype=np.float32)

        self.p = np.zeros(3)  # mm, ENU
        self.ypr = np.zeros(3)  # deg, yaw unwrapped
        self.q = (1.0, 0.0, 0.0, 0.0)
        self._dypr_last = np.zeros(3)
        self.flag = 0  # fix flags owed to the next pose (late fixes re-anchored)
        self._pend: tuple[list, list] = ([], [])  # pending fixes (t, value) per kind, sorted by t
        self._late: list = []  # (kind, t, value) overtaken pending fixes to place after the tick
        self._t_cur = 0
        self._a = self._g = (0.0, 0.0, 0.0)
        self._take = [None, None]
        self.need_o = False
        self.need_p = False

    # ------------------------------------------------------------------
    # cell inputs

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
    # initialisation

    def reset(self) -> None:
        """Forget the track (the tracker re-initialises); fixes and calibration stay with the tracker."""
        self._raw_count = 0
        self.o_ring.count = 0
        self.p_ring.count = 0
        self.pN_ring.count = 0
        self.aux.count = 0
        self.history.clear()
        self._pend[0].clear()
        self._pend[1].clear()
        self._late.clear()
        self.flag = 0

    def raw(self, t: int, a, g) -> None:
        """One IMU sample while initializing."""
        k = self._raw_count % self.n_raw
        self._raw_t[k] = t
        self._raw_ag[k] = (a[0], a[1], a[2], g[0], g[1], g[2])
        self._raw_count += 1

    def ready(self, t: int) -> bool:
        """True when the cascade can start at tick ``t`` (N raw samples, enough stereo fixes)."""
        return self._raw_count >= self.n_raw and len(self.host.pos_fixes.t) >= self._init_min_fixes

    def start(self, t: int) -> None:
        """Fill the windows from the raw samples, run the whole PCasLSTM once, set the initial pose."""
        host = self.host
        nr = self.n_raw
        order = (np.arange(nr) + self._raw_count) % nr  # oldest first
        ts = self._raw_t[order]
        ag = self._raw_ag[order]
        # orientation at every sample from the DMP fixes (yaw unwrapped along the fixes)
        fx = host.ori_fixes
        yaw_unwrapped = np.unwrap(np.array([v[0] for v in fx.v]) * _RAD) * _DEG
        unwrapped = RecentFixes()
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
        span = self.n_p * host.period
        pf = host.pos_fixes
        p3, p2, p1 = pf.at(t_end - 3 * span), pf.at(t_end - 2 * span), pf.at(t_end - span)
        y_prev = np.array([[p2 - p3, p1 - p2]], dtype=np.float32)
        gam = self._gamma_fn(self._pcell.gamma, y_prev, self.n_p, self.N, self._rng)
        win = np.ascontiguousarray(p_rows[-self.N :][None], dtype=np.float32)
        aux0 = np.asarray(self._pcell.initialize(win, np.ascontiguousarray(gam, dtype=np.float32)))[0]
        self.aux.fill(aux0.astype(np.float32))
        # initial pose: the newest DMP orientation, the newest fix extrapolated with the two newest fixes' velocity
        self.ypr[:] = yprs[-1]
        self.ypr[0] = wrap180(self.ypr[0])
        self.q = ypr_to_quat(*self.ypr)
        p_new = pf.v[-1].copy()
        if len(pf.t) >= 2 and 0 < pf.t[-1] - pf.t[-2] <= 4 * span:
            vel = (pf.v[-1] - pf.v[-2]) / (pf.t[-1] - pf.t[-2])  # mm/us between the two newest fixes
            p_new += vel * (t_end - pf.t[-1])  # p = p_f + v (t - t_f)
        self.p[:] = p_new
        self._dypr_last[:] = 0.0
        self.history.clear()
        self._t_fix_p = None
        self._t_cur = int(ts[-1])
        self.history.push(int(ts[-1]), self.p, self.ypr, self.aux.last(), self._dypr_last, anch_p=False, anch_o=False)
        self._pend[0].clear()
        self._pend[1].clear()
        self.flag = 0

    # ------------------------------------------------------------------
    # the tick's stages

    def begin(self, t: int, a, g) -> None:
        """Stage 1: pending fixes due at this tick, the orientation feature row."""
        self._t_cur = t
        self._a, self._g = a, g
        take = self._take
        take[0] = take[1] = None
        tol = 0.5 * self.host.period
        for kind in (0, 1):
            pend = self._pend[kind]
            while pend and pend[0][0] <= t + tol:
                tf, v = pend.pop(0)
                if tf >= t - tol:
                    take[kind] = v
                else:
                    self._late.append((kind, tf, v))
        row = self._ocell.features(a, g, self.q, out=self._orow)
        self.o_ring.push(row)
        self.need_o = take[1] is None

    def orient(self, dypr) -> None:
        """Stage 2: apply the orientation increment (deg) or take the orientation fix; position feature row."""
        v = self._take[1]
        ypr = self.ypr
        if v is None:
            self._dypr_last[:] = dypr
            ypr += self._dypr_last  # ypr_t = ypr_{t-1} + [dyaw, dpitch, droll]
        else:
            ypr[0] = ypr[0] + wrap180(v[0] - ypr[0])  # unwrap the fix's yaw next to the track's
            ypr[1] = v[1]
            ypr[2] = v[2]
        self.q = ypr_to_quat(ypr[0], ypr[1], ypr[2])
        row = self._pcell.features(self._a, self._g, self.q, out=self._prow)
        self.p_ring.push(row)
        self.pN_ring.push(row)
        self.need_p = self._take[0] is None

    def finish(self, dp) -> int:
        """Stage 3: apply the position increment (mm) or take the fix; history; the fix flags of the tick."""
        take_p, take_o = self._take
        p = self.p
        aux = self.aux
        t = self._t_cur
        if take_p is None:
            aux.push(dp)
            p += aux.last()  # p_t = p_{t-1} + [dx, dy, dz]
            lp = self.host.last_t["pos"]
            if self._coast_k < 1.0 and (lp is None or t - lp > self._coast_after_us):
                aux.buf *= self._coast_k  # coasting without vision: d_j <- d_j exp(-D / tau)
        else:
            if dp is None:
                aux.push(aux.last().copy())  # no prediction this tick: the velocity-like state is held
            else:
                aux.push(dp)
            p[:] = take_p  # the paper: the fix is the position
            self._note_fix(t)
        self.history.push(t, p, self.ypr, aux.last(), self._dypr_last, anch_p=take_p is not None,
                          anch_o=take_o is not None)
        if self._late:
            late = self._late
            self._late = []
            for kind, tf, v in late:
                self.place(kind, tf, v)
        m = self.flag
        self.flag = 0
        counts = self.host.counts
        if take_p is not None:
            m |= M_POS
            counts["applied_pos"] += 1
        if take_o is not None:
            m |= M_ORI
            counts["applied_ori"] += 1
        return m

    def pose(self) -> tuple:
        """``(p, q, ypr, p_sigma, q_sigma)`` of the current tick (the cascade gives no sigma)."""
        p, ypr = self.p, self.ypr
        return ((float(p[0]), float(p[1]), float(p[2])), self.q,
                (wrap180(float(ypr[0])), float(ypr[1]), float(ypr[2])), None, None)

    # ------------------------------------------------------------------
    # fixes

    def _note_fix(self, t_f: int) -> None:
        """Remember the newest position fix instant (the velocity-bias correction's interval)."""
        if self._t_fix_p is None or t_f > self._t_fix_p:
            self._t_fix_p = t_f

    def _fix_gain(self):
        """Gain of the next stereo fix: 1, or per axis ``K = 1 - R / S`` from the measured noise.

        ``S`` is the running mean square of the fix innovations (track minus
        fix at the fix instant, ``S = P + R``), ``R`` that of the residuals of
        the quadratic through the recent fixes (the fixes' own noise), so
        ``K = P / (P + R)`` is the Kalman gain of a fix with variance ``R``
        against a prediction with variance ``P``; clipped to
        ``[fix_gain_min, 1]``, and 1 until 20 innovations were seen.
        """
        if not self._adaptive or self._n_innov < 20:
            return 1.0
        k = 1.0 - self._R / np.maximum(self._S, 1e-12)  # K = 1 - R / S = P / (P + R)
        return np.clip(k, self._kmin, 1.0)

    def refresh(self, t_f: int) -> None:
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
        span = self.n_p * self.host.period
        pf = self.host.pos_fixes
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
        self.host.counts["refreshes"] += 1
        j = int(np.searchsorted(h.t[:nh], t_f, side="right"))  # first tick after the fix
        k = min(nh - j, out.shape[0], nh - 1)
        if k > 0:
            new = out[-k:].astype(np.float64)
            d = new - h.step[0, nh - k : nh]
            h.val[0, nh - k : nh] += np.cumsum(d, axis=0)  # y_i <- y_i + sum_{l <= i} (dy_new_l - dy_old_l)
            h.step[0, nh - k : nh] = new
            self.p += d.sum(axis=0)
        self.aux.fill(out.astype(np.float32))

    def place(self, kind: int, t: int, v: np.ndarray, seq: int = 0) -> None:
        """Place a fix (0 position mm, 1 orientation ypr deg) by its sample time (motion instant, us)."""
        counts = self.host.counts
        cur = self.p if kind == 0 else self.ypr
        if not self._rewind:  # apply on arrival, whatever its sample time
            c = v - cur
            if kind == 1:
                c[0] = wrap180(c[0])
            cur += c
            if kind == 1:
                self.q = ypr_to_quat(*self.ypr)
            else:
                self._note_fix(t)
            self.history.set_last(kind, cur)
            self.flag |= M_POS if kind == 0 else M_ORI
            counts["applied_pos" if kind == 0 else "applied_ori"] += 1
            return
        t_last = self.host.t_last
        tol = 0.5 * self.host.period
        if t > t_last + tol:
            if t - t_last > self._future_us:
                counts["fix_too_far_ahead"] += 1
                return
            pend = self._pend[kind]
            if not pend or t >= pend[-1][0]:
                pend.append((t, v))
            else:
                bisect.insort(pend, (t, v), key=lambda e: e[0])
            return
        if kind == 1:
            code, c, shift = self.history.reanchor(1, t, v, tol, wrap_yaw=True)
        else:
            code, c, shift = self.history.reanchor(0, t, v, tol, wrap_yaw=False, gain=self._fix_gain())
            if self._adaptive and code != TOO_OLD:
                self._S += self._ema * (c * c - self._S)  # S <- S + a (c^2 - S): innovation variance
                self._n_innov += 1
        if code == TOO_OLD:
            counts["fix_too_old"] += 1
            return
        counts["rewinds_pos" if kind == 0 else "rewinds_ori"] += 1
        if code == APPLIED:
            cur += shift
            if kind == 1:
                self.q = ypr_to_quat(*self.ypr)
            elif self._reinit_fix:
                t0 = self._t_fix_p
                if self._bgain and t0 is not None and t - t0 >= self.host.period:
                    # v_b <- v_b + g c / K: integral action on a persistent velocity error (accelerometer bias)
                    self._vcorr += (self._bgain * self.host.period / (t - t0)) * c
                self._note_fix(t)
                self.host.defer_refresh(t) if self._defer else self.refresh(t)
            else:
                self._note_fix(t)
            self.flag |= M_POS if kind == 0 else M_ORI
            counts["applied_pos" if kind == 0 else "applied_ori"] += 1

    def status(self) -> dict:
        """Engine-specific status keys."""
        return {"estimator": "cascade"}
