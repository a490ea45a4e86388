"""The daemon's lifecycle: staged start, housekeeping, SIGHUP reload (config and model), stop.

:class:`Lifecycle` is a part of :class:`fusiond.service.daemon.Daemon` (a mixin: its state lives on the daemon).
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

import fusiond
from fusiond.service import compiled
from fusiond.service.config import DaemonConfig
from fusiond.service.engine import EXIT_CONFIG, EXIT_FAILURE, EXIT_OK, StartupError, _model_fingerprint, _utc_now
from fusiond.service.net import _Reader, _bind_udp, _is_loopback_host, _sockname, batch_reader
from fusiond.service.publisher import _PublishProtocol
from fusiond.service.recorder import Recorder
from fusiond.shared import jsonable, nan_to_none
from fusiond.validate import ConfigError, parse_hostport

log = logging.getLogger("fusiond")

HOUSEKEEPING_S = 0.1  # lease expiry, recorder hand-off, idle watchdog
STATUS_LINE_S = 5.0  # sd_notify STATUS= refresh
WARM_UP_AFTER_S = 0.05  # after ready: the core's warm-up (Fusion.warm_up), once the first status queries are answered
_time_ns = time.time_ns


def _modules_without_bytecode() -> list[str]:
    """The loaded ``fusiond``/``stereo`` modules whose ``__pycache__`` file is missing or older than the source.

    Such a module was compiled from source at import: a service whose source tree it cannot write
    (``ProtectSystem=strict``, another owner) or run with ``PYTHONDONTWRITEBYTECODE`` pays that at every start.
    """
    import importlib.util

    out = []
    for name, mod in list(sys.modules.items()):
        src = getattr(mod, "__file__", None)
        if name.partition(".")[0] not in ("fusiond", "stereo") or not src or not src.endswith(".py"):
            continue
        try:
            if os.stat(importlib.util.cache_from_source(src)).st_mtime >= os.stat(src).st_mtime:
                continue
        except OSError:
            pass
        out.append(name)
    return sorted(out)


class Lifecycle:
    """Start, serve, reload and stop the daemon."""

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
                self._read_ingest = batch_reader(sock)  # a wakeup's datagrams in one recvmmsg (when built)
                missing = compiled.not_running()  # every compiled module, in one list (fusiond.service.compiled)
                if missing:
                    log.warning("not compiled: %s; the daemon runs their Python instead (the same datagrams and "
                                "poses, more CPU: the filter's about twice its core's, the codec and the read "
                                "~10 us a datagram); rebuild with `pip install -e .` where a C compiler is",
                                ", ".join(missing))
                # Linux reports twice the usable size (bookkeeping overhead); capped by net.core.rmem_max
                log.info("ingest on %s (udp), SO_RCVBUF asked %d, kernel granted %s%s", _sockname(sock),
                         cfg.ingest.rcvbuf_bytes, granted,
                         "" if granted is None or granted >= cfg.ingest.rcvbuf_bytes
                         else " (raise net.core.rmem_max to get more)")
                # read with recvmmsg / recvmsg, for the kernel's receive time of every datagram (SO_TIMESTAMPNS)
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
        if cfg.foxglove.listen:  # the live view: its process is started once the daemon is ready (below)
            from fusiond.service.foxglove_view import LiveView, sdk_missing

            missing = sdk_missing()  # checked without importing it: only the view's process imports the SDK
            if missing:
                raise StartupError(EXIT_FAILURE, f"--foxglove needs the Foxglove SDK ({missing}): "
                                                 "pip install -e '.[foxglove]'")
            try:
                view = LiveView(self, cfg.foxglove)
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
        self._warm_handle = loop.call_later(WARM_UP_AFTER_S, self._warm_up)
        # Everything built so far (modules, ONNX sessions, buffers) lives as long as the daemon:
        # move it out of the collector's reach, so a full collection scans only what the tick
        # path allocates instead of ~10^5 start-up objects (a multi-ms pause in the tick path).
        gc.collect()
        gc.freeze()
        self.notifier.ready(self._status_line())
        log.info("ready: status on %s, watchdog %s", self.status_path,
                 f"every {self.notifier.ping_every_us / 1e6:g} s" if self.notifier.ping_every_us else "off")
        if cfg.foxglove.listen:
            # after ready: the view's start (its import of the SDK, its server) never delays the status socket;
            # the status document gives its URL once it serves (fusiond.service.foxglove_view)
            try:
                view.start(loop)
            except Exception as exc:
                log.error("live view (Foxglove): its process did not start (%s: %s); the daemon goes on tracking "
                          "without it", type(exc).__name__, exc)
                view.state, view.error = "failed", f"{type(exc).__name__}: {exc}"
                self.warnings["foxglove"] = f"live view (Foxglove) on {cfg.foxglove.listen} is off: its process did not start"
            self.view = view
        uncached = _modules_without_bytecode()
        if uncached:
            log.warning("%d of the daemon's modules had no bytecode cache and were compiled at start-up (e.g. %s), "
                        "which slows every start by a few tenths of a second; write the cache once with "
                        "`python -m compileall -q %s` (docs/DEPLOY.md, Install)", len(uncached), uncached[0],
                        " ".join(sorted({os.path.dirname(sys.modules[m.partition(".")[0]].__file__)
                                         for m in uncached})))

    def _recording_metadata(self) -> dict[str, str]:
        """What a replay needs to reproduce this run: model, fusion config, clock alignment config, decode limits."""
        import dataclasses

        def as_json(obj) -> str:
            try:
                return json.dumps(jsonable(dataclasses.asdict(obj), nonfinite=nan_to_none))
            except (TypeError, ValueError):
                return "{}"

        fusion_cfg = getattr(self.fusion, "config", None)
        if fusion_cfg is None or not dataclasses.is_dataclass(fusion_cfg):
            try:
                fusion_cfg = self.cfg.fusion_config()
            except Exception:
                fusion_cfg = None
        clock_cfg = getattr(self.fusion, "clock_config", None)  # the hold core aligns no clock: the configured one
        if clock_cfg is None or not dataclasses.is_dataclass(clock_cfg):
            try:
                clock_cfg = self.cfg.clock_config()
            except Exception:
                clock_cfg = None
        return {
            "source": "fusiond run",
            "fusiond_version": fusiond.__version__,
            "model": str(self.model.get("name")),
            "model_sha256": str(self.model.get("sha256")),
            "model_dir": self.cfg.model_dir(),
            "fusion_config": as_json(fusion_cfg) if fusion_cfg is not None else "{}",
            "clock_config": as_json(clock_cfg) if clock_cfg is not None else "{}",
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

    def _warm_up(self) -> None:
        """Warm the core up (``Fusion.warm_up``) if no sensor datagram has come yet; then freeze what it built.

        Off start-up's path (the status socket answers first) and skipped once a stylus is seen
        (its first datagram has then paid the cost the warm-up would save).
        """
        self._warm_handle = None
        core = self.fusion
        warm = getattr(core, "warm_up", None)
        if warm is None or core.devs:
            return
        t0 = time.monotonic()
        try:
            poses = warm()
        except Exception:  # a warm-up is an optimisation: never a reason to stop
            log.exception("core warm-up failed (the first datagrams pay its cost instead)")
            return
        gc.collect()
        gc.freeze()  # the engine's modules and first allocations join the start-up objects out of the collector's reach
        log.info("core warmed up in %.0f ms (%d synthetic poses, a throwaway core)", (time.monotonic() - t0) * 1e3, poses)

    def _housekeep(self) -> None:
        now = _time_ns() // 1000
        self.leases.expire(now)
        if self.recorder is not None:
            self.recorder.handoff()
        self.notifier.watchdog(now)  # proves the loop runs when no sensor data arrives
        mono = time.monotonic()
        if self.rt_guard.realtime and self.rt_guard.check(mono, time.thread_time(), self.overload["events"], now):
            self._stepped_down()
        if mono - self._last_rate_check >= 1.0:
            self._last_rate_check = mono
            self._check_imu_rates()
        if self.notifier.enabled and mono - self._last_status_line >= STATUS_LINE_S:
            self._last_status_line = mono
            self.notifier.status(self._status_line())
        if self._stop is not None and not self._stop.is_set():
            self._housekeeping = asyncio.get_running_loop().call_later(HOUSEKEEPING_S, self._housekeep)

    def _stepped_down(self) -> None:
        """Log and list the real-time guard's step down (fusiond.service.rt_guard), once."""
        d = self.rt_guard.demoted
        if d["error"] is None:
            msg = (f"overloaded at a real-time policy ({self.rt_guard.policy} {self.rt_guard.priority}): the loop "
                   f"used {100 * d['cpu_share']:.0f} % of a CPU over the last second while merging stale samples; "
                   f"every thread now runs at the normal policy (SCHED_OTHER) so that the kernel's real-time "
                   f"throttling never stops the loop for ~50 ms; restart the daemon to get the real-time policy back")
        else:
            msg = (f"overloaded at a real-time policy ({self.rt_guard.policy} {self.rt_guard.priority}), and the "
                   f"step down to the normal policy failed ({d['error']}): the kernel's real-time throttling may "
                   f"stop the loop for ~50 ms a second")
        self.warnings["realtime"] = msg
        log.warning("%s", msg)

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
            ("clock", old.clock, new.clock),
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
        if self._warm_handle is not None:
            self._warm_handle.cancel()
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            try:
                loop.remove_signal_handler(sig)
            except (ValueError, RuntimeError):
                pass
        for t in self._transports:  # no datagram is handled after this: nothing is half-done
            t.close()
        self._transports.clear()
        if self.view is not None:
            await self.view.stop()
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
            self.view.close_now()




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


