"""Every fix applied at its own instant: the estimator's history and rewind.

Stereo fixes arrive 20-60 ms after their exposure, DMP quaternions describe
the motion 5-20 ms before their stamp: by the time a fix is known, the
stylus's IMU ticks have moved past its instant.  :class:`Timeline` keeps, for
the last ``capacity`` ticks, each tick's IMU input and, at every covariance
step, a snapshot of the :class:`~fusiond.core.estimator.Estimator`.  A fix
for a past instant is filed with its tick (the first tick at or after
``t - tol``, ``tol`` half an IMU period), the estimator returns to the newest
snapshot before that tick, and the ticks since are run again with every fix
in its place (the approach of robot_localization's history rewind).  A fix
for an instant after the newest tick waits for its tick.

What a tick does is a function of the ticks and fixes in time order only::

    propagate the mean (strapdown)
    if a fix is filed at this tick, or cov_step has passed since the last step:
        propagate the covariance over the interval since the last step
        apply this tick's fixes in the order (instant, kind, seq)
        snapshot

so a late fix placed by rewind gives exactly the state the same fix gives
when it arrives on time.  Only the mean is propagated per tick; a rewind of
35 ms at 200 Hz re-runs about 7 mean steps and 4 covariance steps.

With ``ori_at_newest`` a late DMP fix (5-20 ms late, 100 a second) is instead
filed at the newest tick and bridged back to its instant by the strapdown
rotation of the ticks since (``D``, the product of their stored step
rotations, see :meth:`Estimator.update_orientation`): a rewind then re-runs
only the ticks since the newest snapshot before the newest tick, not every
tick since the fix with their covariance steps and fixes.  Stereo fixes
(20-60 ms late, where the motion in between matters) are always placed by
rewind.

Pure: times are integer microseconds given by the caller.
"""

from __future__ import annotations

import bisect

from fusiond.core import estimator as _estimator
from fusiond.core.estimator import Estimator
from fusiond.core.poses import qexp, qmul

__all__ = ["Timeline", "POS", "ORI", "APPLIED", "PENDING", "TOO_OLD", "REJECTED", "REFILED"]

POS = 0  # a stereo tip fix (mm, W)
ORI = 1  # a DMP quaternion (C in D) and the sigma of its placement in time, s

# results of filing a fix
APPLIED = 1  # applied (on its tick, now or by a rewind)
PENDING = 2  # for an instant after the newest tick: waits
TOO_OLD = 3  # older than the history: dropped
REJECTED = 4  # applied to its tick but outside the innovation gate
REFILED = 5  # the same (kind, seq) was already filed: ignored

_NEW, _TAKEN, _GATED = 0, 1, 2
_NEVER = 1 << 62  # Timeline._fix_lo when no fix is filed

_TRIM_CHUNK = 32  # ticks the lists' heads lose together (Timeline._trim)
RESET_AFTER = (4, 20)  # consecutive gated-out fixes (pos, ori) after which the track re-acquires


