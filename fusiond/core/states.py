"""The states of a stylus's track: their names, one definition for the tracker, its fix intake and the fusion.

``initializing``, ``tracking`` and ``degraded`` are decided by the tracker
(:mod:`fusiond.core.tracker`, *States*, where the rules are written with the code
that applies them); :meth:`fusiond.core.fusion.Fusion.status` sums the styluses'
states up into one.
"""

from __future__ import annotations

__all__ = ["INITIALIZING", "TRACKING", "DEGRADED"]

INITIALIZING = "initializing"
TRACKING = "tracking"
DEGRADED = "degraded"
