"""Short history of processed IMU ticks, for placing late fixes by sample time.

A stereo fix arrives 20-60 ms after its exposure, a DMP quaternion 5-20 ms
after its sample: by then the tracker has already published poses for the
IMU ticks in between.  :class:`TickHistory` keeps, for the last
``capacity`` ticks of one stylus, the sample instant (daemon clock, us), the
pose (position mm, unwrapped ``[yaw, pitch, roll]`` deg), the increment each
tick applied (mm, deg: predicted by a cell, or held when the tick took a fix)
and whether the tick was anchored to a fix.

Re-anchoring (the model is robot_localization's history rewind, made cheap):
a fix ``y_f`` for instant ``t_f`` lying between ticks ``j-1`` and ``j``
compares with the track interpolated there,

    y_track(t_f) = y[j-1] + alpha * dy[j],  alpha = (t_f - t[j-1]) / (t[j] - t[j-1])

and the correction ``c = y_f - y_track(t_f)`` is added to every tick from
``j`` on, up to (not including) the next tick that was itself anchored to a
fix (a newer fix already fixed the track from there).  Because poses are sums
of increments (position in mm, orientation in Euler angles, as the paper
adds them), shifting by ``c`` is exactly re-applying the stored increments
from the fix onwards; no cell is re-run.  What this approximates: the
increments after ``t_f`` were predicted from feature rows (and, for
position, an auxiliary window) computed with the pre-correction
orientation; a full re-run would rotate the specific force with the corrected
orientation and could predict slightly different increments.

Storage is preallocated ``2 * capacity`` rows; when full, the newest
``capacity`` rows are moved to the front (amortised O(1) per tick), so the
valid rows ``[0, n)`` are always in time order and can be searched with
``numpy.searchsorted``.
"""

from __future__ import annotations

import numpy as np

from fusiond.shared import wrap180

__all__ = ["TickHistory", "TOO_OLD", "STOPPED"]

TOO_OLD = -1  # reanchor result: the fix is older than the history
STOPPED = 0  # reanchor result: a newer anchored tick stops the correction before the newest tick
APPLIED = 1  # reanchor result: the correction reaches the newest tick (the current state)


class TickHistory:
    """Preallocated time-ordered history of one stylus's ticks.

    Parameters
    ----------
    capacity : int
        Ticks kept at least (e.g. history_s * IMU rate); up to twice as many
        are held between compactions.
    """

    __slots__ = ("capacity", "n", "t", "val", "step", "anch")

    def __init__(self, capacity: int) -> None:
        if capacity < 2:
            raise ValueError(f"TickHistory capacity must be >= 2, got {capacity}")
        self.capacity = int(capacity)
        rows = 2 * self.capacity
        self.n = 0
        self.t = np.zeros(rows, dtype=np.int64)  # sample instant, daemon clock, us
        # val[:, 0] position mm, val[:, 1] [yaw, pitch, roll] deg (yaw unwrapped)
        self.val = np.zeros((2, rows, 3), dtype=np.float64)
        self.step = np.zeros((2, rows, 3), dtype=np.float64)  # increment applied at the tick
        self.anch = np.zeros((2, rows), dtype=bool)  # tick anchored to a fix (0 position, 1 orientation)

    def clear(self) -> None:
        """Forget every tick (re-initialisation)."""
        self.n = 0

    @property
    def last_t(self) -> int:
        """Sample instant of the newest tick, us (raises IndexError when empty)."""
        if self.n == 0:
            raise IndexError("empty TickHistory")
        return int(self.t[self.n - 1])

    def push(self, t_us: int, p, ypr, dp, dypr, *, anch_p: bool, anch_o: bool) -> None:
        """Append one tick (time order is the caller's: ticks only move forward)."""
        n = self.n
        if n == self.t.shape[0]:
            c = self.capacity
            self.t[:c] = self.t[n - c : n]
            self.val[:, :c] = self.val[:, n - c : n]
            self.step[:, :c] = self.step[:, n - c : n]
            self.anch[:, :c] = self.anch[:, n - c : n]
            n = c
        self.t[n] = t_us
        self.val[0, n] = p
        self.val[1, n] = ypr
        self.step[0, n] = dp
        self.step[1, n] = dypr
        self.anch[0, n] = anch_p
        self.anch[1, n] = anch_o
        self.n = n + 1

    def set_last(self, kind: int, value) -> None:
        """Overwrite the newest tick's value of ``kind`` (0 position, 1 orientation) and mark it anchored."""
        if self.n:
            self.val[kind, self.n - 1] = value
            self.anch[kind, self.n - 1] = True

    def reanchor(self, kind: int, t_f: int, fix: np.ndarray, tol_us: float, *, wrap_yaw: bool, gain=1.0):
        """Place a fix for a past instant and shift the track after it.

        Parameters
        ----------
        kind : int
            0 position (mm), 1 orientation (``[yaw, pitch, roll]`` deg).
        t_f : int
            The fix's sample instant on the daemon clock, us; at most
            ``tol_us`` after the newest tick.
        fix : ndarray [3]
            The fixed value.
        tol_us : float
            A fix up to this far before the first tick is placed on it.
        wrap_yaw : bool
            Wrap the yaw component of the correction into [-180, 180) deg (the
            fix's yaw is in that range, the track's is unwrapped).
        gain : float or ndarray [3]
            Share of the innovation ``c`` applied as a constant shift (1: the
            fix is taken outright; < 1 blends a noisy fix with the track).

        Returns
        -------
        (code, c, shift)
            ``code`` is :data:`TOO_OLD` (nothing changed), :data:`STOPPED`
            (history shifted up to a newer anchored tick; the current state is
            unaffected) or :data:`APPLIED` (the newest tick was shifted too:
            add ``shift`` to the current state); ``c`` the innovation [3],
            ``shift = gain c`` the correction applied.
        """
        n = self.n
        t = self.t
        if n == 0 or t_f < t[0] - tol_us:
            return TOO_OLD, _ZERO, _ZERO
        val = self.val[kind]
        step = self.step[kind]
        j = int(np.searchsorted(t[:n], t_f, side="left"))  # first tick at or after t_f
        if j == 0:
            track = val[0]
        elif j == n:  # just after the newest tick (within tol): the newest tick takes it
            j = n - 1
            track = val[j]
        else:
            alpha = (t_f - t[j - 1]) / (t[j] - t[j - 1])  # alpha = (t_f - t[j-1]) / (t[j] - t[j-1])
            track = val[j - 1] + alpha * step[j]  # y_track(t_f) = y[j-1] + alpha dy[j]
        c = fix - track  # c = y_f - y_track(t_f)
        if wrap_yaw:
            c[0] = wrap180(c[0])
        later = self.anch[kind, j + 1 : n]
        stop = n
        if later.any():
            stop = j + 1 + int(np.argmax(later))
        shift = c if np.all(gain == 1.0) else gain * c  # y_i <- y_i + gain c for the ticks from the fix on
        val[j:stop] += shift
        self.anch[kind, j] = True
        return (APPLIED if stop == n else STOPPED), c, shift


_ZERO = np.zeros(3)
