"""The physics-first estimator as a tracker's pose engine (``FusionConfig(estimator="filter")``, the default).

Per stylus, an :class:`~fusiond.core.estimator.Estimator` (strapdown error-state Kalman
filter) inside a :class:`~fusiond.core.timeline.Timeline` (every fix applied at its own
instant, late ones by rewind).  The tracker hands it ticks and fixes; it hands back the pose
of each tick with its 1-sigma.

Time
----
The raw gyro and accelerometer lag the motion by their low-pass filter (DLPF_CFG 3:
4.8 / 4.9 ms, ``gyro_delay_ms``), so the state at tick ``t_k`` is the motion at
``t_k - d``.  Fixes arrive from the tracker at their *motion* instants (a stereo exposure;
a DMP stamp minus its estimated lag and the gyro delay) and are filed at ``t + d``.  The
published pose is extrapolated (:meth:`Estimator.ahead`) by ``d`` plus the inertial link's
one-way latency (``imu_link_latency_ms``), which the clock mapping cannot see and which
makes the mapped sample instant that much late: the pose is then the stylus at its
stamped instant.

Initialisation needs one DMP fix and one stereo fix at most ``init_max_fix_age_s`` old;
the calibration the estimator learned (biases, correction matrices, lever arm, offsets)
is kept across re-initialisations of the same stylus.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from fusiond.core import estimator as _estimator
from fusiond.core.estimator import M_DTS, M_LEVER, XLR, Estimator, _skew
from fusiond.core.noise import NoiseModel
from fusiond.core.timeline import APPLIED, ORI, POS, REJECTED, TOO_OLD, Timeline
from fusiond.protocol.messages import M_ORI, M_POS, quat_to_ypr_deg
from fusiond.core.poses import wrap180

__all__ = ["FilterEngine"]

_LAG_UNSETTLED_S = 10e-3  # placement sigma of a DMP fix while the lag estimate is not ready, s
_LAG_SETTLED_S = 0.3e-3  # and once it is (the estimator is within ~0.3 ms of the simulator's lag)
_DEG = 180.0 / math.pi
_SIG_IDX = np.ix_(np.r_[0:9, 10:13], np.r_[0:9, 10:13])  # the error states a pose depends on: attitude, p, v, lever


class FilterEngine:
    """The estimator's pose state of one stylus, driven by its :class:`~fusiond.core.tracker.Tracker`.

    Parameters
    ----------
    host : Tracker
        Read for ``period`` (us), ``pos_fixes``, ``dmp_newest``, ``lag``, ``counts``.
    config : FusionConfig
    """

    need_o = False
    need_p = False
    one_stage = True  # a tick is begin then finish: no cells, no orientation stage (run_ticks)
    merges = True  # a merged IMU sample (overload): internal ticks of its mean, then its pose (Tracker._substeps)

    def __init__(self, host, config, cells=None) -> None:
        self.host = host
        self.est = Estimator(NoiseModel(), tuple(config.lever_arm_mm), float(config.stereo_sigma_mm),
                             float(config.gate_chi2))
        rate = float(config.max_imu_rate_hz)
        self.tl = Timeline(self.est, int(math.ceil(config.history_s * rate)) + 2, int(self.est.noise.cov_step_s * 1e6),
                           ori_at_newest=not config.rewind_dmp)
        self._delay_us = int(round(float(config.gyro_delay_ms) * 1e3))
        self._rewind = bool(config.rewind)
        # a pose is for its IMU sample's instant: the state lags it by the filter delay and the link latency
        self._ahead_s = (float(config.gyro_delay_ms) + float(config.imu_link_latency_ms)) * 1e-3
        self._a = (0.0, 0.0, 9.80665)
        self._g = (0.0, 0.0, 0.0)
        self._t = self._t_start = 0
        self._cov_t = -(1 << 62)  # covariance step of the cached pose sigma
        self._sig = (None, None)
        self._sig_every_us = int(self.est.noise.cov_step_s * 1e6)
        self._blend_after_us = int(round(float(config.hold_blend_after_s) * 1e6))
        self._blend_speed = float(config.hold_blend_speed_mm_s)
        self._J = np.zeros((3, 12))  # the published tip's Jacobian: [dtheta, dp, dv, dr]
        self._J[:, 3:6] = np.eye(3)
        self._J[:, 6:9] = np.eye(3) * self._ahead_s
        self._res = None
        if config.residual_cells:
            res = getattr(cells, "residual", None)
            if res is None:
                from fusiond.core.cells import ModelNotFoundError

                raise ModelNotFoundError("FusionConfig.residual_cells is on but the model set has no residual cells; "
                                         "train them with `python tools/train_residual.py`")
            from fusiond.core.buffers import Ring

            self._res = res
            self._ring_o = Ring(res[0].m, 9)
            self._ring_p = Ring(res[1].m, 9)
            self._ro = np.zeros(9, dtype=np.float32)
            self._rp = np.zeros(9, dtype=np.float32)
        self.capture: list | None = None  # training: (t, orientation row, position row) per forward tick

    # ------------------------------------------------------------------
    # initialisation

    def reset(self) -> None:
        """Forget the track (its calibration stays in the estimator)."""
        self._cov_t = -(1 << 62)
        forget = self.host.forget_calibration
        if forget:
            self.est.forget(forget)  # a controller restart: what it re-learns (Estimator.forget)
        if self._res is not None:
            self._ring_o.count = self._ring_p.count = 0

    def raw(self, t: int, a, g) -> None:
        """One IMU sample while initializing (the newest is the start's)."""
        self._t, self._a, self._g = t, a, g

    def ready(self, t: int) -> bool:
        """A DMP fix and a stereo fix are at hand (the tracker checked their ages)."""
        return self.host.dmp_newest is not None and self.host.pos_fixes.t != []

    def start(self, t: int) -> None:
        """Begin the track at tick ``t``: the newest DMP orientation, the newest fix moved to ``t``."""
        pf = self.host.pos_fixes
        p_new = pf.v[-1].copy()
        vel = np.zeros(3)
        if len(pf.t) >= 2 and 0 < pf.t[-1] - pf.t[-2] <= 200_000:
            vel = (pf.v[-1] - pf.v[-2]) / ((pf.t[-1] - pf.t[-2]) * 1e-6)  # mm/s between the two newest fixes
            p_new += vel * (t - self._delay_us - pf.t[-1]) * 1e-6  # p = p_f + v (t - t_f)
        self.est.start(tuple(self.host.dmp_newest[1]), p_new, vel, self._a, self._g)
        self.tl.start(t)
        self._t = self._t_start = t
        self._cov_t = -(1 << 62)

    # ------------------------------------------------------------------
    # the tick (one stage: no cells)

    def begin(self, t: int, a, g) -> None:
        """Propagate through one IMU tick (fixes filed for it are applied there)."""
        self._t = t
        period = self.host.period
        self.tl.tick(t, period * self.host.span * 1e-6, a, g, 0.5 * period,
                     self._correct if (self._res is not None or self.capture is not None) else None)

    def _correct(self):
        """The tick's residual correction from the cells (called once the tick's mean is propagated)."""
        ro, rp = (self._ro, self._rp) if self._res is not None else (np.zeros(9, np.float32), np.zeros(9, np.float32))
        from fusiond.core.residual import residual_row  # only with residual cells or a capture: not at start-up

        residual_row(self.est, ro, rp)
        if self.capture is not None:
            self.capture.append((self._t, ro.copy(), rp.copy()))
        if self._res is None:
            return None
        self._ring_o.push(ro)
        self._ring_p.push(rp)
        if self._ring_o.count < self._ring_o.size or self._ring_p.count < self._ring_p.size:
            return None  # not m rows yet since the start
        do = self._res[0].predict(self._ring_o.window()[None])[0]
        dp = self._res[1].predict(self._ring_p.window()[None])[0]
        k = math.pi / 180.0
        return (float(do[0]) * k, float(do[1]) * k, float(do[2]) * k), (float(dp[0]), float(dp[1]), float(dp[2]))

    def orient(self, dypr) -> None:
        pass

    def finish(self, dp) -> int:
        """The fix flags the tick's pose carries: fixes accepted since the previous pose."""
        fl = self.tl.applied_since
        if not fl[0] and not fl[1]:  # no fix accepted since the previous pose (most ticks)
            return 0
        m = (M_POS if fl[0] else 0) | (M_ORI if fl[1] else 0)
        c = self.host.counts
        c["applied_pos"] += fl[0]
        c["applied_ori"] += fl[1]
        fl[0] = fl[1] = 0
        return m

    def pose(self) -> tuple:
        """``(p, q, ypr, p_sigma, q_sigma)`` at the tick's stamped instant (mm, wxyz, deg, mm, deg)."""
        est = self.est
        ekf = _estimator._ekf  # the compiled kernel, or None (read here: a test may switch it off)
        if ekf is not None:  # Estimator.ahead, quat_to_ypr_deg and wrap180 in one call: the same operations
            p, q, ypr = ekf.pose_ahead(est.m, est.w_end, est.alpha, est.a_prev, self._ahead_s)
        else:
            p, q = est.ahead(self._ahead_s)
            y, pi, r = quat_to_ypr_deg(q)
            ypr = (wrap180(y), pi, r)
        if not 0 <= self.tl.t_cov - self._cov_t < self._sig_every_us:  # due (see _sigma): else the cached one
            self._sigma()
        ps, qs = self._sig
        if self._blend_after_us:
            ts = self.host.pos_fixes.t
            if ts and ps is not None and self._t - ts[-1] >= self._blend_after_us:  # an occlusion: _blend_hold
                p, ps = self._blend_hold(p, ps)
        return ((float(p[0]), float(p[1]), float(p[2])), q, ypr, ps, qs)

    def _blend_hold(self, p, ps: float):
        """In an occlusion: the filter's tip ``p`` (sigma ``ps``, mm) weighed against holding the newest fix.

        Holding the newest stereo fix ``z`` (sample instant ``t_z``) is off by what the tip moved
        since; its per-axis variance is taken as ``s_h^2 = s_z^2 + (v (t - t_z))^2`` with ``s_z^2``
        the learned stereo noise and ``v`` the largest of ``hold_blend_speed_mm_s``, the tip speed
        over the last 0.5 s of fixes, and the filter's tip speed less three sigmas of its velocity
        (a motion the filter is sure of).  The two estimates are combined by inverse variance::

            p' = z + s_h^2 / (s_f^2 + s_h^2) (p - z),     s'^2 = s_f^2 s_h^2 / (s_f^2 + s_h^2)

        so a converged filter (small ``s_f``) keeps its track through an occlusion while one whose
        calibration is still settling, and whose honest sigma grows faster than a hand moves,
        stays near the fix (a 2 s occlusion 4 s into a session: 70 mm of drift against 1.7 mm of
        motion).  Only once the fix is ``hold_blend_after_s`` old (:meth:`pose` calls it then, with a
        sigma and a fix at hand): in vision the filter alone.  The estimator's state is not changed; the
        next fix corrects it as before.
        """
        fx = self.host.pos_fixes
        ts = fx.t
        t_z = ts[-1]
        gap = self._t - t_z
        z = fx.v[-1]
        i = bisect.bisect_left(ts, t_z - 500_000)
        v = self._blend_speed
        if t_z > ts[i]:
            d = z - fx.v[i]
            v = max(v, math.sqrt(float(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])) / ((t_z - ts[i]) * 1e-6))
        est = self.est
        vt = est.tip_velocity()
        P = est.P
        sv = math.sqrt(max(P[6, 6] + P[7, 7] + P[8, 8], 0.0))  # sigma of the filter's velocity (norm), mm/s
        # motion the filter is sure of (its speed well beyond its velocity's sigma) moves the tip away from the fix
        v = max(v, math.sqrt(vt[0] * vt[0] + vt[1] * vt[1] + vt[2] * vt[2]) - 3.0 * sv)
        R = est.Rpos
        sh2 = (R[0, 0] + R[1, 1] + R[2, 2]) / 3.0 + (v * gap * 1e-6) ** 2
        sf2 = ps * ps
        w = sh2 / (sf2 + sh2)
        z0, z1, z2 = float(z[0]), float(z[1]), float(z[2])
        return (z0 + w * (p[0] - z0), z1 + w * (p[1] - z1), z2 + w * (p[2] - z2)), math.sqrt(sf2 * w)

    def _sigma(self) -> tuple[float, float]:
        """Per-axis 1-sigma of the published tip (mm) and orientation (deg).

        ``J P J^T`` of the tip ``d`` s ahead, ``J = [dp I, dv d I, dtheta -R[r]x, dr R]``, with
        ``P`` from the last covariance step and ``d`` the look-ahead; the orientation's from the
        attitude block, the gyro's angle random walk over ``d`` and the DMP's unobserved heading
        drift since the track began (``NoiseModel.dmp_heading_drift_dpm``).
        Kept in ``_sig`` and computed at most once per ``cov_step_s`` of covariance steps (:meth:`pose`
        reuses it in between: a DMP fix makes a step at its tick; the sigma changes slowly): a pose's
        sigma is at most about ``2 cov_step_s`` staler than its covariance.
        """
        tl = self.tl
        est = self.est
        d = self._ahead_s
        ekf = _estimator._ekf  # the compiled kernel, or None (read here: a test may switch it off)
        if ekf is not None:
            ps, att = ekf.tip_sigma(est.P, est.R, est.m[M_LEVER], d)  # the same, compiled; att as below
        else:
            P = est.P[_SIG_IDX]  # attitude, position, velocity, lever arm
            R = np.array(est.R).reshape(3, 3)
            r = est.m[M_LEVER]
            J = self._J
            J[:, 0:3] = -(R @ _skew(r))  # dtheta
            J[:, 9:12] = R  # dr
            ps = math.sqrt(max(float(np.sum((J @ P) * J)), 0.0) / 3.0)  # trace(J P J^T) / 3
            Pd = est.P
            att = Pd[0, 0] + Pd[1, 1] + Pd[2, 2]  # the attitude block's trace, rad^2
        # the DMP's heading drifts by ~0.3 deg/min unobserved: a consider term on the yaw axis, growing with the
        # track's age (the filter does not estimate it: see docs/LEARNING.md, what limits orientation)
        drift = est.noise.dmp_heading_drift_dpm / 60.0 * (self._t - self._t_start) * 1e-6 * (math.pi / 180.0)
        qv = att / 3.0 + est.noise.gyro_arw ** 2 * d + drift * drift / 3.0
        self._sig = (ps, math.sqrt(max(qv, 0.0)) * _DEG)
        self._cov_t = tl.t_cov
        return self._sig

    # ------------------------------------------------------------------
    # fixes

    def hold_fixes(self) -> None:
        """Fixes placed until :meth:`release_fixes` share one rewind (``Timeline.hold``)."""
        self.tl.hold()

    def release_fixes(self) -> None:
        """Run the one rewind the fixes placed since :meth:`hold_fixes` need."""
        self.tl.release()

    def place(self, kind: int, t: int, v, seq: int) -> None:
        """File a fix for motion instant ``t`` us (0 position mm, 1 DMP quaternion wxyz)."""
        host = self.host
        if kind == 0:
            value, k = tuple(v), POS
        else:
            lag = host.lag
            value, k = (tuple(v), _LAG_SETTLED_S if lag is None or lag.ready else _LAG_UNSETTLED_S), ORI
        t_tick = t + self._delay_us if self._rewind else host.t_last  # rewind off: applied on arrival
        tl = self.tl
        at_newest = tl.counts["at_newest"]
        r = tl.file(k, t_tick, seq, value, 0.5 * host.period)
        if r == TOO_OLD:
            host.counts["fix_too_old"] += 1
        elif r in (APPLIED, REJECTED) and tl.counts["at_newest"] == at_newest:  # filed in the past: ticks run again
            host.counts["rewinds_pos" if kind == 0 else "rewinds_ori"] += 1

    def status(self) -> dict:
        """Engine-specific status keys: the gate's and the rewind's counters, what the filter learned."""
        c = self.tl.counts
        est = self.est
        m = est.m
        sd = np.sqrt(np.clip(np.diag(est.P), 0.0, None))
        return {
            "estimator": "filter",
            "gated": {"pos": c["gated_pos"], "ori": c["gated_ori"], "resets": c["gate_resets"]},
            "rewound_ticks": c["rewound_ticks"],
            "lever_arm_mm": [round(x, 2) for x in m[M_LEVER]],
            "stereo_offset_ms": round(m[M_DTS], 3),
            "stereo_noise_mm": [round(math.sqrt(max(x, 0.0)), 3) for x in np.diag(est.Rpos)],
            "sigma_lever_mm": [round(float(x), 2) for x in sd[XLR]],
        }
