"""One stylus's tracker: the IMU stream and its ticks, the state and the status, around a pose engine.

A :class:`Tracker` owns everything about one stylus ``dev`` that does not depend on how the
pose is estimated: a clock aligner per source (imu, dmp, pos), the IMU stream rules, the
intake of fixes (duplicates, their sample instants, the DMP's lag), the deferred fix work,
the state and the status.  The pose itself comes from its *engine*:

* :class:`~fusiond.core.filter_engine.FilterEngine` (``FusionConfig(estimator="filter")``,
  the default): the physics-first strapdown Kalman filter;
* :class:`~fusiond.core.cascade.CascadeEngine` (``estimator="cascade"``, and
  :meth:`FusionConfig.paper`): the paper's cascade-LSTM cells and four-case tick.

This module holds the tracker's IMU side, its state and its status.  Two parts of it are
written in their own modules, as the classes it is built from (their state is the tracker's,
set in :meth:`Tracker.__init__`):

* :class:`~fusiond.core.fix_intake.FixIntake`: DMP and stereo datagrams as fixes at their
  sample instants, duplicates, the deferred fix work (``defer_fix_work``, ``settle``);
* :class:`~fusiond.core.restarts.Restarts`: controller restarts, told by ``seq`` and the clock.

The state names are :mod:`fusiond.core.states`.

An IMU tick runs in three stages so that :class:`~fusiond.core.fusion.Fusion` can batch the
cell calls of several styluses (:func:`run_ticks` is the one place the stages are written):
``begin`` (stream checks, the engine's first stage) -> the orientation cell if ``need_o`` ->
``orient`` -> the position cell if ``need_p`` -> ``finish`` (the pose).

States
------
``initializing``
    Until the engine can start: a DMP fix and a stereo fix (the cascade: at least
    ``init_min_pos_fixes`` and N = m + n - 1 IMU samples), the newest of each at most
    ``init_max_fix_age_s`` older than the newest IMU sample.  The first pose is published
    with ``m = 3``; ticks before it publish nothing.
``tracking``
    One pose per IMU datagram.
``degraded``
    As tracking, when no valid stereo fix (``vision``) or no DMP fix (``dmp``) has been
    sampled for more than ``degraded_after_s`` before the tick (``status()["degraded"]``).
    The status (:meth:`Tracker.status` at ``now_us``) also reads ``degraded`` when the data
    stopped: no IMU sample (``imu``) for ``imu_timeout_s`` (its next one re-initialises), or no
    fix for ``degraded_after_s`` before ``now_us``, so a stylus whose streams went quiet is
    not shown ``tracking``.

Pose flags
----------
Pose flags ``m`` (:data:`~fusiond.protocol.messages.M_POS`, :data:`~fusiond.protocol.messages.M_ORI`): a fix
that took effect since the previous pose of this stylus, at this tick or by a rewind (counted
in the status as ``applied``); an internal (bridged) tick owes its flags to the next published
pose.  ``cases`` in the status counts the published poses by these flags
(:data:`~fusiond.core.poses.CASES`), so late fixes count where they took effect.

IMU stream rules
----------------
``seq`` (uint32, wrapping) decides: the same ``seq`` as the newest sample is a duplicate
(dropped, ``imu_duplicate``); a sample up to ``restart_seq_back`` behind is late (dropped,
``imu_out_of_order``); further behind means the sender restarted (re-initialise).  A gap of
``missing`` samples (seq step ``missing + 1``) with ``missing <= max_bridge_samples`` is
bridged: the missing samples are linearly interpolated between their neighbours (a, g and
time) and run as internal ticks (they publish no pose); a longer gap, or no IMU datagram for
``imu_timeout_s`` of arrival time, re-initialises.  The tick time is the mapped ``ts``,
unless it departs from the previous tick + seq step * period by more than ``time_jump_us`` (a
sender clock jump the aligner has not yet re-converged on): then the expected time is used
(``imu_time_fixups``), for at most ~1.5 s in a row (of samples at the measured period).

That restart, and an IMU ``seq`` leaping ahead while its clock jumps out of the aligner's
envelope, are controller restarts (:mod:`fusiond.core.restarts`).
"""

