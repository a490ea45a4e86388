"""The demo's live table: errors of the received poses against the truth, ingest rates, one row a second.

:class:`_Scorer` gives position errors (mm) and orientation errors (deg, with the
DMP's two constant frame offsets fitted out) of poses matched to the truth;
:class:`_IngestRates` gives packets/s per stream from the daemon's packet
counters; :func:`_live_line` formats one row under :data:`LIVE_HEADER`.
"""

from __future__ import annotations

import numpy as np

from fusiond.protocol.messages import Pose


class _Scorer:
    """Errors of received poses against the simulator's truth, matched by (dev, imu_seq).

    The DMP reports its own frame: offset from the truth by a constant heading
    (world side) and its mounting (body side).  Both are fitted per stylus
    (:func:`fusiond.metrics.two_sided_offsets`) on the poses matched so far, once
    :data:`ALIGN_POSES` are in and again each time their number has doubled, and held
    between fits, so the live line cannot hide a slowly growing error for long.  (One
    world-side offset alone leaves the mounting tilt in the error: about 1 deg.)
    """

    ALIGN_POSES = 400  # 2 s at 200 Hz
    FIT_SAMPLES = 600  # poses one fit uses (evenly spaced): ~0.1 s of CPU

    def __init__(self, truth: dict):
        self.truth = truth
        self.offset: dict = {}  # dev -> (C_w, C_b, poses fitted on)

    def errors(self, poses: list[Pose]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position error norms (mm), orientation error angles (deg, offsets removed) and ts of matched poses."""
        from fusiond.metrics import rotations, two_sided_offsets

        rows = [(p, self.truth[(p.dev, p.imu_seq)]) for p in poses if (p.dev, p.imu_seq) in self.truth]
        if not rows:
            return np.zeros(0), np.zeros(0), np.zeros(0)
        dev = np.array([r[0].dev for r in rows])
        est_p = np.array([r[0].p for r in rows])
        est_q = np.array([r[0].q for r in rows])
        ref_p = np.array([r[1][1] for r in rows])
        ref_q = np.array([r[1][2] for r in rows])
        pe = np.linalg.norm(est_p - ref_p, axis=1)
        oe = np.full(len(rows), np.nan)
        for d in np.unique(dev):
            sel = dev == d
            n = int(sel.sum())
            fitted = self.offset.get(d, (None, None, 0))[2]
            if n >= self.ALIGN_POSES and n >= 2 * max(fitted, self.ALIGN_POSES // 2):
                cw, cb = two_sided_offsets(est_q[sel], ref_q[sel], max_samples=self.FIT_SAMPLES)
                self.offset[d] = (cw, cb, n)
            if d not in self.offset:
                continue
            cw, cb, _ = self.offset[d]
            rel = (cw * rotations(ref_q[sel]) * cb).inv() * rotations(est_q[sel])  # (C_w R_ref C_b)^T R_est
            oe[sel] = np.degrees(rel.magnitude())
        return pe, oe, np.array([r[0].ts for r in rows])


STREAMS = ("imu", "dmp", "pos")


class _IngestRates:
    """Per-stream ingest rates, packets/s, from the daemon's packet counters between two status reads.

    The status document's ``rate_hz`` is the rate over the last complete 1 s window
    and reads 0 until a stream's first window closes (up to a second after its first
    packet, while poses already flow); the counters' difference over the table's own
    interval has no such window.
    """

    def __init__(self) -> None:
        self.prev: tuple[float, dict] | None = None

    def update(self, status: dict, now_s: float) -> dict[str, float]:
        """Rates since the previous call (NaN on the first call, or when a counter is missing).

        Parameters
        ----------
        status : dict
            The daemon's status document (``sources.<stream>.packets``).
        now_s : float
            When it was read, s (any monotonic clock).
        """
        src = status.get("sources", {}) if status else {}
        packets = {k: src.get(k, {}).get("packets") for k in STREAMS}
        prev, self.prev = self.prev, (now_s, packets)
        if prev is None or now_s <= prev[0]:
            return {k: float("nan") for k in STREAMS}
        dt = now_s - prev[0]
        return {k: float("nan") if packets[k] is None or prev[1][k] is None else (packets[k] - prev[1][k]) / dt
                for k in STREAMS}


LIVE_HEADER = (f"{'t':>6} {'imu':>7} {'dmp':>7} {'pos':>7} {'poses':>7} {'lat p50':>8} {'lat p99':>8} "
               f"{'|dp|':>7} {'dq':>8} {'state':>12}\n"
               f"{'s':>6} {'pkt/s':>7} {'pkt/s':>7} {'pkt/s':>7} {'/s':>7} {'us':>8} {'us':>8} "
               f"{'mm':>7} {'deg':>8} {'':>12}")


def _live_line(t_s: float, rates: dict, poses_per_s: float, lat: np.ndarray, pe: np.ndarray, oe: np.ndarray,
               state: str) -> str:
    """One row of the live table (units in :data:`LIVE_HEADER`; ``dq`` reads ``align`` until the offsets are fitted)."""
    r = " ".join(f"{rates[k]:7.1f}" if np.isfinite(rates[k]) else f"{'-':>7}" for k in STREAMS)  # -: no status
    lat = lat if len(lat) else np.zeros(1)
    dp = f"{np.mean(pe):7.3f}" if len(pe) else f"{'-':>7}"
    dq = f"{np.nanmean(oe):8.4f}" if np.isfinite(oe).any() else f"{'align' if len(pe) else '-':>8}"
    return (f"{t_s:6.1f} {r} {poses_per_s:7.0f} {np.percentile(lat, 50):8.0f} {np.percentile(lat, 99):8.0f} "
            f"{dp} {dq} {state:>12}")
