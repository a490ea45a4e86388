"""Clock alignment: map a controller's clock onto the daemon clock, online.

Every sensor message carries ``ts`` (sampling instant) and optionally ``tx``
(transmission instant), both on the *sender's* clock; the daemon stamps each
datagram's arrival on its own clock.  For a sender clock with offset ``o`` that
runs fast by ``drift`` (sender = daemon * (1 + drift) + const) the observations obey

    d_i = arrival_i - sender_i = o + r * (sender_i - t_ref) + delay_i,   delay_i >= 0
    r = 1 / (1 + drift) - 1  (about -drift)

where ``delay_i`` is transport + processing latency (with ``tx``: network and
OS only; with ``ts``: also the sender's processing).  Delays are never
negative, so the clock is the *lower envelope* of the points ``(sender_i,
d_i)``.  We estimate it as the line that lies below every point and is as high
as possible on average,

    maximise  sum_i line(t_i)   subject to  line(t_i) <= d_i  for all i

a two-variable linear program whose optimum is the edge of the lower convex
hull of the points that spans the mean time ``t_bar`` (the classic
"convex-hull skew estimate").  Late packets lie above the hull and do not move
it; only the fastest packets matter.  The constant minimum latency is not
separable from the offset (nothing can separate it without a round trip), so
``to_local(ts)`` is the sampling instant plus that minimum latency: a constant
bias common to all the sender's samples.

Online (:class:`ClockAligner`): points are reduced to one minimum per bin of
``bin_s`` seconds of sender time over a sliding window of ``window_s``
seconds, and the hull line is refitted when a bin opens or a point falls
below the current line.  Until the window spans ``drift_span_s`` the slope is
held at its previous estimate (0 at start) and only the offset is fitted.
A sender clock jump shows as residuals ``r_i = d_i - line(t_i)`` far outside
the envelope:

- ``r_i < -jump_us`` for ``jump_count`` consecutive packets: the packets
  arrive earlier than any physical delay allows, so the sender clock jumped
  forward;
- ``r_i > +jump_us`` for ``jump_count`` consecutive packets whose arrivals are
  spread like their sender times (arrival span >= half the sender span): the
  sender clock went backwards (restart, resync).  A burst of packets released
  after a network stall also has large residuals, but arrives bunched, and a
  single late packet never makes a run.

On a jump the window is cleared, refilled with the run's packets, and the
drift estimate is kept (the oscillator did not change), so the estimate is
usable again after ``jump_count`` packets (25 ms at 200 Hz, 250 ms at 20 Hz).

Offline, the same estimator over a whole recording is
:func:`fusiond.core.clock_fit.fit_clock`.

All times are integer microseconds; the module is pure (reads no clock).
"""

from __future__ import annotations

import bisect
import math
import os
from dataclasses import asdict, dataclass, field

from fusiond.validate import check, check_fields, integer, number, require

__all__ = ["ClockConfig", "ClockAligner", "ClockAlignerPy", "envelope_line"]

_POS = number(gt=0)  # the checks of ClockConfig's fields (fusiond.validate)


@dataclass(frozen=True)
class ClockConfig:
    """Parameters of the lower-envelope clock estimator.

    Parameters
    ----------
    window_s : float
        Sliding window of sender time over which the envelope is fitted, s.
    bin_s : float
        Width of the bins reduced to their minimum ``arrival - sender``, s.
    drift_span_s : float
        The slope (drift) is fitted only once the envelope points span this
        much sender time, s; before that the previous slope is kept.
    max_drift_ppm : float
        Largest accepted |drift|, parts per million; fitted slopes are clipped.
    jump_us : int
        A residual beyond +/- this many microseconds is outside the envelope.
    jump_count : int
        Consecutive out-of-envelope packets that declare a sender clock jump.
    ready_samples : int
        Packets needed (since start or the last jump) before ``ready``.
    ready_span_s : float
        Sender-time span those packets must cover before ``ready``, s.
    """

    window_s: float = field(default=4.0, metadata=check(_POS))
    bin_s: float = field(default=0.1, metadata=check(_POS))
    drift_span_s: float = field(default=1.0, metadata=check(_POS))
    max_drift_ppm: float = field(default=2000.0, metadata=check(number(ge=0)))
    jump_us: int = field(default=50_000, metadata=check(integer(1)))
    jump_count: int = field(default=5, metadata=check(integer(1)))
    ready_samples: int = field(default=5, metadata=check(integer(1)))
    ready_span_s: float = field(default=0.2, metadata=check(number(ge=0)))

    def __post_init__(self) -> None:
        check_fields(self)  # each field's check, beside the field
        require(self.window_s >= 2 * self.bin_s, "window_s",
                f"must be at least two bins (2 * bin_s) (got {self.window_s!r})", owner="ClockConfig")
        require(self.drift_span_s <= self.window_s, "drift_span_s",
                f"must be in (0, window_s] (got {self.drift_span_s!r})", owner="ClockConfig")

    def to_dict(self) -> dict:
        """The fields as a plain dict (for JSON metadata: recordings store them)."""
        return asdict(self)


