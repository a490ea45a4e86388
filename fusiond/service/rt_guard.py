"""The real-time guard: a daemon at a real-time policy that cannot keep up gives it up, once.

The shipped unit runs the daemon at ``SCHED_FIFO`` 10 (docs/DEPLOY.md, "Scheduling"): with a busy
process on every core it keeps the pose latency's p99 under a millisecond where a nice level does
not.  The price comes under overload.  A real-time task that keeps a core busy is stopped by the
kernel once it has run 950 ms of a second (``kernel.sched_rt_runtime_us``), for the rest of that
second: ~50 ms in which no datagram is read, so the poses after it are ~50-100 ms old (measured at
4 x 1 kHz with the core slowed on purpose: the oldest pose 70-102 ms at ``SCHED_FIFO`` 10, against
14-23 ms at the normal policy, whose merging of stale samples bounds it).

So the daemon watches its own loop thread.  When, over the last second, that thread was on a CPU
for at least :data:`DEMOTE_SHARE` of the time *and* the overload rule merged samples in that time,
every thread of the process drops to ``SCHED_OTHER`` (nice unchanged), before the kernel's throttle
would stop it.  It is logged once, listed under ``warnings`` and in the status document's
``scheduling``.  It is one way: the unit's ``RestrictRealtime=yes`` refuses a task's request for a
real-time policy, so only a restart brings it back; a daemon that is overloaded has more to fix than
its priority (fewer styluses, a lower IMU rate, a faster PC).

:class:`RealtimeGuard` is pure: time, CPU time and the overload count come in as arguments, and the
policy change is a function given to it, so a test drives it with made-up clocks.
"""

from __future__ import annotations

import os

DEMOTE_SHARE = 0.8  # the loop thread's CPU share over WINDOW_S at which an overloaded real-time daemon steps down
WINDOW_S = 1.0  # the kernel's real-time period (sched_rt_period_us): the share is judged over this much, s
MIN_SPAN_S = 0.3  # no judgement on less than this much history (just started, or just reset), s
_RT = {getattr(os, "SCHED_FIFO", 1): "fifo", getattr(os, "SCHED_RR", 2): "rr"}


def current_policy() -> tuple[str, int]:
    """The calling thread's scheduling policy (``fifo``, ``rr``, ``other``, ...) and real-time priority."""
    try:
        pol = os.sched_getscheduler(0)
        prio = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        return "unknown", 0
    names = {**_RT, getattr(os, "SCHED_OTHER", 0): "other", getattr(os, "SCHED_BATCH", 3): "batch",
             getattr(os, "SCHED_IDLE", 5): "idle"}
    return names.get(pol, str(pol)), prio


def demote_process() -> str | None:
    """Put every thread of this process at ``SCHED_OTHER`` (priority 0); None, or what failed."""
    errors = []
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except ProcessLookupError:  # a thread that ended meanwhile
            continue
        except OSError as exc:
            errors.append(f"{tid}: {exc.strerror or exc}")
    return "; ".join(errors) or None


class RealtimeGuard:
    """Steps an overloaded real-time daemon down to the normal policy (module docstring).

    Parameters
    ----------
    policy : str
        The daemon's policy at start (:func:`current_policy`); the guard acts only on ``fifo`` and ``rr``.
    priority : int
        Its real-time priority (reported).
    demote : callable
        ``demote() -> str | None``: the policy change (:func:`demote_process`); its error, if any.
    """

    def __init__(self, policy: str, priority: int = 0, demote=demote_process) -> None:
        self.policy, self.priority = policy, priority
        self.realtime = policy in _RT.values()
        self._demote = demote
        self.demoted: dict | None = None  # {"at_us", "cpu_share", "error"} once stepped down
        self._hist: list[tuple[float, float, int]] = []  # (monotonic s, thread CPU s, overload events) samples

    def check(self, mono_s: float, cpu_s: float, overload_events: int, now_us: int) -> bool:
        """Take one sample of the loop thread; step down when due.  True when it stepped down now.

        ``mono_s`` (s, monotonic) and ``cpu_s`` (the loop thread's CPU time, s) are sampled together;
        ``overload_events`` is the daemon's running count of wakeups that merged stale samples.
        The share is ``(cpu_s - cpu_then) / (mono_s - mono_then)`` over the oldest sample within
        :data:`WINDOW_S`.
        """
        if not self.realtime or self.demoted is not None:
            return False
        h = self._hist
        h.append((mono_s, cpu_s, overload_events))
        while len(h) > 1 and mono_s - h[1][0] >= WINDOW_S:  # keep one sample at or beyond the window's start
            h.pop(0)
        m0, c0, e0 = h[0]
        span = mono_s - m0
        if span < MIN_SPAN_S:
            return False
        share = (cpu_s - c0) / span  # the loop thread's share of one CPU over the window
        if share < DEMOTE_SHARE or overload_events <= e0:
            return False
        error = self._demote()
        self.demoted = {"at_us": now_us, "cpu_share": round(share, 3), "error": error}
        if error is None:
            self.realtime = False
        return True

    def status(self) -> dict:
        """The status document's ``scheduling``."""
        return {"policy": self.policy, "priority": self.priority, "demoted": self.demoted}


__all__ = ["DEMOTE_SHARE", "WINDOW_S", "MIN_SPAN_S", "RealtimeGuard", "current_policy", "demote_process"]