class Timeline:
    """History of one stylus's ticks and fixes around an :class:`Estimator`.

    Parameters
    ----------
    est : Estimator
        Started by the caller (:meth:`Estimator.start`) before the first :meth:`tick`.
    capacity : int
        Ticks kept (history span times the highest IMU rate).
    cov_step_us : int
        Longest interval between covariance steps, us.
    ori_at_newest : bool
        File a late DMP fix at the newest tick, bridged back by the gyro (module docstring).

    Attributes
    ----------
    counts : dict
        ``applied_pos``, ``applied_ori``, ``gated_pos``, ``gated_ori`` (fixes whose first
        application was outside the gate), ``too_old``, ``rewinds``, ``rewound_ticks``,
        ``gate_resets``, ``at_newest`` (fixes filed at the newest tick and applied there
        without a rewind).
    """

    __slots__ = ("est", "capacity", "cov_step_us", "t", "dt", "f", "g", "res", "rot", "base", "first", "snap_k", "snap_v",
                 "fixes", "pending", "t_cov", "counts", "_state", "applied_since", "rejects", "ori_at_newest", "_held",
                 "_fix_lo", "_res_any")
    span_rewinds = True  # ticks without fixes run as spans (Estimator.run_span), new or rewound (False: each by _run)
    extend_newest = True  # a fix filed last at the newest tick is applied there (False: by a rewind, the reference)

    def __init__(self, est: Estimator, capacity: int, cov_step_us: int, ori_at_newest: bool = False) -> None:
        self.est = est
        self.capacity = max(4, int(capacity))
        self.cov_step_us = int(cov_step_us)
        self.t: list[int] = []  # tick instants, us (tracker time)
        self.dt: list[float] = []  # step lengths, s
        self.f: list = []
        self.g: list = []
        self.res: list = []  # per tick: the correction the residual cells gave it, or None
        self._res_any = False  # some tick of the track got a correction (else res holds only None)
        self.rot: list = []  # per tick: the strapdown rotation of its step (rad, C), for bridging a DMP fix back
        self.ori_at_newest = bool(ori_at_newest)
        self.base = 0  # absolute index of self.t[0]
        self.first = 0  # absolute index of the oldest tick of the history (>= base: the lists' heads go in chunks)
        # snapshots after covariance-step ticks: the ticks (absolute, increasing) and (estimator, t_cov, rejects)
        self.snap_k: list[int] = []
        self.snap_v: list[tuple] = []
        self.fixes: dict[int, list] = {}  # absolute tick -> [(t_us, kind, seq, value), ...] sorted
        self._fix_lo = _NEVER  # the smallest tick in fixes (_NEVER: none), so _trim looks only when one leaves
        self.pending: list = []  # fixes after the newest tick, sorted by instant
        self.t_cov = 0  # instant of the last covariance step, us
        self.rejects = [0, 0]  # consecutive gated-out fixes per kind
        self.applied_since = [0, 0]  # fixes applied since the caller last took the flags (pos, ori)
        self.counts = dict.fromkeys(("applied_pos", "applied_ori", "gated_pos", "gated_ori", "too_old",
                                     "rewinds", "rewound_ticks", "gate_resets", "at_newest"), 0)
        # (kind, seq) filed and still in the history -> _NEW (not applied yet), _TAKEN (accepted once:
        # counted and flagged), _GATED (its latest application was gated out)
        self._state: dict = {}
        self._held: int | None = None  # between hold() and release(): the earliest snapshot a filed fix needs (-1: none yet)

    # ------------------------------------------------------------------

    @property
    def newest(self) -> int:
        """Absolute index of the newest tick (-1 before the first)."""
        return self.base + len(self.t) - 1

    def start(self, t_us: int) -> None:
        """Begin at instant ``t_us`` (the tick the estimator was started on)."""
        self.t, self.dt, self.f, self.g, self.res = [t_us], [0.0], [self.est.f], [self.est.g_prev], [None]
        self.rot = [(0.0, 0.0, 0.0)]
        self._res_any = False
        self.base = self.first = 0
        self.fixes.clear()
        self._fix_lo = _NEVER
        self.pending.clear()
        self._state.clear()
        self.t_cov = t_us
        self.rejects = [0, 0]
        self.snap_k = [0]
        self.snap_v = [(self.est.snapshot(), t_us, (0, 0))]

    def tick(self, t_us: int, dt_s: float, f, g, tol_us: float, correct=None) -> None:
        """Append and run one IMU tick (``dt_s`` s after the previous, inputs in body axes).

        ``correct``, when given, is called once the tick's mean is propagated (before its
        fixes) and returns a correction ``(dtheta rad body, dp mm)`` for the tick (the residual
        cells' output) or None; it is stored with the tick, so a rewind applies the same
        correction at the same point without calling it again.
        """
        self.t.append(t_us)
        self.dt.append(dt_s)
        self.f.append(f)
        self.g.append(g)
        self.res.append(None)
        self.rot.append(None)
        i = self.base + len(self.t) - 1  # the newest tick (newest, written out: once a tick)
        pend = self.pending
        if pend and pend[0][0] <= t_us + tol_us:
            while pend and pend[0][0] <= t_us + tol_us:  # waiting fixes whose tick this is
                self.fixes.setdefault(i, []).append(pend.pop(0))
            if i < self._fix_lo:
                self._fix_lo = i
        fx = self.fixes.get(i)
        if fx is not None:
            fx.sort(key=_order)
        if correct is None and self.span_rewinds:  # no correction: one call, as a rewind's spans
            self._span(i, i + 1, fx is not None)
        else:
            self._run(i, correct)
        if len(self.t) - (self.first - self.base) > self.capacity:
            self._trim()

    def file(self, kind: int, t_us: int, seq: int, value, tol_us: float) -> int:
        """File a fix for instant ``t_us``; returns APPLIED, REJECTED, PENDING, TOO_OLD or REFILED."""
        key = (kind, seq)
        if key in self._state:
            return REFILED
        item = (t_us, kind, seq, value)
        ts = self.t
        if t_us > ts[-1] + tol_us:
            bisect.insort(self.pending, item, key=_order)
            self._state[key] = _NEW
            return PENDING
        lo = self.first - self.base  # the history's oldest tick in the lists
        k = bisect.bisect_left(ts, t_us - tol_us, lo)  # first tick at or after t - tol
        if kind == ORI and self.ori_at_newest:
            if k == lo and ts[lo] > t_us + tol_us:  # before the history: no rotation to bridge it back with
                self.counts["too_old"] += 1
                return TOO_OLD
            k = len(ts) - 1  # filed at the newest tick, bridged back to its instant (_apply)
        s = bisect.bisect_left(self.snap_k, self.base + k) - 1  # the newest snapshot before that tick
        if s < 0:
            self.counts["too_old"] += 1
            return TOO_OLD
        self._state[key] = _NEW
        if self.base + k < self._fix_lo:
            self._fix_lo = self.base + k
        lst = self.fixes.setdefault(self.base + k, [])
        lst.append(item)
        lst.sort(key=_order)
        if self._held is not None:  # held: one rewind for every fix filed until release()
            if self._held < 0 or s < self._held:
                self._held = s
            return APPLIED
        if k == len(ts) - 1 and lst[-1] is item and self.extend_newest:
            self._extend_newest(item)  # at the newest tick, after its other fixes: nothing to run again
        else:
            self._rewind(s)
        return REJECTED if self._state[key] == _GATED else APPLIED

    def hold(self) -> None:
        """Until :meth:`release`, file fixes without rewinding (their ticks are run again once, then).

        The state after ``hold(); file(a); file(b); release()`` is the state after ``file(a);
        file(b)`` (a tick's work is a function of the ticks and fixes in time order), with one
        rewind instead of two; :meth:`file` then answers APPLIED for a fix the gate may still
        refuse at the release (``counts`` tell).
        """
        self._held = -1

    def release(self) -> None:
        """End a :meth:`hold`: rewind once, to the earliest snapshot the fixes filed meanwhile need."""
        s, self._held = self._held, None
        if s is not None and s >= 0:
            self._rewind(s)

    # ------------------------------------------------------------------

    def _rewind(self, s: int) -> None:
        """Return to the ``s``-th snapshot and run the ticks after its tick again."""
        k = self.snap_k[s]
        snap, self.t_cov, rej = self.snap_v[s]
        self.est.restore(snap)
        self.rejects = list(rej)
        del self.snap_k[s + 1:], self.snap_v[s + 1:]
        self.counts["rewinds"] += 1
        n = self.base + len(self.t) - 1  # newest
        self.counts["rewound_ticks"] += n - k
        base = self.base
        if not self.span_rewinds or (self._res_any and any(r is not None for r in self.res[k + 1 - base:])):
            # corrections among them: tick by tick
            for i in range(k + 1, n + 1):
                self._run(i)
            return
        # Each run of ticks up to and including the next fix tick (mean steps, the covariance steps and
        # snapshots due among them, the fix tick's step) in one call (Estimator.run_span, the same work in
        # the same order as _run tick by tick); then that tick's fixes and snapshot (_span).
        fixes = self.fixes
        i = k + 1
        while i <= n:
            e = i
            while e <= n and e not in fixes:
                e += 1
            self._span(i, min(e, n) + 1, e <= n)
            i = e + 1

    def _span(self, i: int, e: int, fix_last: bool) -> None:
        """Run ticks ``i .. e-1`` (absolute), none with a correction and only the last (``fix_last``) with fixes.

        What :meth:`_run` does tick by tick, in one :meth:`Estimator.run_span` call, then the
        last tick's fixes and its snapshot.
        """
        ekf = _estimator._ekf  # the compiled kernel, or None (read here: a test may switch it off)
        if ekf is not None and _BOUND:  # the same call with its arguments and results in the slots: no frames
            ekf.span(self, i, e, fix_last)
        else:
            self.t_cov = self.est.run_span(self.dt, self.f, self.g, self.rot, self.t, i - self.base, e - self.base,
                                           self.t_cov, self.cov_step_us, (self.rejects[0], self.rejects[1]),
                                           self.base, self.snap_k, self.snap_v, fix_last)
        if fix_last:
            j = e - 1 - self.base
            t = self.t[j]
            for item in self.fixes[e - 1]:
                self._apply(item, t, j)
            self._snapshot(e - 1, t)

    def _extend_newest(self, item) -> None:
        """Apply a fix filed at the newest tick, last in that tick's order, without a rewind.

        What the rewind would compute, exactly, for a fraction of its work: the newest tick's
        state is its snapshot's when it made a covariance step (nothing changes the estimator
        between ticks), or the newest snapshot's propagated by mean-only steps when it did not;
        re-running it would repeat those steps and its earlier fixes unchanged, then make the
        covariance step (``T = t - t_cov``), apply this fix and snapshot.  So: the step when the
        tick had none, the fix, and the tick's snapshot (replaced when it had one).
        """
        self.counts["at_newest"] += 1
        j = len(self.t) - 1
        i = self.base + j  # newest
        t = self.t[j]
        est = self.est
        if self.snap_k[-1] == i:  # it made its step: the state is this snapshot's, which is replaced
            del self.snap_k[-1], self.snap_v[-1]
        else:
            est.propagate_cov((t - self.t_cov) * 1e-6)
            self.t_cov = t
        self._apply(item, t, j)
        self._snapshot(i, t)

    def _run(self, i: int, correct=None) -> None:
        est = self.est
        j = i - self.base
        est.propagate(self.dt[j], self.f[j], self.g[j])
        self.rot[j] = est.step_rot
        r = self.res[j] if correct is None else correct()
        if r is not None:
            self.res[j] = r
            self._res_any = True
            est.apply_correction(r[0], r[1])
        t = self.t[j]
        fx = self.fixes.get(i)
        if fx is None and t - self.t_cov < self.cov_step_us:
            return
        # a fix gets the covariance of its own tick: updating a covariance that lags the mean by a
        # step (tried for the DMP's 100 fixes a second) lost the filter on every session at 20 ms steps
        est.propagate_cov((t - self.t_cov) * 1e-6)
        self.t_cov = t
        if fx:
            for item in fx:
                self._apply(item, t, j)
        self._snapshot(i, t)

    def _snapshot(self, i: int, t: int) -> None:
        """Keep the estimator's state after tick ``i`` (absolute, instant ``t``) with the gate's run of rejects."""
        self.snap_k.append(i)
        self.snap_v.append((self.est.snapshot(), t, (self.rejects[0], self.rejects[1])))

    def _apply(self, item, t_tick: int, j: int) -> None:
        t_f, kind, seq, value = item
        est = self.est
        dt = (t_f - t_tick) * 1e-6
        D, back = None, 0.0
        if kind == ORI:
            if self.ori_at_newest and dt < -0.5 * self.dt[j]:  # before its tick: bridged back by the gyro
                back = -dt
                D, dt = self._bridge_back(t_f, j)
            d2 = est.update_orientation(value[0], dt, value[1], D, back)
        else:
            d2 = est.update_position(value, dt)[0]
        key = (kind, seq)
        before = self._state.get(key, _NEW)
        if d2 is None:
            self.rejects[kind] += 1
            if self.rejects[kind] >= RESET_AFTER[kind]:
                # the track lost its fixes (a jump, a divergence): widen it and take this fix
                self.counts["gate_resets"] += 1
                if kind == POS:
                    est.inflate_kinematics(5.0, 200.0)
                    d2 = est.update_position(value, dt)[0]
                else:
                    est.inflate_attitude(2.0)
                    d2 = est.update_orientation(value[0], dt, value[1], D, back)
                self.rejects[kind] = 0
        else:
            self.rejects[kind] = 0
        if d2 is None:
            if before == _NEW:
                self.counts["gated_pos" if kind == POS else "gated_ori"] += 1
            if before != _TAKEN:
                self._state[key] = _GATED
        elif before != _TAKEN:
            # accepted for the first time: counted once, and owed to the next pose's flags
            self.counts["applied_pos" if kind == POS else "applied_ori"] += 1
            self.applied_since[kind] += 1
            self._state[key] = _TAKEN

    def _bridge_back(self, t_f: int, n: int):
        """``(D, dt)``: the strapdown rotation from the tick ``k`` nearest ``t_f`` to tick ``n``, and ``t_f - t_k``, s.

        ``D = Exp(rot_{k+1}) ... Exp(rot_n)`` (wxyz), the product of the stored step rotations
        (indices relative to the history's first tick).
        """
        ts = self.t
        k = bisect.bisect_left(ts, t_f, 0, n)
        if k > 0 and t_f - ts[k - 1] < ts[k] - t_f:
            k -= 1  # the nearest tick
        D = (1.0, 0.0, 0.0, 0.0)
        rot = self.rot
        for i in range(k + 1, n + 1):
            r = rot[i]
            D = qmul(D, qexp(r[0], r[1], r[2]))
        return D, (t_f - ts[k]) * 1e-6

    def _trim(self) -> None:
        """Drop the ticks beyond the capacity (one per tick once full): their snapshots and fixes at once, their
        list entries in chunks.

        The history is the last ``capacity`` ticks, from :attr:`first`, exactly, every tick: a fix before it is
        too old, its snapshots and fixes are forgotten as the tick leaves (one at a time: dropping 64 ticks'
        snapshots and fixes in one go cost ~300 us once every 64 ticks, the tick's p99 at 200 Hz).  The six
        per-tick lists keep the ticks before :attr:`first` until :data:`_TRIM_CHUNK` of them have gathered, then
        lose them in one slice deletion each: deleting one head entry a tick moved the whole list every tick (six
        lists of ``capacity`` pointers, 24 KB a tick at the default 1 kHz sizing, whatever the stream's rate;
        4.4 us a tick on the session-13 VM, against 12 us once every 32 ticks, 0.4 us a tick; with chunks of 128,
        the core's L1 read misses -12.8 % at 1 kHz in callgrind's cache model).  Exact: the same states and
        answers as dropping every entry with its tick (:meth:`file` searches the lists from :attr:`first`).
        The fixes are looked for only when the smallest tick holding some leaves (``_fix_lo``): a ``range`` and a
        ``dict.pop`` that found nothing nearly every tick cost 1.6 us a tick at 1 kHz, paced (session 14).
        """
        first = self.first = self.base + len(self.t) - self.capacity
        sk = self.snap_k
        if sk and sk[0] < first:
            n = bisect.bisect_left(sk, first)
            del sk[:n], self.snap_v[:n]
        if self._fix_lo < first:  # a tick with fixes left (fixes are filed at ticks in the history, k >= first)
            fixes, state = self.fixes, self._state
            for k in range(self._fix_lo, first):
                fx = fixes.pop(k, None)
                if fx is not None:
                    for _, kind, seq, _v in fx:
                        state.pop((kind, seq), None)
            # the smallest tick left with fixes: the first at or after `first` (every filed tick is in the
            # history), looked for tick by tick; min(fixes) went over every filed tick (~300 at 200 Hz, where
            # the history is sized for 1 kHz) every other tick: 5.8 % of the daemon's CPU there (perf, session 15)
            k, newest = first, self.base + len(self.t) - 1
            while fixes and k <= newest and k not in fixes:
                k += 1
            self._fix_lo = _NEVER if not fixes else k if k <= newest else min(fixes)  # (min: a guard, never reached)
        drop = first - self.base
        if drop >= _TRIM_CHUNK:
            del self.t[:drop], self.dt[:drop], self.f[:drop], self.g[:drop], self.res[:drop], self.rot[:drop]
            self.base = first


def _order(item):
    return (item[0], item[1], item[2])


# Timeline._span's call compiled with its arguments and results in the slots (_ekf.span), when built
_BOUND = _estimator._ekf is not None and hasattr(_estimator._ekf, "bind")
if _BOUND:
    _estimator._ekf.bind(Timeline, Estimator)

