"""Counters behind the status document (pure: every call takes the time, in us).

Cheap on the hot path (an increment and a compare per datagram), with the
arithmetic done when the status socket is asked.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from fusiond.protocol.limits import REASONS

# rejection reasons of the shell, beside the codec's REASONS
SERVICE_REASONS = (
    "not_allowed",  # sender not in the stream's allowlist / client not in publish.clients
    "too_many_subscribers",  # sub refused: cap reached
    "wrong_port",  # a valid message sent to the other socket (e.g. sub to the ingest port)
    "core_error",  # the fusion core raised on this datagram (a bug; logged once per kind)
)


class SourceStats:
    """Packets, rate and last arrival of one sensor stream.

    The rate is measured over consecutive windows of ``window_us``: the value shown is
    the last complete window's ``packets / elapsed``, and 0 once nothing has arrived for
    two windows.

    Parameters
    ----------
    window_us : int
        Rate window, microseconds.
    """

    __slots__ = ("packets", "last_us", "_win_start", "_win_count", "_rate", "window_us")

    def __init__(self, window_us: int = 1_000_000) -> None:
        self.window_us = window_us
        self.packets = 0
        self.last_us: int | None = None
        self._win_start: int | None = None
        self._win_count = 0
        self._rate = 0.0

    def add(self, now_us: int) -> None:
        """Count one packet arriving at ``now_us``."""
        self.packets += 1
        self.last_us = now_us
        start = self._win_start
        if start is None:
            self._win_start = now_us
            self._win_count = 1
            return
        elapsed = now_us - start
        if elapsed >= self.window_us:
            self._rate = self._win_count * 1e6 / elapsed  # rate = n / dt, Hz
            self._win_start = now_us
            self._win_count = 1
        else:
            self._win_count += 1

    def rate_hz(self, now_us: int) -> float:
        """Packets per second over the last complete window (0 when the stream stopped)."""
        if self.last_us is None or now_us - self.last_us > 2 * self.window_us:
            return 0.0
        return self._rate

    def to_dict(self, now_us: int) -> dict:
        """``{"packets", "rate_hz", "last_age_ms"}`` (``last_age_ms`` None before the first packet)."""
        age = None if self.last_us is None else round((now_us - self.last_us) / 1000.0, 1)
        return {"packets": self.packets, "rate_hz": round(self.rate_hz(now_us), 1), "last_age_ms": age}


class LatencyWindow:
    """The last ``size`` tick latencies (us) and their percentiles.

    Parameters
    ----------
    size : int
        Sliding window length, samples (4096 = about 5 s of two styluses at 400 Hz).
    """

    def __init__(self, size: int = 4096) -> None:
        self.values: deque[int] = deque(maxlen=size)
        self.add = self.values.append  # hot path: one bound-method call per pose

    def summary(self) -> dict:
        """``{"p50", "p99", "max", "n"}`` in us over the window (None values when empty)."""
        if not self.values:
            return {"p50": None, "p99": None, "max": None, "n": 0}
        a = np.fromiter(self.values, dtype=np.int64, count=len(self.values))
        a.sort()
        return {"p50": _percentile(a, 50), "p99": _percentile(a, 99), "max": int(a[-1]), "n": int(a.size)}


def _percentile(a: np.ndarray, q: float) -> int:
    """``round(np.percentile(a, q))`` of sorted integers ``a`` (its default linear method), without its machinery.

    ``x = (n - 1) q / 100``, ``i = floor(x)``: ``a[i] + (x - i) (a[i+1] - a[i])``, rounded half to even as
    ``round`` does.  The status document builds this once a second in the daemon's loop (the live view's
    status frame): ``np.percentile`` cost ~0.4 ms a call there and ~27 ms on its first (its lazy imports),
    long enough for IMU datagrams to wait past the overload bound and be merged.
    """
    x = (a.size - 1) * (q / 100.0)
    i = int(x)
    lo = float(a[i])
    if i + 1 >= a.size:
        return int(round(lo))
    return int(round(lo + (x - i) * (float(a[i + 1]) - lo)))


def new_reason_counts() -> dict[str, int]:
    """A zeroed ``reason -> count`` map with every reason the daemon can report."""
    return {r: 0 for r in (*REASONS, *SERVICE_REASONS)}
