"""The pure fusion core: one tracker per stylus, fed datagrams with their arrival times.

:class:`Fusion` is what the daemon (``fusiond run``) and the replay
(``fusiond replay``) drive: both hand it every decoded sensor message with
the arrival time on the daemon clock, and publish the :class:`PoseEstimate`
it returns.  Nothing here reads a clock, opens a socket or imports torch, so
a replay of the same datagrams with the same times yields the same poses.
The shape follows robot_localization: the filter math lives apart from the
node, every measurement carries its own time, and late measurements rewind a
short history.

The per-stylus rules (states, the paper's four cases per IMU tick, fixes
placed by sample time, gap / duplicate handling) are in
:mod:`fusiond.core.tracker` (the fixes: :mod:`fusiond.core.fix_intake`; controller
restarts: :mod:`fusiond.core.restarts`); the rewind in :mod:`fusiond.core.history`.

Fix work off the tick path (``FusionConfig.defer_fix_work``, the default):
a DMP datagram, and the whole-cascade refresh a stereo fix triggers, are
done after the pose of the stylus's next IMU tick, in :meth:`Fusion.settle`,
which the daemon calls after publishing and replay after every ingest.

Batching: :meth:`Fusion.ingest_many` takes several datagrams at once and
runs the cells once per stage for all styluses that tick together (one ORT
call of batch B instead of B calls); per stylus, datagrams are processed in
the order given, so the result equals ``ingest`` one by one (poses are
grouped per round, so the order across styluses may differ).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from fusiond.core.clock import ClockConfig
from fusiond.core.poses import PoseEstimate
from fusiond.core.states import DEGRADED, INITIALIZING, TRACKING
from fusiond.core.tracker import TICK, Tracker, run_ticks
from fusiond.protocol.messages import Dmp, Imu, Pos
from fusiond.validate import boolean, check, check_fields, finite_vector, integer, number, one_of, require

__all__ = ["FusionConfig", "Fusion", "PoseEstimate", "ESTIMATORS"]

ESTIMATORS = ("filter", "cascade")
_POS = number(gt=0)  # the checks of FusionConfig's fields (fusiond.validate)
_NONNEG = number(ge=0)


@dataclass(frozen=True)
class FusionConfig:
    """Parameters of the fusion core (flat and JSON-friendly: the recorder stores them).

    Parameters
    ----------
    degraded_after_s : float
        A stylus whose newest valid stereo fix or DMP fix was sampled more
        than this long before the current IMU tick is ``degraded``, s.
    history_s : float
        Span of ticks kept for placing late fixes, s (vision is 20-60 ms late).
    max_imu_rate_hz : float
        Highest IMU rate the history is sized for (history_s * rate ticks), Hz.
    nominal_imu_rate_hz : float
        IMU rate assumed until the period is measured from the stream, Hz.
    max_bridge_samples : int
        IMU gaps of up to this many missing samples are bridged by
        interpolation; longer gaps re-initialise the tracker.
    imu_timeout_s : float
        No IMU datagram for this long (arrival time) re-initialises, s.
    restart_seq_back : int
        An IMU ``seq`` more than this far behind the newest means a sender
        restart (re-initialise); closer behind, a late packet (dropped).  A DMP
        or stereo ``seq`` this far behind is a restart of its controller too;
        either way the source's clock is re-aligned at once when it jumped
        (:mod:`fusiond.core.restarts`).
    estimator : str
        ``"filter"``: the physics-first strapdown Kalman filter
        (:mod:`fusiond.core.estimator`, :mod:`fusiond.core.filter_engine`), no cells;
        ``"cascade"``: the paper's learned cascade cells (:mod:`fusiond.core.cascade`).
        Measured side by side in docs/LEARNING.md (``bench/accuracy.py``).
    rewind : bool
        True: late fixes are applied at their sample time (the cascade re-anchors the
        track; the filter runs the ticks since again).  False: every fix is applied on
        arrival, at the newest tick (for measuring the gain).
    rewind_dmp : bool
        The filter only.  True (default): a late DMP fix is placed at its own tick by a
        rewind, like a stereo fix (re-running every tick since, with their covariance
        steps and fixes).  False: it is applied at the newest tick, bridged back to its
        instant by the strapdown rotation of the ticks since (the gyro increments the
        history holds), re-running at most the ticks since the last covariance step.
        Cheaper, as accurate in motion, but a worse accelerometer-bias estimate at rest, so not
        the default: the figures are in docs/LEARNING.md (*Cost*, ``rewind_dmp = false``).
    init_max_fix_age_s : float
        Fixes used for initialisation must be at most this old at the tick, s.
    init_min_pos_fixes : int
        Valid stereo fixes needed before initialising (Gamma needs position
        increments: with one fix it could only assume rest).
    time_jump_us : int
        A mapped IMU sample time further than this from the previous tick +
        seq step * period is replaced by the expected time, us.
    max_future_s : float
        Fixes sampled further than this ahead of the newest tick are dropped, s.
    adaptive_fix_gain : bool
        With ``gamma_smooth_s``: blend each late stereo fix with the track by
        a per-axis gain ``K = 1 - R / S`` from the measured noise (``R``: the
        residual variance of the quadratic through the recent fixes; ``S``:
        the mean square innovation), i.e. the Kalman gain ``P / (P + R)``.
    fix_gain_min : float
        Lower clip of the adaptive gain.
    fix_noise_fixes : int
        Fixes in the running means ``R`` and ``S`` (EMA weight 1 / this).
    coast_tau_s : float
        While no stereo fix has been sampled for ``coast_after_s``, the
        auxiliary (velocity-like) window decays with this time constant, s,
        so the track coasts to rest instead of drifting; 0 disables.
    coast_after_s : float
        Age of the newest stereo fix after which coasting starts, s.
    reinit_on_fix : bool
        Re-run the whole PCasLSTM (``initialize``) on every stereo fix placed
        by sample time: Gamma from the fixes, a fresh auxiliary window, and
        the increments of the ticks since the fix re-estimated (see the
        tracker docstring).  False is the paper (one initialisation).
    gamma_smooth_s : float
        With ``reinit_on_fix``: Gamma's ``y_prev`` from a least-squares
        quadratic through the stereo fixes of the last ``gamma_smooth_s``
        seconds instead of straight lines between fixes (stereo noise and
        aliased tremor make two-fix increments noisy; the training labels
        were smoothed too); 0 uses the lines.
    velocity_bias_gain : float
        With ``reinit_on_fix``: gain of an integral correction ``v_b`` (mm
        per IMU step) added to the re-estimated increments, fed by each fix's
        innovation ``c`` over the ``K`` steps since the previous fix
        (``v_b += gain c / K``).  A per-device accelerometer bias the cells
        cannot know integrates into a steady velocity error over the
        cascade's window; 0 disables.
    dmp_lag_estimate : bool
        Estimate the DMP's lag behind the raw gyroscope online
        (:class:`~fusiond.core.dmplag.DmpLagEstimator`) and place every DMP
        fix at its stamp minus that lag.  The shipped orientation cell is
        trained on labels moved the same way (tools/train_shipped.py).
    dmp_lag_prior_ms : float
        Lag behind the gyro assumed until the estimate is ready (~2 s of DMP
        fixes), ms (nominal DMP latency 10 ms minus the gyro's 4.8 ms).
    gyro_delay_ms : float
        Delay of the raw gyro behind the motion, ms: the MPU-6050 low-pass
        filter's (DLPF_CFG 3: 4.8 ms, datasheet register 26).  With
        ``dmp_lag_estimate``, a DMP fix is placed at its stamp minus the
        estimated lag minus this, i.e. at the instant of the motion it shows.
    imu_link_latency_ms : float
        The inertial controller's one-way latency to the daemon that the clock mapping
        cannot see (it maps a sample to its instant plus the minimum transport delay), ms;
        the filter publishes each pose that much (plus the gyro delay) ahead of its state.
        (est.) 0.5 ms, the middle of a switched LAN's 0.1-1 ms; a lab may measure it (half a ping).
    lever_arm_mm : tuple of 3 float
        The filter's prior for the tip relative to the accelerometer, mm, body axes (body
        +z from the tip to the back end: about (0, 0, -length)); it is refined online
        with a 40 mm prior sigma along the stylus.
    stereo_sigma_mm : float
        The filter's prior stereo fix noise per axis, mm, until it has learned the rig's
        (anisotropic) noise from the fixes themselves.
    gate_chi2 : float
        Mahalanobis gate of the filter's innovations (chi-square, 3 degrees of freedom):
        a fix further out is rejected and counted (16.27: p = 0.001); 0 disables.
    residual_cells : bool
        With the filter: add the learned residual cells' correction to each tick's strapdown
        increment (:mod:`fusiond.core.residual`; the model set must hold
        ``residual-*.json``, ``tools/train_residual.py``).  Measured against the filter alone
        in docs/LEARNING.md.
    hold_blend_after_s : float
        With the filter: once the newest stereo fix is older than this (an occlusion), the
        published tip is the filter's weighed against holding that fix, by inverse variance
        (:meth:`FilterEngine.pose <fusiond.core.filter_engine.FilterEngine.pose>`): early in a
        session the strapdown drifts faster than a still hand moves; 0 disables.
    hold_blend_speed_mm_s : float
        The least tip speed the held fix's uncertainty grows with, mm/s (the speed over the
        last 0.5 s of fixes when higher).
    defer_fix_work : bool
        Keep fix handling off the path from an IMU datagram's arrival to its
        pose: a DMP datagram is applied, and the whole-cascade refresh a
        stereo fix triggers with ``reinit_on_fix`` (0.3-0.9 ms) is run, after
        the pose of the stylus's next IMU tick, in :meth:`Fusion.settle`
        (which the daemon calls after publishing).  A stereo fix still
        re-anchors the track at once.  The refresh then no longer delays IMU
        datagrams that arrive meanwhile, and DMP work runs with warm caches
        right after a tick, at a small cost in position accuracy: the figures
        are in docs/LEARNING.md (the ``defer_fix_work`` row of the deviations'
        table).  Recordings made before this key existed replay with False.
    dmp_batch_ms : float
        With ``defer_fix_work``: a DMP datagram's work waits until the stylus's IMU
        datagram count reaches the next multiple of the IMU datagrams in this span
        (at least the next one, as with 0), and every fix then due shares one
        rewind: at 100 DMP fixes a second, 20 ms files them in pairs, re-running
        about a third fewer ticks, for a fix reaching the pose up to 15 ms later.
        The figures are in docs/LEARNING.md (*Cost*).
    seed : int
        Seed of the Gamma ``random`` initialisation (per stylus: seed + dev).
    """

    degraded_after_s: float = field(default=0.5, metadata=check(_POS))
    history_s: float = field(default=0.5, metadata=check(_POS))
    max_imu_rate_hz: float = field(default=1000.0, metadata=check(_POS))
    nominal_imu_rate_hz: float = field(default=200.0, metadata=check(_POS))
    max_bridge_samples: int = field(default=4, metadata=check(integer(0)))
    imu_timeout_s: float = field(default=0.5, metadata=check(_POS))
    restart_seq_back: int = field(default=256, metadata=check(integer(1)))
    rewind: bool = field(default=True, metadata=check(boolean))
    rewind_dmp: bool = field(default=True, metadata=check(boolean))
    init_max_fix_age_s: float = field(default=0.5, metadata=check(_POS))
    init_min_pos_fixes: int = field(default=2, metadata=check(integer(1)))
    time_jump_us: int = field(default=20_000, metadata=check(integer(1)))
    max_future_s: float = field(default=1.0, metadata=check(_POS))
    adaptive_fix_gain: bool = field(default=True, metadata=check(boolean))
    fix_gain_min: float = field(default=0.2, metadata=check(number(gt=0, le=1)))
    fix_noise_fixes: int = field(default=40, metadata=check(integer(1)))
    coast_tau_s: float = field(default=0.01, metadata=check(_NONNEG))
    coast_after_s: float = field(default=0.08, metadata=check(_NONNEG))
    reinit_on_fix: bool = field(default=True, metadata=check(boolean))
    gamma_smooth_s: float = field(default=0.4, metadata=check(_NONNEG))
    velocity_bias_gain: float = field(default=0.1, metadata=check(_NONNEG))
    dmp_lag_estimate: bool = field(default=True, metadata=check(boolean))
    dmp_lag_prior_ms: float = field(default=5.0, metadata=check(number(ge=-50, le=100, unit="ms")))
    gyro_delay_ms: float = field(default=4.8, metadata=check(number(ge=0, le=50, unit="ms")))
    defer_fix_work: bool = field(default=True, metadata=check(boolean))
    dmp_batch_ms: float = field(default=0.0, metadata=check(number(ge=0, le=100, unit="ms")))
    seed: int = field(default=0, metadata=check(integer(0)))
    estimator: str = field(default="filter", metadata=check(one_of(ESTIMATORS)))
    imu_link_latency_ms: float = field(default=0.5, metadata=check(number(ge=0, le=50, unit="ms")))
    lever_arm_mm: tuple = field(default=(0.0, 0.0, -90.0), metadata=check(finite_vector(3, 500, "mm")))
    stereo_sigma_mm: float = field(default=0.6, metadata=check(number(gt=0, le=50, unit="mm")))
    gate_chi2: float = field(default=16.27, metadata=check(_NONNEG))
    residual_cells: bool = field(default=False, metadata=check(boolean))
    hold_blend_after_s: float = field(default=0.15, metadata=check(_NONNEG))
    hold_blend_speed_mm_s: float = field(default=5.0, metadata=check(_NONNEG))

    def __post_init__(self) -> None:
        check_fields(self)  # each field's check, beside the field
        require(self.nominal_imu_rate_hz <= self.max_imu_rate_hz, "nominal_imu_rate_hz",
                f"must not exceed max_imu_rate_hz (got {self.nominal_imu_rate_hz!r})", owner="FusionConfig")

    @classmethod
    def paper(cls, **kw) -> "FusionConfig":
        """The paper's fusion, every measured deviation off (fixes taken outright, one initialisation).

        ``estimator="cascade"``, ``reinit_on_fix=False``, ``coast_tau_s=0``,
        ``velocity_bias_gain=0``, ``gamma_smooth_s=0``, ``dmp_lag_estimate=False``,
        ``adaptive_fix_gain=False``, ``defer_fix_work=False`` (every fix handled on
        arrival); other fields as given in ``kw`` or their defaults.
        """
        base = dict(estimator="cascade", reinit_on_fix=False, coast_tau_s=0.0, velocity_bias_gain=0.0,
                    gamma_smooth_s=0.0, dmp_lag_estimate=False, adaptive_fix_gain=False, defer_fix_work=False)
        base.update(kw)
        return cls(**base)

    def to_dict(self) -> dict:
        """The fields as a plain dict (for JSON metadata)."""
        return asdict(self)


class Fusion:
    """All styluses' trackers behind one ``ingest``.

    Parameters
    ----------
    config : FusionConfig
        Passed whole to every tracker.
    cells : CellSet
        ``orientation`` and ``position`` runtime cells (shared by all styluses;
        they are stateless, the trackers keep the windows).
    gamma_fn : callable, optional
        ``gamma_steps(kind, y_prev, n, N, rng)``; default
        :func:`fusiond.core.cells.gamma_steps`.
    clock_config : ClockConfig, optional
        For every clock aligner; default ``ClockConfig()``.
    """

    def __init__(self, config: FusionConfig, cells, gamma_fn=None, clock_config: ClockConfig | None = None) -> None:
        if gamma_fn is None:
            from fusiond.core.cells import gamma_steps as gamma_fn  # numpy only; no ORT session is made
        self.config = config
        self.cells = cells
        self._gamma_fn = gamma_fn
        self.clock_config = clock_config or ClockConfig()  # recorded by the daemon (replay uses the same)
        self._trackers: dict[int, Tracker] = {}
        self.events: list[dict] = []  # reported by the trackers, oldest first; see take_events

    def tracker(self, dev: int) -> Tracker:
        """The tracker of ``dev``, created on first use."""
        tr = self._trackers.get(dev)
        if tr is None:
            tr = Tracker(dev, self.config, self.cells, self._gamma_fn, self.clock_config)
            tr.events = self.events  # one list for all styluses: the shell checks it in O(1)
            self._trackers[dev] = tr
        return tr

    @property
    def devs(self) -> list[int]:
        """Styluses seen so far, ascending."""
        return sorted(self._trackers)

    def imu_periods(self) -> dict[int, float | None]:
        """Per stylus seen so far: its IMU sample period as measured from the stream, us (None until measured)."""
        return {dev: self._trackers[dev].imu_period_us for dev in sorted(self._trackers)}

    def ingest(self, msg: Imu | Dmp | Pos, arrival_us: int) -> list[PoseEstimate]:
        """Process one sensor message.

        Parameters
        ----------
        msg : Imu, Dmp or Pos
            A decoded sensor datagram.
        arrival_us : int
            Its arrival on the daemon clock (UNIX epoch), us.

        Returns
        -------
        list of PoseEstimate
            The poses this datagram produces (one per IMU tick it completes;
            none for fixes, duplicates, drops and ticks while initializing).
        """
        tm = type(msg)
        if tm is not Imu and tm is not Pos and tm is not Dmp:
            raise TypeError(f"Fusion.ingest takes Imu, Dmp or Pos messages, not {tm.__name__}")
        tr = self._trackers.get(msg.dev)
        if tr is None:
            tr = self.tracker(msg.dev)
        out: list[PoseEstimate] = []
        if tm is Imu:
            if tr.begin(msg, arrival_us, out) == TICK:
                out.extend(run_ticks([tr]))
        elif tm is Pos:
            tr.on_pos(msg, arrival_us)
        else:
            tr.on_dmp(msg, arrival_us)
        return out

    def settle(self) -> None:
        """Run the deferred fix work (``defer_fix_work``) that is due; call after publishing.

        The daemon calls this after sending the poses of each datagram (or
        batch), and replay after each ingest, so both do every piece of work at
        the same point of the datagram sequence (work not done here is done at
        the start of the stylus's next IMU datagram).  Produces no poses.
        """
        for tr in self._trackers.values():
            if tr.work:
                tr.settle()

    def ingest_many(self, items) -> list[PoseEstimate]:
        """Process several messages, batching the cell calls across styluses.

        Parameters
        ----------
        items : iterable of (msg, arrival_us)
            Sensor messages with their arrival times, in arrival order.

        Returns
        -------
        list of PoseEstimate
            The same poses as calling :meth:`ingest` on each item in order;
            in order per stylus, grouped by round across styluses.
        """
        queues: dict[int, list] = {}
        after_imu = False  # a message follows an IMU datagram of its stylus: the rounds below
        for item in items:
            msg = item[0]
            tm = type(msg)
            if tm is not Imu and tm is not Pos and tm is not Dmp:
                raise TypeError(f"Fusion.ingest_many takes Imu, Dmp or Pos messages, not {tm.__name__}")
            q = queues.get(msg.dev)
            if q is None:
                queues[msg.dev] = [item]
            else:
                after_imu = after_imu or type(q[-1][0]) is Imu
                q.append(item)
        out: list[PoseEstimate] = []
        if not after_imu:  # each stylus's IMU datagram, if any, is its last (the usual wakeup): one round, written out
            trackers = self._trackers
            ticking = []
            for q in queues.values():
                tr = trackers.get(q[0][0].dev) or self.tracker(q[0][0].dev)
                for msg, arrival in q:
                    tm = type(msg)
                    if tm is Imu:
                        if tr.begin(msg, arrival, out) == TICK:
                            ticking.append(tr)
                    elif tm is Pos:
                        tr.on_pos(msg, arrival)
                    else:
                        tr.on_dmp(msg, arrival)
            if ticking:
                out.extend(run_ticks(ticking))
            return out
        pos = dict.fromkeys(queues, 0)
        active = list(queues)
        while active:
            ticking: list[Tracker] = []
            for dev in active:
                q = queues[dev]
                i = pos[dev]
                tr = self.tracker(dev)
                while i < len(q):
                    msg, arrival = q[i]
                    i += 1
                    tm = type(msg)
                    if tm is Imu:
                        if tr.begin(msg, arrival, out) == TICK:
                            ticking.append(tr)
                            break
                    elif tm is Pos:
                        tr.on_pos(msg, arrival)
                    else:
                        tr.on_dmp(msg, arrival)
                pos[dev] = i
            if ticking:
                out.extend(run_ticks(ticking))
            active = [d for d in active if pos[d] < len(queues[d])]
        return out

    def warm_up(self, seconds: float = 0.5) -> int:
        """Run a synthetic still stylus through a throwaway core of this configuration; its poses.

        The first datagram of a stylus otherwise pays the engine's imports (the estimator, the
        timeline, the compiled kernel: ~15 ms on the lab VM), its first cell runs and its buffers'
        first allocations, in the tick path of whatever stream is then arriving (4 styluses
        starting together under load: one 20-25 ms wake and poses 60 ms old while the backlog
        drained).  The daemon calls this once after start-up, before any sensor datagram is
        read.  ``self`` is not touched (its trackers, events and clocks stay as they were): the
        synthetic stylus (nominal IMU rate, DMP at half of it, stereo fixes at a tenth, a still
        stylus 100 mm above the origin) lives in a new :class:`Fusion`, so replay and the poses
        of the live run are unchanged.
        """
        twin = Fusion(self.config, self.cells, self._gamma_fn, self.clock_config)
        period = int(round(1e6 / float(self.config.nominal_imu_rate_hz)))  # us
        t0 = 1 << 40  # us, any instant: the twin's clocks align to it
        poses = 0
        for k in range(max(1, int(seconds * 1e6 / period))):
            ts = t0 + k * period
            if k % 10 == 0:
                twin.ingest(Pos(0, k // 10, ts, (0.0, 0.0, 100.0)), ts + 20_000)
            if k % 2 == 0:
                twin.ingest(Dmp(0, k // 2, ts, (1.0, 0.0, 0.0, 0.0)), ts + 1_000)
            poses += len(twin.ingest(Imu(0, k, ts, (0.0, 0.0, 9.80665), (0.0, 0.0, 0.0)), ts + 500))
            twin.settle()
        return poses

    def take_events(self) -> list[dict]:
        """The events the trackers reported since the last call (controller restarts), oldest first.

        Each is a dict: ``event`` (``"restart"``), ``dev``, ``source`` (``imu``, ``dmp``, ``pos``),
        ``seq`` and ``prev_seq`` (the restarted and the newest sequence numbers),
        ``clock_jump_ms`` (the packet's distance from the old clock's envelope, ms; None before
        data), ``realigned`` (the clock was re-aligned at this packet), ``arrival_us``.  The
        daemon logs them; a driver that never takes them loses nothing (a tracker keeps the
        newest 64; :attr:`events` is non-empty while some wait).
        """
        out = list(self.events)
        self.events.clear()
        return out

    def status(self, now_us: int) -> dict:
        """Health of the core at daemon-clock instant ``now_us`` (us).

        Returns
        -------
        dict
            ``state``: the worst stylus state (``initializing`` when none yet);
            ``ticks``, ``poses``: totals; ``styluses``: ``{str(dev): {...}}``
            with, per stylus, ``state`` (at ``now_us``: a tracked stylus whose data
            stopped reads ``degraded``), ``degraded`` (reasons: ``vision``, ``dmp``: no
            such fix for ``degraded_after_s``; ``imu``: no IMU sample for
            ``imu_timeout_s``), ``ticks``, ``poses``, ``cases`` (the published poses
            by the fix flags they carry: ``imu_only``, ``pos_fix``, ``ori_fix``,
            ``both``), ``last_fix_age_ms`` (``imu``, ``dmp``, ``pos``: now minus the
            newest sample instant, the IMU's as its clock maps it),
            ``clock`` (per source ``offset_us``, ``drift_ppm``, ``ready``,
            ``resets``), ``imu_period_us``, ``packets``, ``drops`` (duplicates,
            out of order, missing, bridged, time fix-ups, nil positions, fixes
            too old / too far ahead), ``rewinds`` (``pos``, ``ori``),
            ``initializations``, ``reinitializations``, ``restarts`` (controller restarts
            detected per source: ``imu``, ``dmp``, ``pos``).
        """
        per = {str(dev): self._trackers[dev].status(now_us) for dev in sorted(self._trackers)}
        states = [s["state"] for s in per.values()]
        if not states:
            state = INITIALIZING
        elif DEGRADED in states:
            state = DEGRADED
        elif INITIALIZING in states:
            state = INITIALIZING
        else:
            state = TRACKING
        return {
            "state": state,
            "ticks": sum(s["ticks"] for s in per.values()),
            "poses": sum(s["poses"] for s in per.values()),
            "styluses": per,
        }