# ----------------------------------------------------------------------------
# the envelope line (shared by the online estimator and fusiond.core.clock_fit)


def _lower_hull(ts: list[float], ds: list[float]) -> list[tuple[float, float]]:
    """Lower convex hull of points sorted by ``t`` (Andrew's monotone chain)."""
    hull: list[tuple[float, float]] = []
    for p in zip(ts, ds):
        while len(hull) >= 2:
            (ot, od), (at, ad) = hull[-2], hull[-1]
            # cross((o, a), (o, p)) <= 0: a is not strictly below the chord o-p
            if (at - ot) * (p[1] - od) - (ad - od) * (p[0] - ot) <= 0.0:
                hull.pop()
            else:
                break
        hull.append(p)
    return hull


def envelope_line(
    ts: list[float], ds: list[float], prior_slope: float, max_slope: float, min_span: float
) -> tuple[float, float, float]:
    """Fit the lower-envelope line to points sorted by time (the online and the offline fit share it).

    Returns ``(t_a, d_a, slope)`` with line(t) = d_a + slope * (t - t_a), t_a the
    points' mean time.  If the points span at least ``min_span`` the slope is
    the hull edge over t_a (clipped to +/- max_slope), else ``prior_slope``;
    with a given slope, d_a = min_i (d_i - slope * (t_i - t_a)) puts the line
    on the lowest point.
    """
    n = len(ts)
    t_a = math.fsum(ts) / n  # t_bar
    slope = prior_slope
    if n >= 2 and ts[-1] - ts[0] >= min_span:
        hull = _lower_hull(ts, ds)
        if len(hull) >= 2:
            i = 0
            while i < len(hull) - 2 and hull[i + 1][0] < t_a:
                i += 1
            (t1, d1), (t2, d2) = hull[i], hull[i + 1]
            if t2 > t1:
                s = (d2 - d1) / (t2 - t1)  # slope of the hull edge spanning t_bar
                if -max_slope <= s <= max_slope:
                    return t_a, d1 + s * (t_a - t1), s
                slope = max_slope if s > 0 else -max_slope
    d_a = min(d - slope * (t - t_a) for t, d in zip(ts, ds))  # line through the lowest point
    return t_a, d_a, slope


try:  # the same fit compiled (fusiond/core/_envelope.c), bit-identical; optional like the estimator's kernel
    from fusiond.core._envelope import envelope_line as _envelope_c
except ImportError:  # not built: the Python above
    _envelope_c = None
if os.environ.get("FUSIOND_PURE_PYTHON"):
    _envelope_c = None


def _refit(ts: list, ds: list, prior_slope: float, max_slope: float, min_span: float) -> tuple[float, float, float]:
    """:func:`envelope_line` of the aligner's integer points: compiled when built (None: inputs it cannot take)."""
    if _envelope_c is not None:
        r = _envelope_c(ts, ds, prior_slope, max_slope, min_span)
        if r is not None:
            return r
    return envelope_line(ts, ds, prior_slope, max_slope, min_span)


# ----------------------------------------------------------------------------
# online


