"""Controller restarts: a stylus's sources rebooting mid-session, told by ``seq`` and the clock.

:class:`Restarts` is one of the classes :class:`~fusiond.core.tracker.Tracker` is built
from: the detection for the fix sources (DMP, stereo) and the handling for all three.

A source whose ``seq`` falls more than ``restart_seq_back`` behind its newest is a restarted
controller (a reboot: its sequence numbers start again); so is an IMU whose ``seq`` leaps
ahead further than a bridgeable gap while its clock jumps out of the aligner's envelope (the
track re-initialises either way; the clock must not keep mapping the old one; the IMU's test
is part of its stream rules, :meth:`Tracker.begin <fusiond.core.tracker.Tracker.begin>`).  A
fix source whose ``seq`` leaps ahead is left to the aligner's own jump detection
(``jump_count`` packets).  Its clock is re-aligned at once when the packet lies outside
that clock's envelope (the controller's clock restarted too:
:meth:`~fusiond.core.clock.ClockAligner.realign`), instead of after the aligner's run of
``jump_count`` out-of-envelope packets, during which every fix would be mapped to a wrong
instant.  An IMU restart re-initialises the stylus (its state integrated a stream that
broke off); a DMP or stereo restart keeps the track.  Each restart is counted per source
(``restarts`` in the status) and reported as an event (the tracker's ``events``: the shell
logs them).

``seq`` is a uint32 that wraps: the step from ``prev`` to ``seq`` is ``(seq - prev) & U32``,
and a step of ``HALF_U32`` or more is a ``seq`` behind.
"""

from __future__ import annotations

from fusiond.core.buffers import RecentFixes
from fusiond.core.clock import ClockAligner

__all__ = ["Restarts", "U32", "HALF_U32"]

U32 = 0xFFFFFFFF  # seq is a wrapping uint32: a step is (seq - prev) & U32
HALF_U32 = 1 << 31  # a step of at least this much is a seq behind
_EVENTS_MAX = 64  # restart events kept until the shell takes them (replay never does)
_DMP_FOLLOW = 16  # DMP datagrams after an IMU restart checked for its clock restart (those queued before come first)
_FORGET_ON_RESTART = ("yaw_offset", "gyro_bias", "accel_bias")  # re-learnt after an inertial controller restart


class Restarts:
    """The restart handling of a :class:`~fusiond.core.tracker.Tracker` (see the module docstring).

    A base class of the tracker, not used alone: its state is the tracker's, set in
    ``Tracker.__init__``: ``_newest_seq`` (the newest fix ``seq`` per source),
    ``_recent_seq`` (cleared on a restart), ``_restart_back``, ``_clock_jump_us`` (us),
    ``_dmp_follow``, ``restarts`` (counts per source) and ``events``; an IMU restart also
    clears the DMP fixes (``ori_fixes``, ``dmp_newest``) and sets ``forget_calibration``
    (the engine's next reset forgets those calibration states).
    """

    def _restart(self, source: str, clk: ClockAligner, s: int, arrival_us: int, seq: int, prev_seq: int) -> None:
        """A controller restart seen on ``source``: re-align its clock when it jumped, count it, report it."""
        r = clk.residual_us(s, arrival_us)
        realigned = r is not None and abs(r) > self._clock_jump_us
        if realigned:
            clk.realign(s, arrival_us)
        else:
            clk.update(s, arrival_us)
        self.restarts[source] += 1
        if source == "imu":
            # the DMP is the same controller: its fixes are the old run's, and its clock restarted with
            # the IMU's (re-aligned at its first packet off the old envelope, however its seq moved)
            self.ori_fixes = RecentFixes()
            self.dmp_newest = None
            self._dmp_follow = _DMP_FOLLOW
            self.forget_calibration = _FORGET_ON_RESTART
        ev = self.events
        ev.append({"event": "restart", "dev": self.dev, "source": source, "seq": seq, "prev_seq": prev_seq,
                   "clock_jump_ms": None if r is None else round(r / 1000.0, 1), "realigned": realigned,
                   "arrival_us": arrival_us})
        if len(ev) > _EVENTS_MAX:
            del ev[0]

    def _fix_clock(self, source: str, clk: ClockAligner, msg, arrival_us: int) -> None:
        """Feed a fix's clock observation; a seq far behind the newest is a controller restart."""
        s = msg.ts if msg.tx is None else msg.tx
        seq = msg.seq
        prev = self._newest_seq[source]
        if source == "dmp" and self._dmp_follow:
            r = clk.residual_us(s, arrival_us)
            if r is not None and abs(r) > self._clock_jump_us:  # the inertial controller restarted (seen on the IMU)
                self._dmp_follow = 0
                self._newest_seq[source] = seq
                self._recent_seq[source].clear()
                self._restart(source, clk, s, arrival_us, seq, prev)
                return
            self._dmp_follow -= 1  # DMP datagrams queued before the restart come first
        if prev is not None:
            d = (seq - prev) & U32
            # far behind: a restart (far ahead is left to the aligner's jump detection: a single stray
            # packet must not move the clock, and a fix source has no gap rule that needs it at once)
            if d >= HALF_U32 and (1 << 32) - d > self._restart_back:
                self._newest_seq[source] = seq
                self._recent_seq[source].clear()  # the new run's seqs are not duplicates of the old run's
                self._restart(source, clk, s, arrival_us, seq, prev)
                return
            if d and d < HALF_U32:
                self._newest_seq[source] = seq
        else:
            self._newest_seq[source] = seq
        clk.update(s, arrival_us)