from __future__ import annotations

import numpy as np

from fusiond.core.buffers import RecentFixes
from fusiond.core.clock import ClockAligner
from fusiond.core.dmplag import DmpLagEstimator
from fusiond.core.fix_intake import Deferred, FixIntake
from fusiond.core.poses import CASES, PoseEstimate, new_pose
from fusiond.core.restarts import HALF_U32, U32, Restarts
from fusiond.core.states import DEGRADED, INITIALIZING, TRACKING
from fusiond.protocol.messages import M_ORI, M_POS

__all__ = ["Tracker", "run_ticks"]

# begin() results
NONE = 0  # nothing more to do for this datagram
TICK = 1  # a tick is in progress: run_ticks() finishes it

_PERIOD_MEAN_N = 20  # IMU steps averaged for the first period estimate; an EMA follows
_SUBSTEP_US = 5000  # a merged sample's internal ticks integrate at most this much (the 200 Hz step)
_FIXUP_S = 1.5  # longest run of IMU time fix-ups, s of samples at the measured period


def run_ticks(trackers: list) -> list:
    """Finish the ticks ``begin`` started: the stage sequence, with the cells batched across styluses.

    Returns the poses, in the order of ``trackers`` (None for an internal tick).
    """
    if not trackers:
        return []
    for tr in trackers:
        if not tr.engine.one_stage:
            break
    else:  # the filter: no cells, no orientation stage
        return [tr.finish(None) for tr in trackers]
    cells = trackers[0].cells
    need = [tr for tr in trackers if tr.engine.need_o]
    res = iter(cells.orientation.predict(np.stack([tr.engine.o_window() for tr in need])) if need else ())
    for tr in trackers:
        tr.engine.orient(next(res) if tr.engine.need_o else None)
    need = [tr for tr in trackers if tr.engine.need_p]
    res = iter(cells.position.predict(np.stack([tr.engine.p_window() for tr in need]),
                                      np.stack([tr.engine.aux_window() for tr in need])) if need else ())
    return [tr.finish(next(res) if tr.engine.need_p else None) for tr in trackers]