class ClockAlignerPy:
    """Online lower-envelope estimate of one sender clock (see the module docstring).

    The reference: :data:`ClockAligner` is its compiled twin (``fusiond/core/_clock.c``, the same
    arithmetic, so the same state and instants) when built, this class otherwise.

    Parameters
    ----------
    config : ClockConfig
        Estimator parameters.

    Notes
    -----
    Feed every datagram of one sender with :meth:`update` (its ``tx`` when
    present, else its ``ts``, and its arrival on the daemon clock), then map
    sample instants with :meth:`to_local`.  ``update`` costs O(1) except when
    a bin opens or the envelope moves (a refit over ``window_s / bin_s``
    points).
    """

    __slots__ = (
        "config", "_bin_us", "_nbins", "_jump", "_max_slope", "_drift_span", "_ready_span",
        "_slope", "_resets", "_restarts", "_seen", "_last_restart_at",
        "_ref", "_idx", "_bt", "_bd", "_t_a", "_d_a", "_max_t", "_min_t", "_count",
        "_run", "_run_sign",
    )

    def __init__(self, config: ClockConfig = ClockConfig()) -> None:
        self.config = config
        self._bin_us = max(1, int(round(config.bin_s * 1e6)))
        self._nbins = max(2, int(math.ceil(config.window_s / config.bin_s)))
        self._jump = config.jump_us
        self._max_slope = config.max_drift_ppm * 1e-6
        self._drift_span = config.drift_span_s * 1e6
        self._ready_span = config.ready_span_s * 1e6
        self._slope = 0.0  # d(arrival - sender)/d(sender), dimensionless; survives jumps
        self._resets = 0  # jumps detected while ready
        self._restarts = 0  # every clear, including ones before ready
        self._seen = 0  # updates so far
        self._last_restart_at = 0  # update index of the first packet of the last restart run
        self._clear()

    def _clear(self) -> None:
        self._ref: int | None = None  # sender instant all internal times are relative to
        self._idx: list[int] = []  # bin indices, ascending
        self._bt: list[int] = []  # per bin: sender time of its minimum (relative, us)
        self._bd: list[int] = []  # per bin: minimum arrival - sender (us)
        self._t_a = 0.0
        self._d_a = 0.0
        self._max_t = 0
        self._min_t = 0
        self._count = 0
        self._run: list[tuple[int, int]] = []  # pending out-of-envelope packets (sender, arrival)
        self._run_sign = 0

    # -- properties --------------------------------------------------------

    @property
    def ready(self) -> bool:
        """True once ``ready_samples`` packets spanning ``ready_span_s`` were accepted since start or the last jump."""
        return (
            self._ref is not None
            and self._count >= self.config.ready_samples
            and self._max_t - self._min_t >= self._ready_span
        )

    @property
    def offset_us(self) -> int:
        """Current ``daemon - sender`` offset (incl. the minimum latency) at the newest sender instant, us; 0 before data."""
        if self._ref is None:
            return 0
        return int(round(self._d_a + self._slope * (self._max_t - self._t_a)))

    @property
    def drift_ppm(self) -> float:
        """Rate error of the sender clock against the daemon clock, ppm (positive: the sender runs fast).

        drift = d(sender)/d(daemon) - 1 = 1 / (1 + slope) - 1 = -slope / (1 + slope),
        with slope = d(arrival - sender)/d(sender) the envelope's slope.
        """
        return -self._slope / (1.0 + self._slope) * 1e6

    @property
    def resets(self) -> int:
        """Number of sender clock jumps detected (while ready)."""
        return self._resets

    # -- mapping -----------------------------------------------------------

    def to_local(self, sender_us: int) -> int:
        """Map a sender-clock instant to the daemon clock, us.

        local = sender + d_a + slope * (sender - ref - t_a), monotone
        non-decreasing in ``sender_us`` (|slope| < 1).

        Raises
        ------
        RuntimeError
            If :meth:`update` was never called.
        """
        if self._ref is None:
            raise RuntimeError("ClockAligner.to_local called before any update(): no clock estimate yet")
        s = int(sender_us)
        return s + int(round(self._d_a + self._slope * ((s - self._ref) - self._t_a)))

    def residual_us(self, sender_us: int, arrival_us: int) -> int | None:
        """``arrival - sender`` of an observation minus the envelope at its sender instant, us (None before data).

        Near zero (the delay above the fastest packets) for a packet of the same clock; far outside
        +/- ``jump_us`` when the sender clock jumped (or restarted).
        """
        if self._ref is None:
            return None
        s = int(sender_us)
        return int(round((int(arrival_us) - s) - (self._d_a + self._slope * ((s - self._ref) - self._t_a))))

    def realign(self, sender_us: int, arrival_us: int) -> None:
        """The sender restarted (its caller knows, e.g. from its sequence numbers): start over from this packet.

        The window is cleared and refilled with this one observation (the drift estimate is kept:
        the oscillator did not change), so :meth:`to_local` maps the new clock at once instead of
        after a run of ``jump_count`` out-of-envelope packets.  Counted in :attr:`resets` (when the
        estimate was ready) like a detected jump.
        """
        self._seen += 1
        self._restart([(int(sender_us), int(arrival_us))])

    # -- update ------------------------------------------------------------

    def update(self, sender_us: int, arrival_us: int) -> None:
        """Add one observation.

        Parameters
        ----------
        sender_us : int
            The datagram's ``tx`` if present, else its ``ts`` (sender clock, us).
        arrival_us : int
            The datagram's arrival on the daemon clock, us.
        """
        s = int(sender_us)
        a = int(arrival_us)
        self._seen += 1
        if self._ref is None:
            self._accept(s, a)
            return
        t = s - self._ref
        r = (a - s) - (self._d_a + self._slope * (t - self._t_a))  # residual over the envelope
        jump = self._jump
        if r < -jump:
            sign = -1
        elif r > jump:
            sign = 1
        else:
            if self._run:
                self._run = []
                self._run_sign = 0
            self._accept(s, a)
            return
        if sign < 0 and not self.ready:
            # before the estimate is ready a lower point just lowers the envelope
            self._accept(s, a)
            return
        if sign != self._run_sign:
            self._run = []
            self._run_sign = sign
        run = self._run
        run.append((s, a))
        k = self.config.jump_count
        if len(run) > 10 * k:
            del run[0]
        if len(run) < k:
            return
        if sign > 0:
            s_span = run[-1][0] - run[0][0]
            a_span = run[-1][1] - run[0][1]
            if 2 * a_span < s_span:  # bunched arrivals: a burst after a stall, not a clock jump
                return
        self._restart(run)

    def _restart(self, run: list[tuple[int, int]]) -> None:
        """Sender clock jump: refill a cleared window with the run's packets (drift kept)."""
        if self.ready:
            self._resets += 1
        self._restarts += 1
        self._last_restart_at = self._seen - len(run)
        pts = list(run)
        self._clear()
        for s, a in pts:
            self._accept(s, a)

    def _accept(self, s: int, a: int) -> None:
        """Put one in-envelope observation into its bin and refit when the envelope may move."""
        if self._ref is None:
            self._ref = s
        t = s - self._ref
        d = a - s
        self._count += 1
        if self._count == 1:
            self._min_t = self._max_t = t
        elif t > self._max_t:
            self._max_t = t
        elif t < self._min_t:
            self._min_t = t
        b = t // self._bin_us
        idx = self._idx
        refit = False
        if not idx or b > idx[-1]:
            idx.append(b)
            self._bt.append(t)
            self._bd.append(d)
            drop = 0
            while idx[drop] <= b - self._nbins:
                drop += 1
            if drop:
                del idx[:drop], self._bt[:drop], self._bd[:drop]
                self._min_t = self._bt[0] if self._bt[0] > self._min_t else self._min_t
            refit = True
        else:
            j = bisect.bisect_left(idx, b)
            if j < len(idx) and idx[j] == b:
                if d < self._bd[j]:
                    self._bt[j] = t
                    self._bd[j] = d
                    refit = d < self._d_a + self._slope * (t - self._t_a)
            elif j > 0 or len(idx) < self._nbins:
                # an older bin not yet seen (reordering); older than the window: ignored
                idx.insert(j, b)
                self._bt.insert(j, t)
                self._bd.insert(j, d)
                refit = True
        if refit:
            self._t_a, self._d_a, self._slope = _refit(
                self._bt, self._bd, self._slope, self._max_slope, self._drift_span
            )


try:  # the aligner compiled (fusiond/core/_clock.c), bit-identical; optional like the estimator's kernel
    from fusiond.core import _clock

    _clock.set_refit(_refit)  # its envelope refit is this module's
except ImportError:  # not built: the Python above
    _clock = None
if os.environ.get("FUSIOND_PURE_PYTHON"):
    _clock = None

#: The clock aligner the core uses: the compiled one when built, else :class:`ClockAlignerPy`.
ClockAligner = ClockAlignerPy if _clock is None else _clock.ClockAligner
