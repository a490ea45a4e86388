"""Fix intake: a stylus's DMP and stereo datagrams as fixes at their sample instants, now or deferred.

:class:`FixIntake` is one of the classes :class:`~fusiond.core.tracker.Tracker` is built
from: ``on_dmp`` / ``on_pos`` (each datagram's clock, its duplicates, its instant, its fix
handed to the pose engine) and the deferred fix work (:class:`Deferred`, ``settle``).

Fixes and sample time
---------------------
Every message is placed at its ``ts`` mapped onto the daemon clock by its source's
:class:`~fusiond.core.clock.ClockAligner` (fed ``tx`` when present, else ``ts``, with the
arrival).  A DMP fix's instant is then moved back by the DMP's lag behind the gyro
(:class:`~fusiond.core.dmplag.DmpLagEstimator`, ``dmp_lag_estimate``) and the gyro's own
filter delay (``gyro_delay_ms``): the instant of the motion it shows.  The engine places
each fix at that instant, whether it lies before the newest tick (late: the usual case for
vision, by rewind) or after it (pending).  A fix whose ``seq`` is one of its source's recent
ones is a duplicate (dropped, ``dmp_duplicate`` / ``pos_duplicate``); a stereo datagram
without a position is an occlusion (``pos_nil``).

Deferred fix work
-----------------
With ``defer_fix_work`` a DMP datagram (and, for the filter, a stereo datagram; for the
cascade, the refresh a stereo fix triggers) is handled after the pose of the stylus's next
IMU datagram (:meth:`FixIntake.settle`), off the path from an IMU datagram's arrival to its
pose.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from fusiond.core.states import INITIALIZING
from fusiond.protocol.messages import quat_to_ypr_deg

__all__ = ["FixIntake", "Deferred"]

_SEQ_KEEP = 16  # recent fix seqs kept per source (duplicate detection)
_WORK_MAX = 64  # deferred items at most (IMU stream stopped): beyond, the oldest runs at once


def _due(item) -> int:
    return item.after


@dataclass(slots=True)
class Deferred:
    """Fix work held back until the stylus's next IMU datagram has been ingested (``defer_fix_work``).

    Attributes
    ----------
    after : int
        Runs once more than this many IMU datagrams of the stylus were ingested.
    kind : str
        ``"dmp"`` / ``"pos"`` (a datagram: ``msg``, ``arrival_us``) or ``"refresh"`` (the
        cascade's re-run after the stereo fix at ``t_us``).
    """

    after: int
    kind: str
    msg: object = None
    arrival_us: int = 0
    t_us: int = 0


class FixIntake:
    """The fix side of a :class:`~fusiond.core.tracker.Tracker` (see the module docstring).

    A base class of the tracker, not used alone: its state is the tracker's, set in
    ``Tracker.__init__``: the clocks ``clk_dmp`` / ``clk_pos``, ``lag`` (the DMP lag
    estimator, or None) and ``_gdelay_us``, the fixes ``pos_fixes`` / ``ori_fixes`` /
    ``dmp_newest``, ``last_t``, ``_recent_seq``, ``work`` and ``_defer``, ``counts``, ``cfg``;
    it hands fixes to the tracker's ``engine`` while the ``state`` is not ``initializing`` and feeds the clocks through
    :meth:`Restarts._fix_clock <fusiond.core.restarts.Restarts._fix_clock>`.
    """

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
        self.settle()  # work already due (batched: not settled since the last tick) runs first, as one by one
        if self._defer:
            c = self.counts["imu_packets"]
            k = max(1, int(self._dmp_batch_us / self.period + 0.5))  # IMU datagrams per batch (period: measured, us)
            self._defer_work(Deferred((c // k + 1) * k - 1, "dmp", msg, arrival_us))  # due at the next multiple of k
        else:
            self._on_dmp(msg, arrival_us)

    def on_pos(self, msg, arrival_us: int) -> None:
        """Ingest one stereo position (a position fix, or an occlusion when ``p`` is nil).

        The filter engine's stereo datagrams are deferred like DMP ones (their rewind runs
        after the next pose); the cascade's re-anchor at once (their refresh is deferred).
        """
        self.settle()  # work already due (batched: not settled since the last tick) runs first, as one by one
        if self._defer and self.cfg.estimator != "cascade":
            self._defer_work(Deferred(self.counts["imu_packets"], "pos", msg, arrival_us))
        else:
            self._on_pos(msg, arrival_us)

    def _on_dmp(self, msg, arrival_us: int) -> None:
        c = self.counts
        c["dmp_packets"] += 1
        clk = self.clk_dmp
        self._fix_clock("dmp", clk, msg, arrival_us)
        if self._dup("dmp", msg.seq):
            c["dmp_duplicate"] += 1
            return
        t = clk.to_local(msg.ts)
        lag = self.lag
        if lag is not None:
            lag.dmp(t, msg.q)
            t = int(t - lag.lag_us - self._gdelay_us)  # the DMP content describes the motion this long before its stamp
        if self.cfg.estimator == "cascade":  # its cells read the DMP fixes as [yaw, pitch, roll]
            y, pi, r = quat_to_ypr_deg(msg.q)
            v = np.array((y, pi, r))
        else:  # the filter takes the quaternion; only the fix's instant is read here (initialisation)
            v = None
        self.ori_fixes.add(t, v)
        if self.dmp_newest is None or t > self.dmp_newest[0]:
            self.dmp_newest = (t, msg.q)
        if self.last_t["dmp"] is None or t > self.last_t["dmp"]:
            self.last_t["dmp"] = t
        if self.state != INITIALIZING:
            self.engine.place(1, t, msg.q if v is None else v, msg.seq)

    def _on_pos(self, msg, arrival_us: int) -> None:
        c = self.counts
        c["pos_packets"] += 1
        clk = self.clk_pos
        self._fix_clock("pos", clk, msg, arrival_us)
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
            self.engine.place(0, t, v, msg.seq)

    # ------------------------------------------------------------------
    # deferred fix work

    def _defer_work(self, item: Deferred) -> None:
        w = self.work
        if w and w[-1].after > item.after:  # behind DMP work waiting for its batch: kept in order of when it is due
            bisect.insort(w, item, key=_due)
        else:
            w.append(item)
        if len(w) > _WORK_MAX:
            self._run_work(w.pop(0))

    def defer_refresh(self, t_us: int) -> None:
        """Hold the cascade's refresh after a stereo fix at ``t_us`` (one refresh per datagram covers both)."""
        w, n = self.work, self.counts["imu_packets"]
        for it in w:
            if it.after == n and it.kind == "refresh":
                it.t_us = max(it.t_us, t_us)  # the newer fix's, as on arrival
                return
        self._defer_work(Deferred(n, "refresh", t_us=t_us))

    def _run_work(self, item: Deferred) -> None:
        if item.kind == "dmp":
            self._on_dmp(item.msg, item.arrival_us)
        elif item.kind == "pos":
            self._on_pos(item.msg, item.arrival_us)
        elif self.state != INITIALIZING:
            self.engine.refresh(item.t_us)

    def settle(self) -> None:
        """Run the deferred fix work (``defer_fix_work``) whose next IMU datagram has come.

        Rule: work deferred after the stylus's c-th IMU datagram runs once the
        (c+1)-th has been ingested: here, right after that tick's pose, or at
        the start of the next IMU datagram.  DMP work waits for its batch
        (``dmp_batch_ms``): it runs once the stylus's IMU datagram count reaches
        the next multiple of ``k`` (the IMU datagrams in ``dmp_batch_ms``, at least
        1) after c.  Every fix due at the same point is filed with one rewind
        (``hold_fixes`` / ``release_fixes`` of the filter engine): the same state as
        one rewind each, for a fraction of the re-run ticks.  All of it depends only
        on the order of the datagrams, so one-by-one ingest + settle and batched
        ingest + settle give the same poses.
        """
        w = self.work
        n = self.counts["imu_packets"]
        if not w or w[0].after >= n:  # the list is in order of when its items are due
            return
        if len(w) == 1 or w[1].after >= n:
            self._run_work(w.pop(0))
            return
        i = 2
        while i < len(w) and w[i].after < n:
            i += 1
        due = w[:i]
        del w[:i]
        # the filter: one rewind for all the fixes due together (while initializing no fix reaches it)
        held = self.state != INITIALIZING and hasattr(self.engine, "hold_fixes")
        if held:
            self.engine.hold_fixes()
        try:
            for x in due:
                self._run_work(x)
        finally:
            if held:
                self.engine.release_fixes()
