"""The daemon: a thin asyncio shell around the pure fusion core.

The daemon is one class, :class:`Daemon`, in parts: this module holds its state and the tick path
(ingest datagram -> core -> publish); :mod:`~fusiond.service.publisher` sends the poses and answers
subscriptions; :mod:`~fusiond.service.status` writes the status document; :mod:`~fusiond.service.lifecycle`
starts, reloads and stops it; :mod:`~fusiond.service.engine` loads the core, :mod:`~fusiond.service.recorder`
writes ``--record``, :mod:`~fusiond.service.net` holds the socket helpers.

Staged start (each stage fails with a clear message and an exit status):

0. the status socket's directory must exist (exit 2 otherwise; it is not created: under
   systemd ``RuntimeDirectory=`` provides it);
1. load the ONNX cells and build ``Fusion`` (a missing model: exit 3, with how to train one);
2. open the recorder when ``--record`` is given;
3. bind the ingest and publish UDP sockets (exit 1 when a port is taken);
4. bind the status socket, install the signal handlers, send ``READY=1``.

Then every ingest datagram is handled inside the ingest socket's reader: read the clock once, check
the sender, decode and count (:class:`fusiond.core.driver.Driver`, the path replay runs too), hand
the message to the core and send the poses it returns at once.  What waits in the kernel behind it
(up to ``[ingest] batch_max``) is taken in the same wakeup and run through the core as one batch, its
poses in one-by-one order; past that, stale IMU samples are merged (graceful overload).  Two things
are held back on purpose: the recorder's batch (handed to its thread every housekeeping tick) and
the fix work ``FusionConfig.defer_fix_work`` defers (run by ``Fusion.settle`` right after the poses
are sent).  A stop between two wakeups leaves neither half-done: the core's held work only changes
the next poses, and the recorder is flushed at stop.

Stop (SIGTERM/SIGINT): close the sockets, send ``STOPPING=1``, flush and close the
recorder, remove the status socket; exit 0.  SIGHUP re-reads the config file and
applies what is safe to change live (allowlists, subscriber cap, static
destinations, decode limits, log level, and the model directory: loaded and
checked beside the running models, it takes over once it has a pose of every
stylus); what needs a restart is logged.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import sys
import time
from collections.abc import Callable

from fusiond.core.driver import SENSOR_STREAMS as _STREAM
from fusiond.core.driver import Driver
from fusiond.core.overload import merge_stale
from fusiond.protocol.codec import encode
from fusiond.protocol.limits import LEASE_S
from fusiond.protocol.messages import SENSOR_TYPES
from fusiond.service.access import AllowList, LeaseTable, SenderPolicy
from fusiond.service.config import DaemonConfig
from fusiond.service.cookies import ReturnCheck
from fusiond.service.engine import StartupError, load_engine
from fusiond.service.lifecycle import Lifecycle
from fusiond.service.net import _errname
from fusiond.service.publisher import Publisher
from fusiond.service.recorder import Recorder, _peek
from fusiond.service.rt_guard import RealtimeGuard, current_policy
from fusiond.service.sdnotify import Notifier
from fusiond.service.stats import LatencyWindow, SourceStats, new_reason_counts
from fusiond.service.status import Status

log = logging.getLogger("fusiond")


_time_ns = time.time_ns
_monotonic = time.monotonic


class Daemon(Publisher, Status, Lifecycle):
    """``fusiond run``: sockets, leases, status socket, sd_notify and signals around ``Fusion``.

    Parameters
    ----------
    cfg : DaemonConfig
        The configuration (file + flags).
    reload_config : callable, optional
        ``() -> DaemonConfig``: re-reads the file with the same flags (SIGHUP); None: SIGHUP
        only logs that there is no file to re-read.
    engine_factory : callable, optional
        ``(cfg) -> (fusion, model_info)``; default :func:`load_engine`.  Tests pass fakes.
    env : mapping, optional
        Environment for ``NOTIFY_SOCKET`` / ``WATCHDOG_USEC`` / ``RUNTIME_DIRECTORY``.
    """

    def __init__(self, cfg: DaemonConfig, reload_config: Callable[[], DaemonConfig] | None = None,
                 engine_factory: Callable | None = None, env: dict | None = None) -> None:
        self.cfg = cfg
        self._reload_config = reload_config
        self._engine_factory = engine_factory or load_engine
        self.env = dict(os.environ if env is None else env)
        self.notifier = Notifier(self.env)
        self.status_path = cfg.status_socket_path(self.env)
        self.fusion = None
        self.model: dict = {}
        self.model_loaded_at: str | None = None  # ISO UTC: at start, and when a SIGHUP's model took over
        self._model_fp: str | None = None  # the model directory's sidecars as loaded (_model_fingerprint)
        self._pending = None  # (fusion, model, devs with a pose, cfg): a SIGHUP's model warming up beside the running one
        self.recorder: Recorder | None = None
        self.ingest_sock: socket.socket | None = None
        self._read_ingest = None  # read(n) of the ingest socket (fusiond.service.net.batch_reader), once it is bound
        self.publish_sock: socket.socket | None = None
        self._transports: list[asyncio.BaseTransport] = []
        self._status_server: asyncio.AbstractServer | None = None
        self._stop: asyncio.Event | None = None
        self._housekeeping: asyncio.TimerHandle | None = None
        self._warm_handle: asyncio.TimerHandle | None = None  # the core's warm-up, once after start-up
        self.started_mono = time.monotonic()
        self.rcvbuf_granted: int | None = None
        # counters
        self.rejected = new_reason_counts()
        # decode, classify and count; the batch ingest and its order (fusiond.core.driver: replay's path too)
        self.driver = Driver(None, rejected=self.rejected)
        self._decode = self.driver.admit
        self.send_errors: dict[str, int] = {}
        self.socket_errors: dict[str, int] = {}
        self.sources = {s: SourceStats() for s in SENSOR_TYPES}
        self.latency = LatencyWindow()
        self.ticks = 0
        self.published = 0
        self.datagrams_sent = 0
        self.subs_received = 0
        self.batches = 0  # core calls that took more than one datagram
        self.batched = 0  # datagrams in those calls
        self.coalesced = 0  # wakeups that waited [ingest] coalesce_us for more datagrams
        self._drained = False  # the last wakeup read the ingest socket empty
        self._behind = False  # the last wakeup merged stale samples (graceful overload; merge_stale(behind=))
        self._woke = 0.0  # when (time.monotonic, s)
        self.overload = {"events": 0, "merged_imu": 0, "dropped_dmp": 0, "backlog_max": 0}
        self.rt_guard = RealtimeGuard(*current_policy())  # an overloaded real-time daemon steps down (rt_guard)
        self._core_errors_seen: set[str] = set()
        self._pose_seq: dict[int, int] = {}
        self._last_status_line = 0.0
        self._last_rate_check = 0.0
        self.warnings: dict[str, str] = {}  # key -> message, in the status document and logged once
        self.leases = LeaseTable(cfg.publish.max_subscribers, LEASE_S * 1_000_000)
        self.cookies = ReturnCheck()  # return-address check of sub (fusiond.service.cookies)
        self.view = None  # the Foxglove live view's feed and process (fusiond.service.foxglove_view), with --foxglove
        self._apply_live(cfg)

    # -- live-applicable parts of the config --------------------------------

    def _apply_live(self, cfg: DaemonConfig) -> None:
        allow = cfg.ingest.allow
        self.policy = SenderPolicy(allow.networks("imu"), allow.networks("dmp"), allow.networks("pos"))
        self.clients = AllowList(cfg.publish.clients)
        self.leases.max_subscribers = cfg.publish.max_subscribers
        self.cookies.required = cfg.publish.require_cookie
        self.cookies.exempt_loopback = cfg.publish.cookie_exempt_loopback
        self.batch_max = cfg.ingest.batch_max
        self.drain_max = max(cfg.ingest.drain_max, cfg.ingest.batch_max)
        self.max_age_us = int(round(cfg.ingest.max_imu_age_ms * 1000))
        self.coalesce_s = cfg.ingest.coalesce_us * 1e-6
        self._read_n = self.drain_max if self.batch_max > 1 and self.max_age_us else self.batch_max  # a read's most
        self.limits = self.driver.limits = cfg.limits_config()
        self.static_cfg = cfg.publish.static
        self._static: dict[int | None, tuple] = {}  # resolved once the publish socket exists
        self._static_by_dev: dict[int, tuple] = {}
        logging.getLogger("fusiond").setLevel(cfg.log.level.upper())

    # -- hot path -------------------------------------------------------------

    def _admit(self, data: bytes, addr, now: int):
        """Check, decode and count one ingest datagram; the sensor message or None.

        A rejected datagram is recorded here (with ``--record``); an accepted one is
        recorded by :meth:`_record` once it is known what the core is given for it.
        """
        host = addr[0]
        if not self.policy.may_send_any(host):
            self.rejected["not_allowed"] += 1
            return None
        msg = self._decode(data)  # Driver.admit: decode, classify, count the rejections
        if msg is None:
            rec = self.recorder
            if rec is not None:
                if self.driver.last_rejection == "wrong_port":
                    rec.add(("imu", data, now, now))
                else:
                    topic, ts = _peek(data)
                    rec.add((topic, data, now, now if ts is None else ts))
            return None
        stream = _STREAM[type(msg)]
        if not self.policy.may_send(stream, host):
            self.rejected["not_allowed"] += 1
            return None
        self.sources[stream].add(now)
        if stream != "imu" and self.view is not None:
            self.view.fix(stream, msg, data, now)  # the live view keeps it (a store)
        return msg

    def _record(self, items: list, raw: dict) -> None:
        """Record what the core is given: each datagram as received, a merged IMU sample as encoded."""
        rec = self.recorder
        for msg, t in items:
            e = raw.get(id(msg))
            data = e[1] if e is not None and e[0] is msg else None
            rec.add((_STREAM[type(msg)], encode(msg) if data is None else data, t, msg.ts))

    def _on_ingest_readable(self) -> None:
        """The ingest socket is readable: take what waits (at most ``drain_max`` when shedding, else ``batch_max``) through the core."""
        c = self.coalesce_s
        if c:
            # dense traffic ([ingest] coalesce_us): the last wakeup emptied the socket moments ago, so
            # wait for what the other styluses are about to send and take it in this wakeup
            t = _monotonic()
            if self._drained and t - self._woke < 2.0 * c:
                time.sleep(c)
                self.coalesced += 1
            self._woke = t
        try:
            # [(data, addr, kernel receive time or None)], one recvmmsg: at most batch_max, or when shedding
            # (max_imu_age_ms) all that waits up to drain_max (the batch_max first and then, if they fill
            # the batch, the rest: the same datagrams as two reads, for one system call)
            got = self._read_ingest(self._read_n)
        except OSError as exc:  # ICMP errors and the like: count, never stop
            self.socket_errors[_errname(exc)] = self.socket_errors.get(_errname(exc), 0) + 1
            return
        if got:
            self._on_sensor_datagrams(got)

    def _on_sensor_datagrams(self, got: list) -> None:
        """The datagrams of one wakeup, ``(data, addr, received)`` each (``received``: when it reached the host, us).

        The core gets each datagram's arrival as the kernel's receive time (SO_TIMESTAMPNS), the
        time it is read only where the kernel gives none.  The two differ by the time a datagram
        waited in the socket: tens of microseconds when the loop keeps up, up to the whole backlog
        when it does not; the clock alignment (a lower hull of arrival - stamp) must not see that
        wait, or a backlog that grows reads as clock drift (under overload the alignment ran to its
        2000 ppm bound and reset every few seconds).  The receive time also decides whether a stylus
        is behind (graceful overload).

        Datagrams that waited together (the loop fell behind, or several styluses ticked together)
        run through the core as one batch (Fusion.ingest_many: one cell call per stage for all
        styluses).  When the batch is full (``batch_max`` datagrams or more waited), everything
        waiting was taken (at most ``drain_max``) and stale IMU samples are merged
        (fusiond.core.overload) instead of queued.
        """
        n_max = self.batch_max
        if n_max > 1:
            self._drained = len(got) < self._read_n  # the read found the socket empty
        rec = self.recorder
        raw = {}
        items = []
        first = False  # the first datagram was admitted
        t0 = None  # the first datagram's arrival, us
        for k, (data, addr, t) in enumerate(got):
            if t is None:
                t = _time_ns() // 1000  # the daemon clock, us
            if t0 is None:
                t0 = t
            m = self._admit(data, addr, t)
            if m is not None:
                if rec is not None:
                    raw[id(m)] = (m, data)  # the message kept alive with it: a merged sample made later cannot reuse its id
                items.append((m, t))
                first = first or k == 0
        # a batch when a datagram after the first was admitted (one-by-one otherwise)
        batch = items if len(items) > first else None
        msg = now = None  # the one message (and its arrival) when not a batch
        if n_max > 1:
            if batch is not None and len(got) >= n_max and self.max_age_us:
                n_in = len(batch)
                batch, merged, dropped = merge_stale(batch, self.max_age_us, _time_ns() // 1000, behind=self._behind)
                self._behind = merged > 0  # still behind next time while samples pile up (merge_stale)
                self.overload["backlog_max"] = max(self.overload["backlog_max"], n_in)
                if merged or dropped:
                    self._overloaded(merged, dropped)
            else:
                self._behind = False
            if batch is not None and len(batch) == 1:
                items, batch = batch, None  # merged into one
            if batch is not None:
                self.batches += 1
                self.batched += len(batch)
        if batch is None:
            if not items:
                return
            msg, now = items[0]
            if rec is not None:
                self._record([(msg, now)], raw)
            poses = self._ingest_one(msg, now)
        else:
            if rec is not None:
                self._record(batch, raw)
            try:
                # one cell call per stage for all styluses, the poses in the order one-by-one calls give
                # (the order replay reproduces): Driver.ingest
                poses = self.driver.ingest(batch)
            except Exception:
                # A core bug on one datagram must not cost the others: run the batch again
                # one by one.  Datagrams the failed call had already taken come back as
                # duplicates (the core drops them by seq), so only their poses are lost.
                poses = []
                for m, t in batch:
                    poses += self._ingest_one(m, t)
        if poses:
            self.publish(poses)
        try:
            self.fusion.settle()  # deferred fix work (FusionConfig.defer_fix_work): after the poses are out
        except Exception as exc:
            self._core_failed(exc, None)
        if getattr(self.fusion, "events", None):
            self._log_core_events()
        if self._pending is not None:
            self._feed_pending([(msg, now)] if batch is None else batch)
        self.notifier.watchdog(t0 if now is None else now)

    def _log_core_events(self) -> None:
        """Log what the core reported (controller restarts), one line each."""
        for ev in self.fusion.take_events():
            if ev.get("event") == "restart":
                src = ev.get("source")
                what = {"imu": "inertial controller (imu stream)", "dmp": "inertial controller (dmp stream)",
                        "pos": "visual controller (pos stream)"}.get(src, str(src))
                jump = ev.get("clock_jump_ms")
                clock = (f"its clock jumped {jump / 1000:+.1f} s and was re-aligned at once" if ev.get("realigned")
                         else "its clock did not jump")
                then = {"imu": "the stylus re-initialises (initializing until a DMP and a stereo fix are in)",
                        "dmp": "its orientations are placed on the new clock at once"}.get(
                            src, "its fixes are placed on the new clock at once; the track continues")
                log.warning("stylus %s: %s restarted (seq %s after %s): %s; %s", ev.get("dev"), what, ev.get("seq"),
                            ev.get("prev_seq"), clock, then)
            else:
                log.info("stylus %s: core event %s", ev.get("dev"), ev)

    def _overloaded(self, merged: int, dropped_dmp: int) -> None:
        """Count one wakeup that merged ``merged`` stale IMU samples and left out ``dropped_dmp`` DMP ones; warn once."""
        ov = self.overload
        ov["events"] += 1
        ov["merged_imu"] += merged
        ov["dropped_dmp"] += dropped_dmp
        if "overload" not in self.warnings:
            msg = (f"overloaded: the core fell behind the sensors; a stylus's IMU samples that waited more "
                   f"than {self.max_age_us / 1000:g} ms in the socket were merged into one tick (poses flagged ov; "
                   f"counts under overload)")
            self.warnings["overload"] = msg
            log.warning("%s", msg)

    def _ingest_one(self, msg, now: int) -> list:
        try:
            return self.fusion.ingest(msg, now)
        except Exception as exc:  # a core bug must not stop the daemon or the other styluses
            self._core_failed(exc, msg)
            return []

    def _core_failed(self, exc: Exception, msg) -> None:
        self.rejected["core_error"] += 1
        kind = type(exc).__name__
        if kind not in self._core_errors_seen:
            self._core_errors_seen.add(kind)
            what = "deferred fix work" if msg is None else f"a {type(msg).__name__.lower()} datagram (dev {msg.dev})"
            log.exception("fusion core raised %s on %s; counting further ones under rejected.core_error",
                          kind, what)

def new_event_loop_factory():
    """uvloop's loop factory, or None (the default loop) with one log line when uvloop is missing."""
    try:
        import uvloop
    except ImportError:
        log.info("uvloop is not installed: using the default asyncio event loop")
        return None
    return uvloop.new_event_loop


def run_daemon(cfg: DaemonConfig, reload_config=None, engine_factory=None) -> int:
    """Run :class:`Daemon` on uvloop (or asyncio) until SIGTERM/SIGINT; returns the exit status."""
    factory = new_event_loop_factory()
    daemon = Daemon(cfg, reload_config, engine_factory)
    try:
        with asyncio.Runner(loop_factory=factory) as runner:
            return runner.run(daemon.run())
    except StartupError as exc:
        print(f"fusiond run: {exc}", file=sys.stderr)
        return exc.code
