"""Graceful overload: a stylus's stale IMU samples are merged, not queued.

When the daemon cannot keep up (a loaded machine, a slow core), datagrams wait in the
socket; ticking through every one of them in turn would publish poses that are later and
later.  The shell instead takes everything that is waiting, and when a stylus's oldest
waiting IMU sample arrived more than ``max_age_us`` ago (the kernel's receive time, so a
burst the link delivered at once is not "waiting") the loop is behind: every stylus then
has its waiting samples merged into one sample, whose pose is for the newest:

* the merged sample has the newest merged ``seq``, ``ts`` and ``tx``, and the means of
  ``a`` and ``g``; ``n`` says how many consecutive samples it stands for (wire key ``n``,
  docs/PROTOCOL.md).  The means keep the integrals: over the ``n`` steps the strapdown
  rotation is ``mean(g) n dt`` and the velocity change ``mean(a) n dt`` (to first order);
* the core runs it as one tick of ``n`` IMU periods
  (:class:`~fusiond.core.tracker.Tracker`), publishing one pose, flagged with ``ov = n``;
* only runs of consecutive ``seq`` merge.  Of each stylus's waiting DMP orientations only
  the newest is kept (each costs a rewind; the newest supersedes the others); stereo
  fixes (20 Hz) are all kept, each applied at its own instant whatever the ticks are.

So a wakeup that finds the loop behind costs one tick per stylus, and a sample waits at
most about ``max_age_us`` plus the length of one such wakeup, however long the overload
lasts.

The rule depends only on the datagrams taken together and the instant they were taken,
and the daemon records the merged samples (what the core was given), so a recording
replays to the same poses.  Pure: times are arguments; no clock, no socket.
"""

from __future__ import annotations

from fusiond.protocol.messages import Dmp, Imu

__all__ = ["merge_stale"]

_U32 = 0xFFFFFFFF


def merge_stale(items: list, max_age_us: int, now_us: int, *, behind: bool = False) -> tuple[list, int, int]:
    """Merge every stylus's waiting IMU samples when one of them is behind (see the module docstring).

    Parameters
    ----------
    items : list of (msg, arrival_us)
        Decoded sensor messages in arrival order (everything that was waiting), each with
        its arrival on the daemon clock (the kernel's receive time), us.
    max_age_us : int
        The loop is behind when a stylus's oldest IMU sample among ``items`` arrived more than
        this before ``now_us``, us; every stylus's samples are then merged.
    now_us : int
        When the items were taken, us.
    behind : bool
        The caller's previous call merged something: the loop is still behind while a stylus has
        two or more samples waiting, whatever their age.  Without this the loop alternated
        between a wakeup that merged (short) and one that found every sample younger than
        ``max_age_us`` and ticked them one by one (long: ~5 slow ticks per stylus), which made
        the next samples old enough to merge again.

    Returns
    -------
    (list, int, int)
        The items with each run of consecutive samples of a stylus replaced by one merged
        sample, at the place of the run's newest sample, and the older DMP orientations left
        out (the items themselves when the loop is not behind); the number of IMU samples merged away (the
        input's IMU samples minus the output's); the number of DMP datagrams left out.
    """
    oldest: dict[int, int] = {}
    waiting: dict[int, int] = {}
    for msg, t in items:
        if type(msg) is Imu:
            waiting[msg.dev] = waiting.get(msg.dev, 0) + 1
            if t < oldest.get(msg.dev, now_us + 1):
                oldest[msg.dev] = t
    stale = any(now_us - t > max_age_us for t in oldest.values())
    if not stale and not (behind and max(waiting.values(), default=0) > 1):
        return items, 0, 0
    # One stylus behind means the loop is: every stylus's waiting samples merge, so that the wakeup costs one
    # tick per stylus.  Merging only the styluses past the age ticked the others sample by sample, ~5 ticks each
    # at 4 x 1 kHz, and their poses came out ~20 ms old, older than the merged ones (bench/daemon.py overload).
    run: dict[int, list] = {}  # dev -> the indices of its open run of consecutive samples
    runs: list[list] = []
    for i, (msg, _) in enumerate(items):
        if type(msg) is not Imu:
            continue
        cur = run.get(msg.dev)
        if cur and ((msg.seq - items[cur[-1]][0].seq) & _U32) == 1:
            cur.append(i)
        else:
            cur = run[msg.dev] = [i]
            runs.append(cur)
    drop: set[int] = set()
    newest_dmp: dict[int, int] = {}
    for i, (msg, _) in enumerate(items):
        if type(msg) is Dmp and msg.dev in oldest:  # a stylus with IMU samples waiting
            j = newest_dmp.get(msg.dev)
            if j is not None:
                drop.add(j if msg.ts >= items[j][0].ts else i)
            if j is None or msg.ts >= items[j][0].ts:
                newest_dmp[msg.dev] = i
    dropped_dmp = len(drop)
    replace: dict[int, tuple] = {}
    merged = 0
    for r in runs:
        if len(r) < 2:
            continue
        msgs = [items[i][0] for i in r]
        w = [m.n or 1 for m in msgs]  # an already merged sample counts for what it stands for
        n = sum(w)
        a = tuple(sum(m.a[j] * k for m, k in zip(msgs, w)) / n for j in range(3))  # mean specific force
        g = tuple(sum(m.g[j] * k for m, k in zip(msgs, w)) / n for j in range(3))  # mean rate
        last = msgs[-1]
        replace[r[-1]] = (Imu(last.dev, last.seq, last.ts, a, g, last.tx, n), items[r[-1]][1])
        drop.update(r[:-1])
        merged += len(r) - 1
    if not drop:
        return items, 0, 0
    return [replace.get(i, it) for i, it in enumerate(items) if i not in drop], merged, dropped_dmp
