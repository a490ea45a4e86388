"""A sampling profiler by Python function, for a live daemon: ``bench/daemon.py --profile DIR`` loads it.

Run: ``python bench/sampler.py OUT MODULE [ARG ...]`` runs ``python -m MODULE ARG ...`` (the checkout's own code:
this file's parent directory comes first on the path) and, when it exits, writes to ``OUT`` how its CPU time
fell on its Python functions.

How: ``signal.setitimer(ITIMER_PROF)`` sends SIGPROF every ``INTERVAL_S`` of the process's CPU time (user and
kernel, all threads); the handler runs on the main thread at the next bytecode boundary and counts the stack
there: the innermost function as *leaf*, every function on the stack once as *inclusive*.  So a C call's time
(a system call, a compiled kernel) falls on the Python function that made it, and the event loop's own time on
the callback it runs next.  The handler costs a few microseconds a sample (~1 % of a core at the default rate);
the CPU figures of a profiled run are not comparable with an unprofiled one.  Signals that fall due while
one is pending merge, so a stretch of C code longer than the interval counts as one sample: the shares of
functions that spend long in C (a ``sendto``, a compiled kernel) are under-counted against the Python's.

Why not py-spy or perf: on the shared VMs of this project py-spy's attributions were unreliable, and Python
3.11 gives perf no Python frames.  This one needs nothing but the standard library.
"""

from __future__ import annotations

import atexit
import collections
import os
import runpy
import signal
import sys
from pathlib import Path

INTERVAL_S = 0.0005  # CPU time between samples, s
TOP = 60  # functions listed per table

_leaf: collections.Counter = collections.Counter()
_incl: collections.Counter = collections.Counter()
_n = [0]


def _name(code) -> str:
    return f"{Path(code.co_filename).name}:{code.co_name}"


def _on_sample(_sig, frame) -> None:
    _n[0] += 1
    if frame is None:
        return
    _leaf[_name(frame.f_code)] += 1
    seen = set()
    while frame is not None:
        k = _name(frame.f_code)
        if k not in seen:
            seen.add(k)
            _incl[k] += 1
        frame = frame.f_back


def report(n: int, leaf: collections.Counter, incl: collections.Counter, top: int = TOP) -> str:
    """The two tables as text: ``count  share  file:function``, most samples first."""
    lines = [f"samples {n} (one per {INTERVAL_S * 1e3:g} ms of CPU time)", "== leaf (the function running)"]
    lines += [f"{v:7d} {100.0 * v / max(n, 1):5.1f}% {k}" for k, v in leaf.most_common(top)]
    lines.append("== inclusive (the function on the stack)")
    lines += [f"{v:7d} {100.0 * v / max(n, 1):5.1f}% {k}" for k, v in incl.most_common(top)]
    return "\n".join(lines) + "\n"


def start(out: str) -> None:
    """Sample this process from now on; write :func:`report` to ``out`` at exit."""

    def dump() -> None:
        signal.setitimer(signal.ITIMER_PROF, 0.0, 0.0)
        Path(out).write_text(report(_n[0], _leaf, _incl))

    signal.signal(signal.SIGPROF, _on_sample)
    signal.setitimer(signal.ITIMER_PROF, INTERVAL_S, INTERVAL_S)
    atexit.register(dump)


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        raise SystemExit("usage: python bench/sampler.py OUT MODULE [ARG ...]")
    out, module, args = argv[0], argv[1], argv[2:]
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's code, as `python -m` from it
    if sys.path[1] == str(Path(__file__).resolve().parent):
        del sys.path[1]  # not bench/ itself
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    start(out)
    sys.argv = [module] + args
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])