class Tracker(FixIntake, Restarts):
    """Tracker of one stylus (see the module docstring for the rules).

    Built from :class:`~fusiond.core.fix_intake.FixIntake` (``on_dmp``, ``on_pos``,
    ``settle``, ``defer_refresh``) and :class:`~fusiond.core.restarts.Restarts`; the state of
    all three is set here, in one place (the engines read it too).

    Parameters
    ----------
    dev : int
        Stylus id.
    config : FusionConfig
        The fusion configuration (passed whole).
    cells : CellSet
        ``orientation`` (OrientationCell) and ``position`` (PositionModel); the filter engine
        uses none of them.
    gamma_fn : callable
        ``gamma_steps(kind, y_prev [B, 2, 3], n, N, rng) -> [B, N, 3]`` (the cascade's Gamma).
    clock_config : ClockConfig
        For the three clock aligners.
    """

    def __init__(self, dev: int, config, cells, gamma_fn, clock_config) -> None:
        self.dev = dev
        self.cfg = config
        self.cells = cells
        self.clk_imu = ClockAligner(clock_config)
        self.clk_dmp = ClockAligner(clock_config)
        self.clk_pos = ClockAligner(clock_config)
        rate = float(config.max_imu_rate_hz)
        self._degraded_us = int(config.degraded_after_s * 1e6)
        self._init_age_us = int(config.init_max_fix_age_s * 1e6)
        self._timeout_us = int(config.imu_timeout_s * 1e6)
        self._max_step = max(int(config.imu_timeout_s * rate), config.max_bridge_samples + 1)  # samples
        self._jump_us = int(config.time_jump_us)
        self._defer = bool(config.defer_fix_work)
        self._dmp_batch_us = float(config.dmp_batch_ms) * 1e3  # DMP work batched over this span (deferred), us
        self.lag = DmpLagEstimator(prior_us=config.dmp_lag_prior_ms * 1e3) if config.dmp_lag_estimate else None
        self._gdelay_us = float(config.gyro_delay_ms) * 1e3
        self.work: list[Deferred] = []

        self.state = INITIALIZING
        self.degraded: tuple[str, ...] = ()
        self._flag = 0  # fix flags an internal tick owes to the next pose

        self._seq: int | None = None
        self._ts_last: int | None = None  # sender ts of the previous IMU sample, us
        self.t_last: int | None = None  # newest processed IMU sample instant (daemon clock, us)
        self._arr_last: int | None = None
        self.period = 1e6 / float(config.nominal_imu_rate_hz)  # us, measured EMA
        self._period_n = 0
        self._fixups_run = 0
        self._a_last = (0.0, 0.0, 0.0)
        self._g_last = (0.0, 0.0, 0.0)

        self.pos_fixes = RecentFixes()  # valid stereo fixes, mm, at their sample instants
        # DMP fixes at their motion instants: [yaw, pitch, roll] deg for the cascade, None for the filter
        self.ori_fixes = RecentFixes()
        self.dmp_newest: tuple[int, tuple] | None = None  # (motion instant, q) of the newest DMP fix
        self._recent_seq = {"dmp": [], "pos": []}
        self._newest_seq = {"dmp": None, "pos": None}  # newest fix seq per source (restart detection)
        self._restart_back = int(config.restart_seq_back)
        self._dmp_follow = 0  # after an IMU restart: DMP datagrams still checked for the same clock restart
        self.forget_calibration: tuple = ()  # what the engine's next reset forgets (set by an IMU restart)
        self._clock_jump_us = int(clock_config.jump_us)
        self.restarts = {"imu": 0, "dmp": 0, "pos": 0}  # controller restarts detected per source
        self.events: list[dict] = []  # restart events for the shell to log (take them with Fusion.take_events)
        self.last_t = {"imu": None, "dmp": None, "pos": None}  # newest sample instant per source
        self._imu_mapped: int | None = None  # the newest IMU datagram's ts on the daemon clock (its fix age)

        self._t_cur = 0
        self.span = 1  # IMU samples the current tick integrates (> 1: part of a merged sample, overload)
        self.merged = 1  # IMU samples the current pose stands for (> 1: merged under overload)
        self._seq_cur = 0
        self._arr_cur = 0
        self._publish = True

        self.counts = {k: 0 for k in (
            "ticks", "poses", "imu_packets", "dmp_packets", "pos_packets", "imu_duplicate", "imu_out_of_order",
            "imu_missing", "imu_bridged", "imu_time_fixups", "dmp_duplicate", "pos_duplicate", "pos_nil",
            "fix_too_old", "fix_too_far_ahead", "rewinds_pos", "rewinds_ori", "reinitializations",
            "initializations", "refreshes", "applied_pos", "applied_ori", "imu_merged", "merged_ticks")}
        self.cases = dict.fromkeys(CASES, 0)
        if config.estimator == "cascade":
            from fusiond.core.cascade import CascadeEngine

            self.engine = CascadeEngine(self, config, cells, gamma_fn, np.random.default_rng(config.seed + dev))
        else:
            from fusiond.core.filter_engine import FilterEngine

            self.engine = FilterEngine(self, config, cells)

    # ------------------------------------------------------------------

    @property
    def imu_period_us(self) -> float | None:
        """The IMU period measured from the stream, us (None until its first running mean is complete)."""
        return self.period if self._period_n >= _PERIOD_MEAN_N else None

    # ------------------------------------------------------------------
    # IMU tick, stage 1 (the fixes: FixIntake; restarts: Restarts)

    def _reinit(self) -> None:
        self.state = INITIALIZING
        self.degraded = ()
        self.engine.reset()  # reads forget_calibration
        self.work = [it for it in self.work if it.kind != "refresh"]  # refreshes of the old track go; data stays
        self._flag = 0
        if self.lag is not None:
            self.lag.restart()  # no lag comparison across the break
        self.forget_calibration = ()
        self.counts["reinitializations"] += 1

    def begin(self, msg, arrival_us: int, out: list) -> int:
        """Stage 1 of an IMU tick: stream checks, gaps, initialisation, the engine's first stage.

        Returns :data:`TICK` when a tracking tick is in progress (finish it with
        :func:`run_ticks`), else :data:`NONE`.  Poses produced on the way (the initial pose)
        are appended to ``out``.
        """
        c = self.counts
        if self.work and self.work[0].after < c["imu_packets"]:
            self.settle()  # not settled after the previous datagram (batched): run it now, before this tick
        c["imu_packets"] += 1
        clk = self.clk_imu
        seq = msg.seq
        prev = self._seq
        d = 0 if prev is None else (seq - prev) & U32
        s_clk = msg.ts if msg.tx is None else msg.tx
        restart = False
        if d >= HALF_U32:
            restart = (1 << 32) - d > self._restart_back  # far behind: the sender restarted
        elif d > self._max_step or d - (msg.n or 1) > self.cfg.max_bridge_samples:
            r = clk.residual_us(s_clk, arrival_us)  # far ahead: a gap, or a restart if its clock jumped too
            restart = r is not None and abs(r) > self._clock_jump_us
        if restart:
            self._restart("imu", clk, s_clk, arrival_us, seq, prev)
        else:
            clk.update(s_clk, arrival_us)
        t_map = clk.to_local(msg.ts)
        self._imu_mapped = t_map  # what the data says, even while the tick time is fixed up
        step = 1
        if prev is not None:
            if d == 0:
                c["imu_duplicate"] += 1
                return NONE
            if restart:
                self._reinit()  # the sender restarted (its clock re-aligned above)
                prev = None
            elif d >= HALF_U32:
                c["imu_out_of_order"] += 1
                return NONE
            elif d - (msg.n or 1) > self.cfg.max_bridge_samples or d > self._max_step:
                # a merged sample (overload) covers n steps; none covers more than the IMU timeout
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
            if self.t_last is not None and t <= self.t_last:
                t = self.t_last + 1
            self._fixups_run = 0
        else:
            t = self._tick_time(t_map, step, (msg.ts - self._ts_last) / step)
        self._seq = seq
        self._ts_last = msg.ts
        self._arr_last = arrival_us
        a, g = msg.a, msg.g
        n = msg.n or 1
        span = merged = 1  # samples the published tick integrates, and that its pose stands for
        if n > 1 and self.engine.merges:
            # samples merged under overload (fusiond.core.overload): the step runs as internal ticks of at
            # most _SUBSTEP_US with the merged means (no pose, no cells) and then this one; samples lost just
            # before the merged ones are absorbed, and samples it repeats are not ticked twice.  One tick over
            # the whole step was tried: rotating the mean specific force by the step's end attitude leaves a
            # first-order gravity residual (0.74 -> 1.69 mm over 20 s with 40 merges and an occlusion)
            c["imu_merged"] += min(n, step) - 1  # a sample claiming more than the step counts for the step
            c["imu_missing"] += max(step - n, 0)
            c["merged_ticks"] += 1
            merged = span = step
            if self.state != INITIALIZING:
                span = self._substeps(step, t, a, g)
        else:
            if step > 1:
                if n > 1:
                    # merged by the shell, but this engine's cells step one IMU period: bridged (interpolated
                    # towards the merged mean) as lost samples are, yet counted as merged and flagged on the pose
                    c["imu_merged"] += min(n, step) - 1
                    c["imu_missing"] += max(step - n, 0)
                    c["merged_ticks"] += 1
                    merged = step
                else:
                    c["imu_missing"] += step - 1
                self._bridge(step, t, a, g, out)
        self._a_last, self._g_last = a, g
        self.t_last = t
        self.last_t["imu"] = t
        if self.lag is not None:
            self.lag.gyro(t, g)
        if self.state == INITIALIZING:
            self.engine.raw(t, a, g)
            self._try_init(seq, arrival_us, out)
            return NONE
        self.span, self.merged = span, merged
        self._t_cur, self._seq_cur, self._arr_cur, self._publish = t, seq, arrival_us, True  # _start_tick, inlined
        self.engine.begin(t, a, g)
        return TICK

    def _tick_time(self, t_map: int, step: int, dt: float) -> int:
        """The tick's daemon-clock instant from the mapped ``ts`` (see 'IMU stream rules').

        The IMU period is measured on the sender's own clock (``dt``: ts step
        per sample, us): the mapped instants move while the clock aligner
        converges (at start they gave 250-700 us for a 1 kHz stream for the
        first ~1000 samples), the sender's sample clock does not (its drift
        against the daemon clock is ~1e-4).
        """
        t_prev = self.t_last
        if 0 < dt < 1e6:
            # the sender's sample clock is right even while the mapping is not: measured first, so a
            # fix-up below (which returns the expected time) never leaves the period at its prior
            k = self._period_n
            if k < _PERIOD_MEAN_N:  # running mean over the first samples, then an EMA
                self.period = dt if k == 0 else self.period + (dt - self.period) / (k + 1)
                self._period_n = k + 1
            else:
                self.period += 0.01 * (dt - self.period)  # period <- period + 0.01 (dt - period)
        expected = t_prev + step * self.period
        if abs(t_map - expected) > self._jump_us and self._fixups_run < _FIXUP_S * 1e6 / self.period:
            self._fixups_run += 1
            self.counts["imu_time_fixups"] += 1
            return int(expected)
        self._fixups_run = 0
        return t_map if t_map > t_prev else t_prev + 1

    def _bridge(self, step: int, t: int, a, g, out: list) -> None:
        """Run the ``step - 1`` missing samples, interpolated between the neighbours, as internal ticks."""
        t0 = self.t_last
        a0, g0 = self._a_last, self._g_last
        self.counts["imu_bridged"] += step - 1
        for k in range(1, step):
            w = k / step  # x_k = x_0 + k/step (x_1 - x_0)
            ak = (a0[0] + w * (a[0] - a0[0]), a0[1] + w * (a[1] - a0[1]), a0[2] + w * (a[2] - a0[2]))
            gk = (g0[0] + w * (g[0] - g0[0]), g0[1] + w * (g[1] - g0[1]), g0[2] + w * (g[2] - g0[2]))
            tk = int(round(t0 + w * (t - t0)))
            self.t_last = tk
            if self.state == INITIALIZING:
                self.engine.raw(tk, ak, gk)
                continue
            self._internal_tick(tk, ak, gk, 1)

    def _substeps(self, step: int, t: int, a, g) -> int:
        """Run the ``step`` samples a merged one stands for but the last chunk as internal ticks of its means.

        Each internal tick integrates at most ``_SUBSTEP_US`` of samples (one period at 200 Hz, five at
        1 kHz), so the attitude moves on between them; returns the samples left to the published tick.
        (Longer internal ticks past a few, to bound a long merge's cost, were tried: under a core twice too
        slow the position diverged to metres in one run of three and the wakeups grew longer, not shorter.)
        """
        t0 = self.t_last
        chunk = max(1, int(_SUBSTEP_US / self.period))
        done = 0
        while step - done > chunk:
            done += chunk
            tk = int(round(t0 + done / step * (t - t0)))
            self.t_last = tk
            self._internal_tick(tk, a, g, chunk)
        return step - done

    def _internal_tick(self, t: int, a, g, span: int) -> None:
        """A tick that publishes nothing (a bridged or merged sample), integrating ``span`` IMU periods."""
        self.span = span
        self._start_tick(t, self._seq_cur, self._arr_cur, a, g, publish=False)
        run_ticks([self])

    def _start_tick(self, t: int, seq: int, arrival_us: int, a, g, *, publish: bool) -> None:
        self._t_cur = t
        self._seq_cur = seq
        self._arr_cur = arrival_us
        self._publish = publish
        self.engine.begin(t, a, g)

    # ------------------------------------------------------------------
    # stage 3

    def orient(self, dypr) -> None:
        """Stage 2 (see :func:`run_ticks`)."""
        self.engine.orient(dypr)

    def finish(self, dp):
        """Stage 3: the engine's last stage, flags, state; the pose (None for an internal tick)."""
        m = self.engine.finish(dp) | self._flag
        self.counts["ticks"] += 1
        self._update_state(self._t_cur)
        if not self._publish:
            self._flag = m  # an internal tick owes its fixes to the next published pose
            return None
        self._flag = 0
        return self._pose(m)

    def _pose(self, m: int) -> PoseEstimate:
        p, q, ypr, ps, qs = self.engine.pose()
        self.counts["poses"] += 1
        self.cases[CASES[m & 3]] += 1  # cases_of(m)
        return new_pose(self.dev, self._seq_cur, self._t_cur, p, q, ypr, m, self._arr_cur, ps, qs,
                        self.merged if self.merged > 1 else None)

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
        t = self.t_last
        tp, to = self.pos_fixes.newest_t(), self.ori_fixes.newest_t()
        if tp is None or to is None or t - tp > self._init_age_us or t - to > self._init_age_us:
            return
        if not self.engine.ready(t):
            return
        self.engine.start(t)
        self.state = TRACKING
        self.counts["initializations"] += 1
        self.counts["ticks"] += 1
        self._update_state(t)
        self._seq_cur, self._t_cur, self._arr_cur = seq, t, arrival_us
        self._flag = 0
        self.merged = 1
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
        state, degraded = self.state, list(self.degraded)
        if state != INITIALIZING:
            # the data stopped: the state was decided at the last tick, which is long past
            lim = self._degraded_us
            ti, lp, lo = self._imu_mapped, self.last_t["pos"], self.last_t["dmp"]
            quiet = [k for k, bad in (("imu", ti is None or now_us - ti > self._timeout_us),
                                      ("vision", lp is None or now_us - lp > lim),
                                      ("dmp", lo is None or now_us - lo > lim)) if bad and k not in degraded]
            if quiet:
                state, degraded = DEGRADED, degraded + quiet
        return {
            "state": state,
            "degraded": degraded,
            "ticks": c["ticks"],
            "poses": c["poses"],
            "cases": dict(self.cases),
            "last_fix_age_ms": {"imu": age(self._imu_mapped), "dmp": age(self.last_t["dmp"]), "pos": age(self.last_t["pos"])},
            "clock": {"imu": clk(self.clk_imu), "dmp": clk(self.clk_dmp), "pos": clk(self.clk_pos)},
            "imu_period_us": round(self.period, 2),
            "packets": {"imu": c["imu_packets"], "dmp": c["dmp_packets"], "pos": c["pos_packets"]},
            "drops": {
                k: c[k]
                for k in (
                    "imu_duplicate", "imu_out_of_order", "imu_missing", "imu_bridged", "imu_time_fixups",
                    "dmp_duplicate", "pos_duplicate", "pos_nil", "fix_too_old", "fix_too_far_ahead",
                )
            },
            "rewinds": {"pos": c["rewinds_pos"], "ori": c["rewinds_ori"]},
            "merged": {"imu": c["imu_merged"], "ticks": c["merged_ticks"]},
            "applied": {"pos": c["applied_pos"], "ori": c["applied_ori"]},
            "initializations": c["initializations"],
            "reinitializations": c["reinitializations"],
            "restarts": dict(self.restarts),
            "refreshes": c["refreshes"],
            "dmp_lag_ms": None if self.lag is None else round(self.lag.lag_us / 1000.0, 2),
            **self.engine.status(),
        }
