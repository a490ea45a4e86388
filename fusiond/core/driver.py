"""One path from datagram to pose: what the daemon, replay and the benches run around :class:`Fusion`.

Per ingest datagram (or batch of datagrams), every driver of the core does the same steps, written once here:

1. **decode and classify** (:meth:`Driver.admit`): the bytes through :func:`fusiond.protocol.codec.decode` with the
   run's decode limits; a datagram the codec rejects is counted under its reason, a valid message that is not a
   sensor message (a pose, sub, ack sent to the ingest port) under ``wrong_port``; the one place rejections
   before the core are counted;
2. **ingest and order** (:meth:`Driver.ingest`): one message through ``Fusion.ingest``, several through
   ``Fusion.ingest_many`` (one cell call per stage for all styluses), whose poses are put back in the order
   one-by-one calls would give (poses of an earlier IMU datagram first): a batched run publishes what a replay
   of it gives, pose for pose;
3. the caller hands the poses on (the daemon publishes them, replay collects them); a pose becomes a protocol
   ``pose`` message by :func:`fusiond.core.poses.pose_message` / :func:`~fusiond.core.poses.pose_datagram`;
4. **settle** (:meth:`Driver.settle`): the fix work ``FusionConfig.defer_fix_work`` held back, once the
   poses are out.

The daemon adds only what a live run needs around these steps (sender allowlists, the recorder, overload
merging, its error policy); replay adds pacing.  Pure: no clock is read, every time is given.
"""

from __future__ import annotations

from fusiond.protocol.codec import decode
from fusiond.protocol.limits import DEFAULT_LIMITS, REASONS, Limits, ProtocolError
from fusiond.protocol.messages import Dmp, Imu, Pos

__all__ = ["Driver", "SENSOR_STREAMS", "new_rejection_counts", "order_like_one_by_one"]

SENSOR_STREAMS = {Imu: "imu", Dmp: "dmp", Pos: "pos"}  # message type -> stream (recording topic) name


def new_rejection_counts() -> dict[str, int]:
    """A zeroed ``reason -> count`` map of what :meth:`Driver.admit` counts: the codec's reasons and ``wrong_port``."""
    counts = {r: 0 for r in REASONS}
    counts["wrong_port"] = 0
    return counts


def order_like_one_by_one(poses: list, batch) -> None:
    """Sort, in place, the poses of ``Fusion.ingest_many(batch)`` into the order one-by-one ``ingest`` calls give.

    ``ingest_many`` groups its poses by round across styluses; one-by-one calls give the poses of an earlier IMU
    datagram first.  The values do not depend on batching (the cells compute rows independently); only this
    order does.  A duplicate IMU datagram keeps its first copy's place.
    """
    order: dict = {}
    for i, (m, _) in enumerate(batch):
        if type(m) is Imu:
            order.setdefault((m.dev, m.seq), i)
    last = len(batch)
    poses.sort(key=lambda pe: order.get((pe.dev, pe.imu_seq), last))


class Driver:
    """Decode, classify, ingest, order and settle around one fusion core.

    Parameters
    ----------
    fusion : Fusion
        The core (or anything with its ``ingest`` / ``ingest_many`` / ``settle``).
    limits : Limits
        Decode limits (the physical ranges a datagram must respect).
    rejected : dict of str to int, optional
        The counts to add rejections to (the daemon passes its own, which holds its shell's reasons too);
        default :func:`new_rejection_counts`.

    Attributes
    ----------
    last_rejection : str or None
        The reason of the newest datagram :meth:`admit` refused (set only when it refuses one).
    """

    __slots__ = ("fusion", "limits", "rejected", "last_rejection")

    def __init__(self, fusion, limits: Limits = DEFAULT_LIMITS, rejected: dict | None = None) -> None:
        self.fusion = fusion
        self.limits = limits
        self.rejected = new_rejection_counts() if rejected is None else rejected
        self.last_rejection: str | None = None

    def admit(self, data: bytes):
        """The sensor message in ``data`` (an ``Imu``, ``Dmp`` or ``Pos``), or None, counted under its reason."""
        try:
            msg = decode(data, self.limits)
        except ProtocolError as exc:
            self.rejected[exc.reason] += 1
            self.last_rejection = exc.reason
            return None
        if type(msg) not in SENSOR_STREAMS:
            self.rejected["wrong_port"] += 1  # a valid pose / sub / ack on the ingest port
            self.last_rejection = "wrong_port"
            return None
        return msg

    def ingest(self, items: list) -> list:
        """The poses of ``items`` (``[(msg, arrival_us), ...]``, arrival order), in one-by-one order.

        One item goes through ``Fusion.ingest``; more through ``Fusion.ingest_many``
        (:func:`order_like_one_by_one`).
        """
        if len(items) == 1:
            msg, arrival = items[0]
            return self.fusion.ingest(msg, arrival)
        poses = self.fusion.ingest_many(items)
        if len(poses) > 1:
            order_like_one_by_one(poses, items)
        return poses

    def settle(self) -> None:
        """Run the deferred fix work that is due (after the poses are out)."""
        self.fusion.settle()
