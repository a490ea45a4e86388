"""The daemon's live view (``fusiond run --foxglove [HOST:]PORT``): a Foxglove WebSocket server in a process of its own.

The Foxglove SDK, its server threads and the building of every message live in the view's process
(:mod:`fusiond.service.view_process`); the daemon only feeds it, over a connected ``AF_UNIX``
``SOCK_SEQPACKET`` socket pair, non-blocking on the daemon's side.  What the daemon pays:

- per published pose, a dictionary store (each stylus's newest :class:`PoseEstimate` and the
  ``pose`` datagram its subscribers got), done in :meth:`fusiond.service.publisher.Publisher.publish`,
  and one comparison;
- per stereo fix / DMP orientation, a dictionary store of its datagram as received and its
  arrival (``[foxglove] fixes = "all"``: a list append), in ``Daemon._admit``;
- once a view period (``[foxglove] view_hz``, 20 Hz by default), after the publish that finds it
  due (its poses are out, their latency counted): each stylus's newest pose as its ``pose`` wire
  datagram (the bytes published, reused; encoded there only when it went to nobody), the kept
  fixes, all in one frame (:mod:`fusiond.service.view_process`), one ``send``: ~15 us hot,
  80-100 us of CPU as it runs there, cold, on the loaded lab VM (~2 ms a second at 20 Hz; measured
  with the pose encoded in the frame);
- once a second, the status document as JSON (~1-3 ms to build on the lab VM): in the frame after
  a publish while poses flow, so that a datagram never waits behind it (at 200 Hz the next IMU
  datagram is 5 ms away; built from a timer of its own, it landed on waiting datagrams and
  pushed some past the overload bound); from a 1 s timer, with the fixes kept, while no pose
  flows.

A full feed (the view process fell behind) drops the frame and counts it (``dropped``); the tick
path never waits for the view.  The process is started after the daemon is ready (its
``import foxglove`` never delays the status socket); it reports the port it bound, and the status
document's ``foxglove`` gives ``ws://HOST:PORT`` once it serves (``foxglove_view``: its state,
pid, frames sent and dropped).  If it fails or dies the daemon logs it once, shows it in the
status (``foxglove_view.state`` ``failed``, a warning) and goes on tracking.  It ends at the
daemon's stop (the feed closed, then SIGTERM), and by itself when the daemon dies (the feed's end
of file).  SIGHUP leaves it as it is (a changed ``[foxglove]`` is logged as needing a restart).
Figures: ``bench/foxglove_view.py``, ``bench/daemon.py --foxglove``.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import time

from fusiond.core.poses import pose_datagram
from fusiond.service.view_process import DMP, FRAME_MAX, POS, POSE, RECORD, STATUS, TICK

log = logging.getLogger("fusiond")

IDLE_S = 1.0  # the slow timer's period, s (status; the fixes while no pose is published)
FEED_SNDBUF = 1 << 16  # the feed's send buffer asked, bytes (Linux doubles it): a few s of frames
FIXES_MAX = 500  # fixes kept between two frames at most (fixes = "all"; more are dropped and counted)
EXIT_WAIT_S = 1.0  # at stop: how long the view may take to exit once its feed is closed, s
STOP_GRACE_S = 0.2  # a view that ended is reported this much later, s (unless the daemon is stopping by then)
_time_ns = time.time_ns
_thread_ns = time.thread_time_ns  # the calling thread's CPU time, ns (the feed's own cost on the tick path)
_pack = RECORD.pack
_KIND = {"pos": POS, "dmp": DMP}  # a fix stream -> its record kind in the feed
_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # where this fusiond is
# the view process runs this fusiond (not one in its working directory), whatever started the daemon
_CHILD_MAIN = ("import sys; r = %r\n"
               "if '' in sys.path: sys.path.remove('')\n"
               "if r not in sys.path: sys.path.insert(0, r)\n"
               "from fusiond.service.view_process import main; sys.exit(main(sys.argv[1:]))")


class LiveView:
    """The daemon's side of the live view: the feed, the view process, its state.

    Parameters
    ----------
    daemon : fusiond.service.daemon.Daemon
        The daemon (its ``limits``, ``_pose_seq`` and ``status_document``).
    cfg : fusiond.service.config.FoxgloveConfig
        ``listen``, ``view_hz``, ``fixes``, ``cameras_mm``, ``registration``.

    Raises
    ------
    ValueError
        ``registration`` is not a stereo calibration with ``rig_to_enu``; OSError: it cannot be read.
    """

    def __init__(self, daemon, cfg) -> None:
        from fusiond.validate import parse_hostport

        self.host, self.port_asked = parse_hostport(cfg.listen)
        self.daemon = daemon
        self.view_hz = cfg.view_hz
        self.period_us = int(round(1e6 / cfg.view_hz))
        self.due_us = 0  # arrival (us) from which the next published pose makes a frame due
        self.all_fixes = cfg.fixes == "all"
        cameras = [tuple(map(float, c)) for c in cfg.cameras_mm]
        if getattr(cfg, "registration", None):
            from fusiond.foxglove_log import cameras_from_registration

            cameras += cameras_from_registration(cfg.registration)
        lim = daemon.limits
        self.child_cfg = {"host": self.host, "port": self.port_asked, "view_hz": cfg.view_hz,
                          "workspace_mm": [list(lim.workspace_min), list(lim.workspace_max)],
                          "cameras_mm": [list(c) for c in cameras],
                          "log_level": logging.getLevelName(logging.getLogger("fusiond").getEffectiveLevel())}
        # dev -> (newest PoseEstimate, the pose datagram published for it, or None when none was encoded: nobody
        # subscribed, nothing recorded); Publisher.publish writes it
        self.latest: dict = {}
        self.newest: dict = {}  # (dev, kind) -> (kind, datagram, arrival_us): fixes = "newest"
        self.fixes: list = []  # (kind, datagram, arrival_us): fixes = "all"
        self.fix = self._fix_all if self.all_fixes else self._fix_newest  # Daemon._admit calls it per fix
        self.sock: socket.socket | None = None
        self.proc: subprocess.Popen | None = None
        self.state = "off"  # starting, serving, failed, stopped
        self.port: int | None = None
        self.error: str | None = None
        # feed_cpu_us: the main thread's CPU time in building and sending frames (forward, the slow timer), us
        self.counts = {"frames": 0, "dropped": 0, "fixes_dropped": 0, "feed_cpu_us": 0}
        self._loop = None
        self._timer = None
        self._last_status = 0.0
        self._logged_status_error = False
        self._logged_failure = False
        self._logged_frame_error = False

    # -- state ------------------------------------------------------------------

    @property
    def url(self) -> str | None:
        """``ws://HOST:PORT`` of the server once it serves (what to open in Foxglove), else None."""
        return f"ws://{self.host}:{self.port}" if self.state == "serving" else None

    def status(self) -> dict:
        """The status document's ``foxglove_view``."""
        return {"state": self.state, "url": self.url, "listen": f"{self.host}:{self.port_asked}",
                "pid": None if self.proc is None else self.proc.pid, "error": self.error, **self.counts}

    def feed(self, sock: socket.socket) -> None:
        """Feed ``sock`` as a serving view's feed, without a process (tests and benches read its other end)."""
        sock.setblocking(False)
        self.sock, self.state, self.port = sock, "serving", self.port_asked

    # -- the tick path ----------------------------------------------------------

    def _fix_newest(self, stream: str, msg, data: bytes, now: int) -> None:
        kind = _KIND[stream]
        if kind == DMP or msg.p is not None:  # a nil stereo fix never hides a real one
            self.newest[(msg.dev, kind)] = (kind, data, now)

    def _fix_all(self, stream: str, msg, data: bytes, now: int) -> None:
        if len(self.fixes) < FIXES_MAX:
            self.fixes.append((_KIND[stream], data, now))
        else:
            self.counts["fixes_dropped"] += 1

    def _take_fixes(self) -> list:
        if self.all_fixes:
            fixes, self.fixes = self.fixes, []
            return fixes
        fixes = list(self.newest.values())
        self.newest.clear()
        return fixes

    def forward(self, arrival_us: int) -> None:
        """Send one frame: a view tick, the kept fixes and each stylus's newest pose.

        ``publish`` calls it when the pose that arrived at ``arrival_us`` (us) finds a frame due; the
        next is due a view period after that arrival.  A pose's record is the datagram published for it
        (its ``lat``: arrival -> send, us), or, when it went to nobody, encoded here (``lat``: arrival ->
        this handover, us); the view's process does not show ``lat``.  Its CPU time is counted
        (``feed_cpu_us``).
        """
        t0 = _thread_ns()
        self._forward(arrival_us)
        self.counts["feed_cpu_us"] += (_thread_ns() - t0) // 1000

    def _forward(self, arrival_us: int) -> None:
        now = _time_ns() // 1000
        self.due_us = arrival_us + self.period_us
        if self.state != "serving":
            self.latest.clear()
            self._take_fixes()
            return
        try:
            parts = [_pack(TICK, now, 0)]
            self._append_fixes(parts)
            latest = self.latest
            if latest:
                seqs = self.daemon._pose_seq
                for pe, data in latest.values():
                    if data is None:  # not published to anyone: encoded here, its lat the handover's
                        data = pose_datagram(pe, (seqs.get(pe.dev, 1) - 1) & 0xFFFFFFFF, now - pe.arrival_us)
                    parts.append(_pack(POSE, now, len(data)))
                    parts.append(data)
                latest.clear()
            self._append_status(parts, now)  # after a publish: its ~1-3 ms keep no datagram waiting
            frame = b"".join(parts)
        except Exception:  # the view must never stop the tick path
            self.latest.clear()
            self.counts["dropped"] += 1
            if not self._logged_frame_error:
                self._logged_frame_error = True
                log.exception("live view: a frame could not be built (further ones are only counted under dropped)")
            return
        self._send(frame)

    def _send(self, frame: bytes) -> None:
        if len(frame) > FRAME_MAX:
            self.counts["dropped"] += 1
            return
        try:
            self.sock.send(frame)
            self.counts["frames"] += 1
        except (BlockingIOError, InterruptedError):  # the view fell behind: drop, count, never wait
            self.counts["dropped"] += 1
        except OSError as exc:
            self.counts["dropped"] += 1
            self._lost(f"its feed failed ({type(exc).__name__})")

    def _tick(self) -> None:
        """The slow timer: the status document, and the fixes while no pose flows."""
        self._timer = self._loop.call_later(IDLE_S, self._tick)
        if self.state != "serving":
            return
        t0 = _thread_ns()
        try:
            now = _time_ns() // 1000
            if now - self.due_us <= self.period_us:  # frames flow: they carry the fixes and the status
                return
            parts = []  # no frame for a view period: no pose flows
            self._append_fixes(parts)
            self._append_status(parts, now)
            if parts:
                self._send(b"".join(parts))
        except Exception:  # the view must never stop the daemon
            log.exception("live view: the status frame failed")
        finally:
            self.counts["feed_cpu_us"] += (_thread_ns() - t0) // 1000

    def _append_fixes(self, parts: list) -> None:
        """The kept fixes' records into ``parts`` (taken: each goes in one frame)."""
        for kind, data, t in self._take_fixes():
            parts.append(_pack(kind, t, len(data)))
            parts.append(data)

    def _append_status(self, parts: list, now: int) -> None:
        """The status document's record into ``parts`` when one is due (once a second); one that fails is logged once.

        Due a second after the last, give or take half a view period: at ``view_hz`` 1 a frame comes once a second
        on the arrivals' clock and must not miss it by a microsecond.  A document that fails is left out, the frame
        goes on.
        """
        mono = time.monotonic()
        if mono - self._last_status < 1.0 - min(0.5e-6 * self.period_us, 0.5):
            return
        self._last_status = mono
        try:
            doc = json.dumps(self.daemon.status_document(now), default=str).encode()
        except Exception:
            if not self._logged_status_error:
                self._logged_status_error = True
                log.exception("live view: the status document could not be built (the view goes on without it)")
            return
        parts.append(_pack(STATUS, now, len(doc)))
        parts.append(doc)

    # -- the process --------------------------------------------------------------

    def start(self, loop) -> None:
        """Start the view process fed from this side, and the 1 s timer on ``loop`` (returns at once)."""
        self._loop = loop
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, FEED_SNDBUF)
            ours.setblocking(False)
            cmd = [sys.executable, "-c", _CHILD_MAIN % _ROOT, "--fd", str(theirs.fileno()),
                   "--config", json.dumps(self.child_cfg)]
            self.proc = subprocess.Popen(cmd, pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL)
        except Exception:
            ours.close()
            raise
        finally:
            theirs.close()  # the process holds its end: when it exits, ours reads end of file
        self.sock = ours
        self.state = "starting"
        loop.add_reader(ours.fileno(), self._on_readable)
        self._timer = loop.call_later(IDLE_S, self._tick)
        log.info("live view (Foxglove): its process (pid %d) starts, to serve on %s:%s", self.proc.pid, self.host,
                 self.port_asked)

    def _on_readable(self) -> None:
        """A report of the view process (``{"port": P}`` or ``{"error": ...}``), or its end."""
        try:
            data = self.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            data = b""
            self.error = self.error or type(exc).__name__
        if not data:
            self._lost("its process exited")
            return
        try:
            doc = json.loads(data)
        except ValueError:
            return
        if "port" in doc and self.state == "starting":
            self.port = int(doc["port"])
            self.state = "serving"
            log.info("live view (Foxglove) on %s: open it in Foxglove (Open connection > Foxglove WebSocket)",
                     self.url)
        elif "error" in doc:
            self.error = str(doc["error"])

    def _lost(self, what: str) -> None:
        """The view process is gone or its feed broke: stop feeding it; log once (with its exit status when known)."""
        if self.state in ("failed", "stopped"):
            return
        if self._stopping():  # the daemon is stopping (systemd signals the whole service)
            self.state = "stopped"
            self._close_feed()
            return
        self.state = "failed"
        self._close_feed()
        self.daemon.warnings["foxglove"] = self._failure(what, None)
        if self._loop is not None:  # reported a moment later: a stop signalled with the view's (systemd) wins
            self._loop.call_later(STOP_GRACE_S, self._report_failure, what, 10)
        else:
            self._report_failure(what, 0)

    def _stopping(self) -> bool:
        stop = getattr(self.daemon, "_stop", None)
        return stop is not None and stop.is_set()

    def _failure(self, what: str, code: int | None) -> str:
        why = what + (f" with status {code}" if code is not None else "") + (f": {self.error}" if self.error else "")
        return (f"live view (Foxglove) on {self.host}:{self.port_asked} is off: {why}; the daemon goes on tracking "
                "without it")

    def _report_failure(self, what: str, tries: int) -> None:
        if self._stopping():
            self.state = "stopped"
            self.daemon.warnings.pop("foxglove", None)
            return
        code = None if self.proc is None else self.proc.poll()
        if code is None and tries > 0 and self._loop is not None:
            self._loop.call_later(0.05, self._report_failure, what, tries - 1)  # let it exit, to name its status
            return
        if self._logged_failure:
            return
        self._logged_failure = True
        msg = self._failure(what, code)
        self.daemon.warnings["foxglove"] = msg
        log.error("%s", msg)

    def _close_feed(self) -> None:
        if self.sock is not None:
            try:
                if self._loop is not None:
                    self._loop.remove_reader(self.sock.fileno())
            except Exception:
                pass
            self.sock.close()
            self.sock = None

    async def stop(self) -> None:
        """Stop the timer, close the feed (the process exits at its end of file), SIGTERM it if it lingers."""
        import asyncio

        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self.state in ("starting", "serving"):
            self.state = "stopped"
        self._close_feed()
        proc = self.proc
        if proc is None:
            return
        for signal_it in (None, proc.terminate, proc.kill):
            if signal_it is not None:
                try:
                    signal_it()
                except OSError:
                    pass
            end = time.monotonic() + EXIT_WAIT_S
            while proc.poll() is None and time.monotonic() < end:
                await asyncio.sleep(0.01)
            if proc.poll() is not None:
                return

    def close_now(self) -> None:
        """Stop without waiting (a failed start-up): close the feed, SIGTERM the process."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self.state = "stopped"
        self._close_feed()
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.terminate()
            except OSError:
                pass


def sdk_missing() -> str | None:
    """Why the Foxglove SDK cannot be imported (checked without importing it), or None when it can."""
    import importlib.util

    try:
        spec = importlib.util.find_spec("foxglove")
    except (ImportError, ValueError) as exc:
        return str(exc)
    return None if spec is not None else "No module named 'foxglove'"
