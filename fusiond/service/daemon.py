"""The daemon: a thin asyncio shell around the pure fusion core.

Staged start (each stage fails with a clear message and an exit status):

0. the status socket's directory must exist (exit 2 otherwise; it is not created: under
   systemd ``RuntimeDirectory=`` provides it);
1. load the ONNX cells and build ``Fusion`` (a missing model: exit 3, with how to train one);
2. open the recorder when ``--record`` is given;
3. bind the ingest and publish UDP sockets (exit 1 when a port is taken);
4. bind the status socket, install the signal handlers, send ``READY=1``.

Then every ingest datagram is handled to the end inside the ingest socket's reader:
read the clock once, check the sender, decode, count, hand the message to
``Fusion.ingest`` and send the poses it returns at once.  Nothing is queued between
arrival and publication, so a stop between two datagrams leaves nothing half-done.

Stop (SIGTERM/SIGINT): close the sockets, send ``STOPPING=1``, flush and close the
recorder, remove the status socket; exit 0.  SIGHUP re-reads the config file and
applies what is safe to change live (allowlists, subscriber cap, static
destinations, decode limits, log level, and the model directory: loaded and
checked beside the running models, it takes over once it has a pose of every
stylus); what needs a restart is logged.
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import os
import signal
import socket
import stat
import sys
import time
from collections.abc import Callable

import fusiond
from fusiond.core.driver import SENSOR_STREAMS as _STREAM
from fusiond.core.driver import Driver
from fusiond.core.overload import merge_stale
from fusiond.core.poses import pose_datagram
from fusiond.protocol import LEASE_S, SENSOR_TYPES, Ack, ProtocolError, Sub, Unsub, decode, encode
from fusiond.service.access import AllowList, LeaseTable, SenderPolicy
from fusiond.service.cookies import ReturnCheck
from fusiond.service.config import ConfigError, DaemonConfig, parse_hostport
from fusiond.service.engine import (  # noqa: F401  (re-exported: the daemon's engine API, as before the split)
    EXIT_CONFIG,
    EXIT_FAILURE,
    EXIT_NO_MODEL,
    EXIT_OK,
    StartupError,
    _model_fingerprint,
    _utc_now,
    filter_model_info,
    load_engine,
    model_info,
)
from fusiond.service.net import _ANC_BYTES, _RECV_BYTES, _Reader, _bind_udp, _errname, _is_loopback_host, _kernel_us
from fusiond.service.recorder import Recorder, _peek
from fusiond.service.sdnotify import Notifier
from fusiond.service.stats import LatencyWindow, SourceStats, new_reason_counts

log = logging.getLogger("fusiond")

HOUSEKEEPING_S = 0.1  # lease expiry, recorder hand-off, idle watchdog
STATUS_LINE_S = 5.0  # sd_notify STATUS= refresh
STATUS_CLIENT_TIMEOUT_S = 1.0

_time_ns = time.time_ns


class _PublishProtocol(asyncio.DatagramProtocol):
    def __init__(self, daemon: "Daemon") -> None:
        self.datagram_received = daemon._on_client_datagram  # type: ignore[method-assign]
        self._daemon = daemon

    def error_received(self, exc: Exception) -> None:  # ECONNREFUSED from a vanished client
        self._daemon.bump_send_error(_errname(exc))


# ----------------------------------------------------------------------------
# the daemon


class Daemon:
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
        self.publish_sock: socket.socket | None = None
        self._transports: list[asyncio.BaseTransport] = []
        self._status_server: asyncio.AbstractServer | None = None
        self._stop: asyncio.Event | None = None
        self._housekeeping: asyncio.TimerHandle | None = None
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
        self.overload = {"events": 0, "merged_imu": 0, "dropped_dmp": 0, "backlog_max": 0}
        self._core_errors_seen: set[str] = set()
        self._pose_seq: dict[int, int] = {}
        self._last_status_line = 0.0
        self._last_rate_check = 0.0
        self.warnings: dict[str, str] = {}  # key -> message, in the status document and logged once
        self.leases = LeaseTable(cfg.publish.max_subscribers, LEASE_S * 1_000_000)
        self.cookies = ReturnCheck()  # return-address check of sub (fusiond.service.cookies)
        self.view = None  # the Foxglove live view (fusiond.service.foxglove_view), with --foxglove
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
        self.limits = self.driver.limits = cfg.limits_config()
        self.static_cfg = cfg.publish.static
        self._static: dict[int | None, tuple] = {}  # resolved once the publish socket exists
        self._static_by_dev: dict[int, tuple] = {}
        logging.getLogger("fusiond").setLevel(cfg.log.level.upper())

    def _resolve_static(self) -> None:
        """Resolve the static destinations for the publish socket's address family."""
        fam = self.publish_sock.family
        resolved: dict[int | None, list] = {}
        for i, dest in enumerate(self.static_cfg):
            host, port = parse_hostport(dest.address)
            flags = socket.AI_V4MAPPED if fam == socket.AF_INET6 else 0
            try:
                info = socket.getaddrinfo(host, port, family=fam, type=socket.SOCK_DGRAM, flags=flags)
            except socket.gaierror as exc:
                raise ConfigError(self.cfg.source, f"publish.static[{i}]",
                                  f"cannot resolve {dest.address!r} for the publish socket: {exc.strerror}") from None
            resolved.setdefault(dest.dev, []).append(info[0][4])
        self._static = {k: tuple(v) for k, v in resolved.items()}
        self._static_by_dev = {}

    def _static_targets(self, dev: int) -> tuple:
        t = self._static_by_dev.get(dev)
        if t is None:
            t = self._static.get(None, ()) + self._static.get(dev, ())
            self._static_by_dev[dev] = t
        return t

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
        return msg

    def _record(self, items: list, raw: dict) -> None:
        """Record what the core is given: each datagram as received, a merged IMU sample as encoded."""
        rec = self.recorder
        for msg, t in items:
            data = raw.get(id(msg))
            rec.add((_STREAM[type(msg)], encode(msg) if data is None else data, t, msg.ts))

    def _on_ingest_readable(self) -> None:
        """The ingest socket is readable: take one datagram (and what waits behind it) through the core."""
        try:
            data, anc, _flags, addr = self.ingest_sock.recvmsg(_RECV_BYTES, _ANC_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # ICMP errors and the like: count, never stop
            self.socket_errors[_errname(exc)] = self.socket_errors.get(_errname(exc), 0) + 1
            return
        self._on_sensor_datagram(data, addr, _kernel_us(anc, None))

    def _on_sensor_datagram(self, data: bytes, addr, received: int | None = None) -> None:
        """One ingest datagram (that reached the host at ``received``, us), with those waiting behind it.

        The core gets each datagram's arrival as the time it is read (one clock read per
        datagram: what the clock alignment is tuned on); the kernel's receive time only
        decides whether a stylus is behind (graceful overload).
        """
        now = _time_ns() // 1000  # arrival on the daemon clock, us: read once per datagram
        msg = self._admit(data, addr, now)
        rec = self.recorder
        raw = {}
        if rec is not None and msg is not None:
            raw[id(msg)] = data
        batch = None
        kernel = [now if received is None else received] if msg is not None else []
        if self.batch_max > 1:
            # Datagrams already waiting in the kernel (the loop fell behind, or several
            # styluses ticked together) are taken now and run through the core as one
            # batch (Fusion.ingest_many: one cell call per stage for all styluses).  When
            # the batch fills up, everything still waiting is taken too and stale IMU
            # samples are merged (fusiond.core.overload) instead of queued.
            recvmsg = self.ingest_sock.recvmsg
            limit = self.batch_max - 1
            taken = 0
            while taken < limit:
                try:
                    data, anc, _flags, addr = recvmsg(_RECV_BYTES, _ANC_BYTES)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:
                    self.socket_errors[_errname(exc)] = self.socket_errors.get(_errname(exc), 0) + 1
                    break
                taken += 1
                if taken == limit and self.max_age_us:
                    limit = self.drain_max - 1  # full: drain what waits (bounded), then shed
                t = _time_ns() // 1000
                m = self._admit(data, addr, t)
                if m is not None:
                    if rec is not None:
                        raw[id(m)] = data
                    if batch is None:
                        batch = [] if msg is None else [(msg, now)]
                    batch.append((m, t))
                    kernel.append(_kernel_us(anc, t))  # when it reached the host (SO_TIMESTAMPNS)
            if batch is not None and taken >= self.batch_max - 1 and self.max_age_us:
                n_in = len(batch)
                batch, merged, dropped = merge_stale(batch, self.max_age_us, _time_ns() // 1000, kernel)
                self.overload["backlog_max"] = max(self.overload["backlog_max"], n_in)
                if merged or dropped:
                    self._overloaded(merged, dropped)
            if batch is not None and len(batch) == 1:
                (msg, now), batch = batch[0], None
            if batch is not None:
                self.batches += 1
                self.batched += len(batch)
        if batch is None:
            if msg is None:
                return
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
        self.notifier.watchdog(now)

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

    def publish(self, poses) -> None:
        """Send each ``PoseEstimate`` to its stylus's subscribers and static destinations."""
        sock = self.publish_sock
        leases = self.leases
        leases.expire(_time_ns() // 1000)  # O(1) until the earliest lease is due
        rec = self.recorder
        seqs = self._pose_seq
        for pe in poses:
            dev = pe.dev
            seq = seqs.get(dev, 0)
            seqs[dev] = (seq + 1) & 0xFFFFFFFF  # seq wraps at 2^32
            self.ticks += 1
            targets = leases.targets(dev)
            static = self._static_targets(dev)
            if not targets and not static and rec is None:
                self.latency.add(_time_ns() // 1000 - pe.arrival_us)
                continue
            sent_us = _time_ns() // 1000
            data = pose_datagram(pe, seq, sent_us - pe.arrival_us)  # lat = send time - arrival, us
            ok = 0
            for addr in targets:
                ok += self._sendto(sock, data, addr)
            for addr in static:
                ok += self._sendto(sock, data, addr)
            if ok:
                self.published += 1
                self.datagrams_sent += ok
            if rec is not None:
                rec.add(("pose", data, sent_us, pe.ts_us))
            self.latency.add(_time_ns() // 1000 - pe.arrival_us)  # tick latency: arrival -> sent, us

    def _sendto(self, sock: socket.socket, data: bytes, addr) -> int:
        try:
            sock.sendto(data, addr)
            return 1
        except ConnectionRefusedError:
            # Linux reports an earlier datagram's ICMP error on the next call; that error
            # is now consumed, so this datagram is sent again once.
            self.bump_send_error("refused")
            try:
                sock.sendto(data, addr)
                return 1
            except OSError as exc:
                self.bump_send_error(_errname(exc))
        except OSError as exc:  # ENOBUFS, EAGAIN, EHOSTUNREACH, ...: drop, count, go on
            self.bump_send_error(_errname(exc))
        return 0

    def bump_send_error(self, reason: str) -> None:
        """Count one send error under ``reason``."""
        self.send_errors[reason] = self.send_errors.get(reason, 0) + 1

    def _on_client_datagram(self, data: bytes, addr) -> None:
        now = _time_ns() // 1000
        if not self.clients.allows(addr[0]):
            self.rejected["not_allowed"] += 1
            return
        try:
            msg = decode(data, self.limits)
        except ProtocolError as exc:
            self.rejected[exc.reason] += 1
            return
        tm = type(msg)
        if tm is Sub:
            self.subs_received += 1
            cookies = self.cookies
            if not cookies.admit(addr, msg.ck, now):
                # return address not proven: a cookie, never more bytes than received (no amplification)
                ack = encode(Ack(0, msg.dev, msg.seq, ck=cookies.cookie(addr, now)))
                if len(ack) <= len(data):
                    self._sendto(self.publish_sock, ack, addr)
                elif cookies.too_short():  # first time: say why an old client hears nothing
                    log.warning("a sub from %s:%s without the return-address cookie is too short to answer (a client "
                                "older than the check?): it gets no poses; update it, or set [publish] "
                                "require_cookie = false (docs/DEPLOY.md)", addr[0], addr[1])
                return
            refused = self.leases.subscribe(addr, msg.dev, now)
            if refused:
                self.rejected[refused] += 1
                return
            ck = None if msg.ck is None else cookies.cookie(addr, now)  # a client that echoes gets a fresh one
            self._sendto(self.publish_sock, encode(Ack(LEASE_S, msg.dev, msg.seq, ck=ck)), addr)
        elif tm is Unsub:
            self.leases.unsubscribe(addr, msg.dev)
        else:
            self.rejected["wrong_port"] += 1

    # -- status ---------------------------------------------------------------

    def status_document(self, now_us: int | None = None) -> dict:
        """The JSON status document (keys of the protocol's status document, and more)."""
        now = _time_ns() // 1000 if now_us is None else now_us
        core: dict = {}
        if self.fusion is not None:
            try:
                core = self.fusion.status(now)
            except Exception as exc:  # status must answer even when the core misbehaves
                core = {"error": f"{type(exc).__name__}: {exc}"}
        styluses = core.get("styluses", {}) if isinstance(core, dict) else {}
        return {
            "state": overall_state(styluses, self.sources["imu"], now),
            "state_reason": state_reason(styluses, self.sources, now),
            "uptime_s": round(time.monotonic() - self.started_mono, 3),
            "ticks": self.ticks,
            "published": self.published,
            "subscribers": len(self.leases),
            "sources": {s: st.to_dict(now) for s, st in self.sources.items()},
            "rejected": dict(self.rejected),
            "tick_latency_us": self.latency.summary(),
            "model": self.model,
            "model_loaded_at": self.model_loaded_at,
            "warnings": list(self.warnings.values()),
            "styluses": _jsonable(styluses),
            "core": _jsonable({k: v for k, v in core.items() if k != "styluses"}),
            "datagrams_sent": self.datagrams_sent,
            "batches": {"count": self.batches, "datagrams": self.batched},
            "overload": {**self.overload, "max_imu_age_ms": self.max_age_us / 1000,
                         "reason": ("the core fell behind the sensors: stale IMU samples were merged"
                                    if self.overload["events"] else None)},
            "send_errors": dict(self.send_errors),
            "socket_errors": dict(self.socket_errors),
            "static_destinations": len(self.static_cfg),
            "cookies": self.cookies.status(),
            "foxglove": None if self.view is None else self.view.url,
            "leases": [{"addr": f"{lease.addr[0]}:{lease.addr[1]}", "dev": lease.dev,
                        "expires_in_s": round((lease.expires_us - now) / 1e6, 2)} for lease in self.leases.leases()],
            "ingest": _sockname(self.ingest_sock) or self.cfg.ingest.listen,
            "publish": _sockname(self.publish_sock) or self.cfg.publish.listen,
            "rcvbuf_bytes": self.rcvbuf_granted,
            "record": None if self.recorder is None else {"path": self.recorder.path,
                                                          "written": self.recorder.written,
                                                          "errors": self.recorder.errors},
            "version": fusiond.__version__,
            "pid": os.getpid(),
            "now_us": now,
        }

    async def _status_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            writer.write(json.dumps(self.status_document(), separators=(",", ":")).encode() + b"\n")
            await writer.drain()
            if writer.can_write_eof():
                writer.write_eof()
            # read the optional "status\n" (or the client's close) so nothing is left unread
            await asyncio.wait_for(reader.read(256), STATUS_CLIENT_TIMEOUT_S)
        except (asyncio.TimeoutError, ConnectionError, OSError):
            pass
        except asyncio.CancelledError:
            pass  # the daemon is stopping while a client holds its connection: it has its answer
        finally:
            writer.close()

    # -- start / stop ---------------------------------------------------------

    def _check_status_dir(self) -> None:
        parent = os.path.dirname(self.status_path) or "."
        # The directory is not created here: under systemd, RuntimeDirectory= creates it (and removes it
        # at stop); outside systemd a missing directory is usually a typo, and one created here would be
        # left behind.
        if not os.path.isdir(parent):
            why = "is not a directory" if os.path.exists(parent) else "does not exist"
            raise StartupError(EXIT_CONFIG, f"the status socket's directory {parent} {why}: create it, or pass "
                                             "--status-socket PATH in an existing directory (under systemd, "
                                             "RuntimeDirectory=fusiond provides /run/fusiond)")

    def _prepare_status_path(self) -> None:
        path = self.status_path
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise StartupError(EXIT_FAILURE, f"{path} exists and is not a socket; remove it or pass --status-socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(0.2)
        try:
            probe.connect(path)
        except OSError:
            os.unlink(path)  # stale socket of a daemon that did not clean up
        else:
            raise StartupError(EXIT_FAILURE, f"another fusiond answers on {path}; stop it or pass --status-socket")
        finally:
            probe.close()

    async def start(self) -> None:
        """Run the start-up stages; raises :class:`StartupError` on failure."""
        loop = asyncio.get_running_loop()
        cfg = self.cfg
        self._check_status_dir()  # before the slow stages: a typo in the path fails at once
        # stage 1: model (ONNX sessions loaded before any socket is bound)
        t0 = time.monotonic()
        self.fusion, self.model = self._engine_factory(cfg)
        self.driver.fusion = self.fusion
        self.model_loaded_at = _utc_now()
        self._model_fp = _model_fingerprint(cfg)
        log.info("model %s (sha256 %s) loaded in %.0f ms", self.model.get("name"),
                 str(self.model.get("sha256"))[:12], (time.monotonic() - t0) * 1e3)
        # stage 2: recorder
        if cfg.record.path:
            try:
                self.recorder = Recorder(cfg.record.path, self._recording_metadata())
            except ImportError as exc:
                raise StartupError(EXIT_FAILURE, f"--record needs fusiond.recording: {exc}") from None
            except OSError as exc:
                raise StartupError(EXIT_FAILURE, f"cannot open {cfg.record.path} for recording: {exc}") from None
            log.info("recording to %s", cfg.record.path)
        # stage 3: UDP sockets
        for name, listen in (("ingest", cfg.ingest.listen), ("publish", cfg.publish.listen)):
            try:
                sock, granted = _bind_udp(listen, cfg.ingest.rcvbuf_bytes if name == "ingest" else None)
            except OSError as exc:
                raise StartupError(EXIT_FAILURE, f"cannot bind the {name} socket to {listen}: {exc.strerror or exc}")
            if name == "ingest":
                self.ingest_sock, self.rcvbuf_granted = sock, granted
                # Linux reports twice the usable size (bookkeeping overhead); capped by net.core.rmem_max
                log.info("ingest on %s (udp), SO_RCVBUF asked %d, kernel granted %s%s", _sockname(sock),
                         cfg.ingest.rcvbuf_bytes, granted,
                         "" if granted is None or granted >= cfg.ingest.rcvbuf_bytes
                         else " (raise net.core.rmem_max to get more)")
                # read with recvmsg, for the kernel's receive time of every datagram (SO_TIMESTAMPNS)
                loop.add_reader(sock.fileno(), self._on_ingest_readable)
                self._transports.append(_Reader(loop, sock))
                continue
            self.publish_sock = sock
            log.info("publishing from %s (udp)", _sockname(sock))
            transport, _ = await loop.create_datagram_endpoint(lambda p=_PublishProtocol(self): p, sock=sock)
            self._transports.append(transport)
        try:
            self._resolve_static()
        except ConfigError as exc:
            raise StartupError(EXIT_CONFIG, str(exc)) from None
        self._warn_open_ingest()
        if cfg.foxglove.listen:  # the live view: hooks around publish/_admit, its own timer (off the tick path)
            try:
                from fusiond.service.foxglove_view import start_view

                self.view = start_view(self, loop)
            except ImportError as exc:
                raise StartupError(EXIT_FAILURE, f"--foxglove needs the Foxglove SDK ({exc}): "
                                                 "pip install -e '.[foxglove]'") from None
            except Exception as exc:
                raise StartupError(EXIT_FAILURE, f"cannot serve the live view on {cfg.foxglove.listen}: {exc}") from None
        # stage 4: status socket, signals, ready
        self._prepare_status_path()
        try:
            self._status_server = await asyncio.start_unix_server(self._status_client, path=self.status_path)
            os.chmod(self.status_path, 0o666)  # read-only health: any local user may ask
        except OSError as exc:
            raise StartupError(EXIT_FAILURE, f"cannot bind the status socket {self.status_path}: "
                                             f"{exc.strerror or exc}") from None
        self._stop = asyncio.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self.request_stop, sig)
        loop.add_signal_handler(signal.SIGHUP, self.reload)
        self._housekeeping = loop.call_later(HOUSEKEEPING_S, self._housekeep)
        # Everything built so far (modules, ONNX sessions, buffers) lives as long as the daemon:
        # move it out of the collector's reach, so a full collection scans only what the tick
        # path allocates instead of ~10^5 start-up objects (a multi-ms pause in the tick path).
        gc.collect()
        gc.freeze()
        self.notifier.ready(self._status_line())
        log.info("ready: status on %s, watchdog %s", self.status_path,
                 f"every {self.notifier.ping_every_us / 1e6:g} s" if self.notifier.ping_every_us else "off")

    def _recording_metadata(self) -> dict[str, str]:
        """What a replay needs to reproduce this run: model, fusion config, decode limits."""
        import dataclasses

        def as_json(obj) -> str:
            try:
                return json.dumps(_jsonable(dataclasses.asdict(obj)))
            except (TypeError, ValueError):
                return "{}"

        fusion_cfg = getattr(self.fusion, "config", None)
        if fusion_cfg is None or not dataclasses.is_dataclass(fusion_cfg):
            try:
                fusion_cfg = self.cfg.fusion_config()
            except Exception:
                fusion_cfg = None
        return {
            "source": "fusiond run",
            "fusiond_version": fusiond.__version__,
            "model": str(self.model.get("name")),
            "model_sha256": str(self.model.get("sha256")),
            "model_dir": self.cfg.model_dir(),
            "fusion_config": as_json(fusion_cfg) if fusion_cfg is not None else "{}",
            "limits": as_json(self.limits),
            "ingest": self.cfg.ingest.listen,
        }

    def _warn_open_ingest(self) -> None:
        cfg = self.cfg
        host, _ = parse_hostport(cfg.ingest.listen)
        if not _is_loopback_host(host) and not cfg.ingest.allow.configured:
            log.warning("ingest listens on %s but [ingest.allow] is not set: sensor data is accepted from "
                        "loopback only; list the controllers' addresses in the config (see docs/DEPLOY.md)",
                        cfg.ingest.listen)

    def _housekeep(self) -> None:
        now = _time_ns() // 1000
        self.leases.expire(now)
        if self.recorder is not None:
            self.recorder.handoff()
        self.notifier.watchdog(now)  # proves the loop runs when no sensor data arrives
        mono = time.monotonic()
        if mono - self._last_rate_check >= 1.0:
            self._last_rate_check = mono
            self._check_imu_rates()
        if self.notifier.enabled and mono - self._last_status_line >= STATUS_LINE_S:
            self._last_status_line = mono
            self.notifier.status(self._status_line())
        if self._stop is not None and not self._stop.is_set():
            self._housekeeping = asyncio.get_running_loop().call_later(HOUSEKEEPING_S, self._housekeep)

    def _check_imu_rates(self) -> None:
        """Warn (once per stylus, and in the status document) when a stylus's IMU rate is not its cells'.

        Only an engine that runs cells cares: the cascade (its two cells), or the filter with
        its residual cells; the filter alone integrates whatever period the stream has.
        """
        fusion = self.fusion
        devs = getattr(fusion, "devs", None)
        if not devs:
            return
        cfg = getattr(fusion, "config", None)
        rates = {}
        if cfg is None or cfg.estimator == "cascade":
            rates = {role: (self.model.get(role) or {}).get("imu_rate_hz") for role in ("orientation", "position")}
        elif cfg.residual_cells and getattr(fusion.cells, "residual", None):
            rates = {f"residual {c.target}": c.imu_rate_hz for c in fusion.cells.residual}
        if not rates:
            return
        from fusiond.core.cells import imu_rate_mismatch

        for dev, period in fusion.imu_periods().items():
            key = f"imu_rate.{dev}"
            if key in self.warnings:
                continue
            for role, want in rates.items():
                got = imu_rate_mismatch(want, period)
                if got is not None:
                    tool = ("tools/train_residual.py" if role.startswith("residual")
                            else f"tools/train_shipped.py --imu-rate {got:.0f}")
                    msg = (f"stylus {dev} sends IMU samples at {got:.0f} Hz but the {role} model was trained at "
                           f"{want:.0f} Hz: its per-step increments are wrong at this rate. Train models for "
                           f"it ({tool} --out DIR, then --model DIR) or set the controller to {want:.0f} Hz")
                    self.warnings[key] = msg
                    log.warning("%s", msg)
                    break

    def _status_line(self) -> str:
        doc_state = "initializing" if self.ticks == 0 else self.status_document()["state"]
        return (f"{doc_state}; ticks {self.ticks}, published {self.published}, "
                f"subscribers {len(self.leases)}, rejected {sum(self.rejected.values())}")

    def request_stop(self, sig: int | None = None) -> None:
        """Ask the daemon to stop (signal handler)."""
        if self._stop is not None and not self._stop.is_set():
            log.info("%s: stopping", signal.Signals(sig).name if sig else "stop requested")
            self._stop.set()

    def reload(self) -> None:
        """SIGHUP: re-read the config and apply what can change while running."""
        if self._reload_config is None:
            log.warning("SIGHUP: no config file was given; nothing to re-read but the model directory")
            self._reload_model(self.cfg)
            return
        try:
            new = self._reload_config()
        except ConfigError as exc:
            log.error("SIGHUP: config not reloaded, keeping the running one: %s", exc)
            return
        old = self.cfg
        restart = [key for key, a, b in (
            ("ingest.listen", old.ingest.listen, new.ingest.listen),
            ("ingest.rcvbuf_bytes", old.ingest.rcvbuf_bytes, new.ingest.rcvbuf_bytes),
            ("publish.listen", old.publish.listen, new.publish.listen),
            ("status.socket", old.status_socket_path(self.env), new.status_socket_path(self.env)),
            ("record.path", old.record.path, new.record.path),
            ("fusion", old.fusion, new.fusion),
            ("foxglove", old.foxglove, new.foxglove),
        ) if a != b]
        keep_static, keep_static_cfg = self._static, self.static_cfg
        self.cfg = _merge_live(old, new)
        self._apply_live(self.cfg)
        try:
            self._resolve_static()
        except ConfigError as exc:
            log.error("SIGHUP: %s; keeping the previous static destinations", exc)
            self._static, self.static_cfg, self._static_by_dev = keep_static, keep_static_cfg, {}
        dropped = self.leases.retain(lambda a: self.clients.allows(a[0]))
        log.info("SIGHUP: reloaded %s (allowlists, subscriber cap, static destinations, limits, log level)%s",
                 new.source, f"; ended {dropped} lease(s) no longer allowed" if dropped else "")
        if restart:
            log.warning("SIGHUP: not applied, needs a restart: %s", ", ".join(restart))
        self._reload_model(new)

    def _reload_model(self, new: DaemonConfig) -> None:
        """SIGHUP: load ``new``'s model directory beside the running one, checked first (the running models stay
        when it fails); it takes over once it has a pose of every stylus (:meth:`_feed_pending`): no tick is lost.

        The loading (sha256 checks, ONNX sessions: ~0.1 s) runs in a worker thread, so the loop keeps
        ticking on the running models meanwhile; without a running loop (a direct call) it runs inline."""
        import dataclasses

        cfg = dataclasses.replace(self.cfg, model=new.model)  # the running fusion config: [fusion] needs a restart
        fcfg = getattr(self.fusion, "config", None)
        if fcfg is not None and fcfg.estimator == "filter" and not fcfg.residual_cells:
            return  # the filter loads no cells
        fp = _model_fingerprint(cfg)
        if fp == self._model_fp:
            return  # the same directory with the same sidecars: nothing to load (loading costs ticks, below)
        self._model_fp = fp
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            loop = None
        if loop is None:
            self._model_loaded(cfg, *self._load_model(cfg))
            return
        fut = loop.run_in_executor(None, self._load_model, cfg)
        fut.add_done_callback(lambda f: self._model_loaded(cfg, *f.result()))

    def _load_model(self, cfg: DaemonConfig):
        try:
            fusion, model = self._engine_factory(cfg)
        except Exception as exc:  # StartupError (no model, bad sidecar, sha256 mismatch) or anything else
            return None, exc
        return (fusion, model), None

    def _model_loaded(self, cfg: DaemonConfig, loaded, exc) -> None:
        if loaded is None:
            log.error("SIGHUP: model in %s not loaded, keeping %s: %s", cfg.model_dir(), self.model.get("name"), exc)
            self._model_fp = None  # the next SIGHUP tries again
            return
        fusion, model = loaded
        if model.get("sha256") == self.model.get("sha256"):
            return  # the same model (or the filter, which loads none)
        self._pending = (fusion, model, set(), cfg)
        log.info("SIGHUP: model %s (sha256 %s) loaded from %s; it takes over once it has a pose of every stylus",
                 model.get("name"), str(model.get("sha256"))[:12], cfg.model_dir())
        if not getattr(self.fusion, "devs", None):
            self._switch_model()  # no stylus yet: nothing to warm up

    def _feed_pending(self, items) -> None:
        """The datagrams the running core just took, to the model waiting to take over; switch when it is warm."""
        fusion, _, seen, _ = self._pending
        try:
            for m, t in items:
                seen.update(p.dev for p in fusion.ingest(m, t))
            fusion.settle()
        except Exception as exc:
            log.error("SIGHUP: the new model failed on live data, keeping %s: %s: %s", self.model.get("name"),
                      type(exc).__name__, exc)
            self._pending = None
            return
        if set(getattr(self.fusion, "devs", ()) or ()) <= seen:
            self._switch_model()

    def _switch_model(self) -> None:
        fusion, model, _, cfg = self._pending
        self._pending = None
        old = self.model.get("name")
        self.fusion, self.model, self.cfg, self.model_loaded_at = fusion, model, cfg, _utc_now()
        self.driver.fusion = fusion
        log.info("model %s (sha256 %s) now running, replacing %s", model.get("name"),
                 str(model.get("sha256"))[:12], old)

    async def serve(self) -> None:
        """Wait for a stop signal."""
        assert self._stop is not None
        await self._stop.wait()

    async def shutdown(self) -> None:
        """Close the sockets, flush the recorder, remove the status socket, tell systemd."""
        loop = asyncio.get_running_loop()
        self.notifier.stopping("stopping")
        if self._housekeeping is not None:
            self._housekeeping.cancel()
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            try:
                loop.remove_signal_handler(sig)
            except (ValueError, RuntimeError):
                pass
        for t in self._transports:  # no datagram is handled after this: nothing is half-done
            t.close()
        self._transports.clear()
        if self.view is not None:
            self.view.close()
        if self._status_server is not None:
            self._status_server.close()
            try:
                await asyncio.wait_for(self._status_server.wait_closed(), 0.2)
            except asyncio.TimeoutError:
                pass
            try:
                os.unlink(self.status_path)
            except FileNotFoundError:
                pass
        if self.recorder is not None:
            done = await loop.run_in_executor(None, self.recorder.close)
            if done:
                log.info("recording closed: %s (%d records)", self.recorder.path, self.recorder.written)
            else:
                log.error("recording %s was not closed in time; it may be truncated", self.recorder.path)
        self.notifier.close()
        log.info("stopped after %d ticks, %d poses published", self.ticks, self.published)

    async def run(self) -> int:
        """Start, serve until a signal, shut down; returns the exit status."""
        try:
            await self.start()
        except StartupError:
            await self._abort()
            raise
        try:
            await self.serve()
        finally:
            await self.shutdown()
        return EXIT_OK

    async def _abort(self) -> None:
        for t in self._transports:
            t.close()
        for s in (self.ingest_sock, self.publish_sock):
            if s is not None:
                s.close()
        if self.recorder is not None:
            self.recorder.close()
        if self.view is not None:
            self.view.close()


def _merge_live(old: DaemonConfig, new: DaemonConfig) -> DaemonConfig:
    """``old`` with the live-applicable parts of ``new``."""
    import dataclasses

    r = dataclasses.replace
    return r(old,
             ingest=r(old.ingest, allow=new.ingest.allow, batch_max=new.ingest.batch_max),
             publish=r(old.publish, clients=new.publish.clients, max_subscribers=new.publish.max_subscribers,
                       static=new.publish.static, require_cookie=new.publish.require_cookie,
                       cookie_exempt_loopback=new.publish.cookie_exempt_loopback),
             limits=new.limits, log=new.log, source=new.source)


def overall_state(per_dev: dict, imu: SourceStats, now_us: int, stale_us: int = 1_000_000) -> str:
    """One word for the whole daemon from the styluses' states.

    ``degraded`` when a stylus is degraded or the IMU stream stopped (no packet for
    ``stale_us``); ``tracking`` when every stylus tracks; else ``initializing``.
    """
    states = [v.get("state") for v in per_dev.values() if isinstance(v, dict) and "state" in v]
    if not states:
        return "initializing"
    if "degraded" in states or (imu.last_us is not None and now_us - imu.last_us > stale_us):
        return "degraded"
    if all(s == "tracking" for s in states):
        return "tracking"
    return "initializing"


_REASON_WORDS = {"vision": "no stereo fix", "dmp": "no DMP orientation", "imu": "no IMU sample"}
_REASON_AGE = {"vision": "pos", "dmp": "dmp", "imu": "imu"}


def state_reason(per_dev: dict, sources: dict, now_us: int, stale_us: int = 1_000_000) -> str | None:
    """Why :func:`overall_state` reads what it does, in one line (None while every stylus tracks).

    ``no sensor data for N s`` when every stream stopped (a sender that ended or a cable); else the
    styluses that are not tracking and why (from their ``degraded`` reasons and fix ages).
    """
    ages = {k: (now_us - st.last_us) / 1e6 for k, st in sources.items() if st.last_us is not None}
    if not ages:
        return "no sensor data yet"
    imu_age = ages.get("imu")
    if imu_age is not None and imu_age > stale_us / 1e6:
        if all(a > stale_us / 1e6 for a in ages.values()):
            return f"no sensor data for {min(ages.values()):.1f} s: every stream stopped"
        return f"no IMU data for {imu_age:.1f} s"
    parts = []
    for dev, st in sorted(per_dev.items(), key=lambda kv: str(kv[0])):
        if not isinstance(st, dict) or st.get("state") == "tracking":
            continue
        if st.get("state") == "initializing":
            parts.append(f"stylus {dev} initializing (needs IMU samples, a DMP orientation and a stereo fix)")
            continue
        fix_age = st.get("last_fix_age_ms") or {}
        why = []
        for r in st.get("degraded") or ():
            a = fix_age.get(_REASON_AGE.get(r, ""))
            why.append(_REASON_WORDS.get(r, str(r)) + ("" if a is None else f" for {a / 1000:.1f} s"))
        parts.append(f"stylus {dev} degraded: {', '.join(why) or '?'}")
    if not parts:
        return None if per_dev else "no stylus seen yet"
    return "; ".join(parts)


def _sockname(sock: socket.socket | None) -> str | None:
    """``HOST:PORT`` a socket is bound to (``[v6]:PORT`` for IPv6), None when closed."""
    if sock is None or sock.fileno() < 0:
        return None
    host, port = sock.getsockname()[:2]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _jsonable(x):
    """Plain JSON types from the core's status (numpy scalars/arrays, int keys)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return _jsonable(x.tolist())
    if isinstance(x, float) and x != x:
        return None
    return x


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
