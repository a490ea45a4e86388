"""The benchmark floor: a core that holds the newest fixes.

It estimates nothing.  It exists so that the daemon's cost can be measured against
what its shell alone costs (the core made slow on purpose, for overload tests, is
:class:`fusiond.service.engine.SlowFusion`: it reads a clock, so it lives in the shell):

* :class:`HoldFusion` (``fusiond run --core hold``): the same ingest interface as
  :class:`~fusiond.core.fusion.Fusion`, but a pose per IMU datagram is just the newest
  stereo position and the newest DMP orientation of the stylus.  Run by
  ``bench/daemon.py`` in the same invocation as the real core: the *floor* of the
  service shell (sockets, decode, admission, publishing, status) on the same sessions.
Pure: times are integers given by the caller; no clock is read.
"""

from __future__ import annotations

from fusiond.core.poses import PoseEstimate, new_pose
from fusiond.protocol.messages import M_ORI, M_POS, Dmp, Imu, Pos, quat_to_ypr_deg

__all__ = ["HoldFusion"]


class _HeldStylus:
    __slots__ = ("p", "q", "ypr", "m", "ticks", "imu_period_us")

    def __init__(self) -> None:
        self.p = None
        self.q = None
        self.ypr = None
        self.m = 0
        self.ticks = 0
        self.imu_period_us = None  # read by the daemon's IMU-rate check: unknown


class HoldFusion:
    """Hold the newest fixes: one pose per IMU datagram once a stylus has a position and a DMP fix.

    The pose's ``ts`` is the IMU datagram's arrival (no clock alignment), ``m`` the fixes
    that arrived since the previous pose.  No history, no gaps, no duplicates: the floor.
    """

    cells = None

    def __init__(self) -> None:
        self._devs: dict[int, _HeldStylus] = {}

    def tracker(self, dev: int) -> _HeldStylus:
        s = self._devs.get(dev)
        if s is None:
            s = self._devs[dev] = _HeldStylus()
        return s

    @property
    def devs(self) -> list[int]:
        return sorted(self._devs)

    def imu_periods(self) -> dict[int, float | None]:
        """Per stylus: None (the floor measures no IMU period)."""
        return {dev: self._devs[dev].imu_period_us for dev in sorted(self._devs)}

    def ingest(self, msg, arrival_us: int) -> list[PoseEstimate]:
        s = self._devs.get(msg.dev) or self.tracker(msg.dev)
        tm = type(msg)
        if tm is Imu:
            if s.p is None or s.q is None:
                return []
            s.ticks += 1
            m, s.m = s.m, 0
            n = msg.n
            return [new_pose(msg.dev, msg.seq, arrival_us, s.p, s.q, s.ypr, m, arrival_us, None, None,
                             n if n and n > 1 else None)]
        if tm is Pos:
            if msg.p is not None:
                s.p = msg.p
                s.m |= M_POS
        elif tm is Dmp:
            s.q = msg.q
            s.ypr = quat_to_ypr_deg(msg.q)
            s.m |= M_ORI
        else:
            raise TypeError(f"HoldFusion.ingest takes Imu, Dmp or Pos messages, not {tm.__name__}")
        return []

    def ingest_many(self, items) -> list[PoseEstimate]:
        out: list[PoseEstimate] = []
        for msg, arrival in items:
            out += self.ingest(msg, arrival)
        return out

    def settle(self) -> None:
        pass

    def status(self, now_us: int) -> dict:
        per = {str(d): {"state": "tracking" if s.p is not None and s.q is not None else "initializing",
                        "ticks": s.ticks, "poses": s.ticks, "estimator": "hold"}
               for d, s in sorted(self._devs.items())}
        ticks = sum(s.ticks for s in self._devs.values())
        states = {v["state"] for v in per.values()}
        return {"state": "initializing" if not per or "initializing" in states else "tracking",
                "ticks": ticks, "poses": ticks, "styluses": per}
