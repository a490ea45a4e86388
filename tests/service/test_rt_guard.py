"""The real-time guard: an overloaded daemon at a real-time policy steps down to SCHED_OTHER once, before the kernel's
throttling would stop its loop (fusiond.service.rt_guard); made-up clocks, the policy change recorded."""

from __future__ import annotations

import os

import pytest

from fusiond.service.rt_guard import DEMOTE_SHARE, RealtimeGuard


def _guard(policy="fifo"):
    calls = []
    g = RealtimeGuard(policy, 10, demote=lambda: calls.append(1))
    return g, calls


def _run(g, share: float, seconds: float, events_per_tick: int, t0=0.0, cpu0=0.0, ev0=0):
    """Housekeeping ticks every 0.1 s with the loop thread at ``share`` of a CPU; the first tick that stepped down."""
    t, cpu, ev = t0, cpu0, ev0
    for i in range(int(round(seconds / 0.1))):
        t += 0.1
        cpu += 0.1 * share
        ev += events_per_tick
        if g.check(t, cpu, ev, int(t * 1e6)):
            return i
    return None


def test_a_busy_overloaded_realtime_daemon_steps_down_within_a_second_once():
    g, calls = _guard()
    first = _run(g, 0.97, 3.0, events_per_tick=2)
    assert first is not None and first < 10  # before the kernel's 950 ms of a 1 s period would throttle it
    assert calls == [1] and not g.realtime
    assert g.status()["demoted"]["cpu_share"] >= DEMOTE_SHARE and g.status()["demoted"]["error"] is None
    assert _run(g, 0.97, 2.0, events_per_tick=2, t0=3.0) is None and calls == [1]  # one way, once


def test_a_busy_daemon_that_merges_nothing_keeps_its_policy():
    g, calls = _guard()
    assert _run(g, 0.95, 3.0, events_per_tick=0) is None  # busy but keeping up: no stale samples merged
    assert calls == [] and g.realtime and g.status()["demoted"] is None


def test_an_overloaded_daemon_below_the_share_keeps_its_policy():
    g, calls = _guard()
    assert _run(g, DEMOTE_SHARE - 0.1, 3.0, events_per_tick=1) is None  # a burst of merging, the CPU to spare
    assert calls == []


def test_the_share_is_judged_over_the_last_second_not_since_start():
    g, calls = _guard()
    assert _run(g, 0.2, 5.0, events_per_tick=0) is None  # a quiet start ...
    first = _run(g, 1.0, 2.0, events_per_tick=1, t0=5.0, cpu0=1.0)  # ... then saturated: judged on the last second
    assert first is not None and first < 10 and calls == [1]


def test_a_daemon_at_the_normal_policy_is_left_alone():
    g, calls = _guard("other")
    assert _run(g, 1.0, 3.0, events_per_tick=3) is None and calls == [] and not g.realtime


def test_a_failed_step_down_is_reported_and_not_retried():
    g = RealtimeGuard("rr", 5, demote=lambda: "1234: Operation not permitted")
    assert _run(g, 1.0, 2.0, events_per_tick=1) is not None
    assert g.status()["demoted"]["error"] == "1234: Operation not permitted"
    assert _run(g, 1.0, 2.0, events_per_tick=1, t0=2.0) is None


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no sched_setscheduler here")
def test_demote_process_puts_every_thread_at_the_normal_policy():
    import subprocess
    import sys

    code = ("import os, threading, time\n"
            "from fusiond.service.rt_guard import current_policy, demote_process\n"
            "try:\n    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))\n"
            "except OSError:\n    print('SKIP'); raise SystemExit\n"
            "ev = threading.Event(); t = threading.Thread(target=ev.wait); t.start()\n"
            "print(current_policy(), demote_process(), current_policy(),\n"
            "      sorted({os.sched_getscheduler(int(x)) for x in os.listdir('/proc/self/task')}))\n"
            "ev.set(); t.join()\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    assert out.returncode == 0, out.stderr
    if out.stdout.strip() == "SKIP":
        pytest.skip("not permitted to take a real-time policy here")
    assert out.stdout.strip() == f"('fifo', 1) None ('other', 0) [{os.SCHED_OTHER}]"  # both threads stepped down
