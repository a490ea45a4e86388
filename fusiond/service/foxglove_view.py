"""The daemon's live view: a Foxglove WebSocket server (``fusiond run --foxglove [HOST:]PORT``).

On the tick path it costs a dictionary store per published pose and per stereo fix / DMP
orientation: :meth:`LiveView.attach` wraps the daemon's ``publish`` (keeping each stylus's newest
pose) and ``_admit`` (keeping the newest fix of each kind, or every fix with ``[foxglove] fixes =
"all"``).  Once a view period (``[foxglove] view_hz``, default 20 Hz) has passed, the publish that
finds it due hands the newest poses, their sigma records and the kept fixes to the Foxglove SDK
after its own poses are out; the scene goes at most at 10 Hz, the status document once a second
(a 1 s timer, which also carries the fixes and the workspace box while no pose flows).  The view
has no timer at the view rate: its work rides the loop wake the pose came in.

What the view costs is per message and per flush, not per pose: a flush's messages are built
first (the SDK's message classes) and handed over back to back (the SDK's first message after an idle spell
wakes its server threads, ~60 us of this thread's CPU on the lab VM).  Topics:
:mod:`fusiond.foxglove_log`.  Figures: ``bench/foxglove_view.py``, ``bench/daemon.py --foxglove``.
"""

from __future__ import annotations

import logging
import time

from fusiond.protocol.messages import Dmp, Pos

log = logging.getLogger("fusiond")

SCENE_HZ = 10.0  # the scene's rate at most, Hz (every view tick below it)
IDLE_S = 1.0  # the slow timer's period, s (status; fixes and the box while no pose is published)


class LiveView:
    """Foxglove server + channels fed from the daemon, off its hot path.

    Parameters
    ----------
    daemon : fusiond.service.daemon.Daemon
        The daemon (its ``publish``, ``_admit`` and ``status_document``).
    cfg : fusiond.service.config.FoxgloveConfig
        ``listen``, ``view_hz``, ``fixes``, ``cameras_mm``, ``registration``.
    """

    def __init__(self, daemon, cfg) -> None:
        import foxglove

        from fusiond.foxglove_log import FoxgloveLog
        from fusiond.validate import parse_hostport

        host, port = parse_hostport(cfg.listen)
        self.daemon = daemon
        self.period_s = 1.0 / cfg.view_hz
        self.scene_every = max(1, round(cfg.view_hz / SCENE_HZ))  # view ticks per scene
        self.all_fixes = cfg.fixes == "all"
        self.context = foxglove.Context()
        lim = daemon.limits
        cameras = list(cfg.cameras_mm)
        if getattr(cfg, "registration", None):
            from fusiond.foxglove_log import cameras_from_registration

            cameras += cameras_from_registration(cfg.registration)
        self.log = FoxgloveLog(self.context, (lim.workspace_min, lim.workspace_max), cameras)
        for topic, kind in (("/scene", "SceneUpdateChannel"), ("/status", "json")):
            self.log._channel(topic, kind)  # advertised before any client connects (the per-stylus ones come later)
        self.server = foxglove.start_server(name="fusiond", host=host, port=port, context=self.context)
        self.port = self.server.port
        self.host = host
        self.latest: dict = {}  # dev -> newest PoseEstimate (the publish wrapper writes it)
        self.fixes: list = []  # (msg, arrival_us) of pos / dmp (the _admit wrapper appends; fixes = "all")
        self.newest: dict = {}  # (dev, Pos or Dmp) -> (msg, arrival_us), the newest (fixes = "newest")
        self._handle = None
        self._ticks = 0
        self._last_status = 0.0
        self.logged = 0

    @property
    def url(self) -> str:
        """``ws://HOST:PORT`` of the server (what to open in Foxglove)."""
        return f"ws://{self.host}:{self.port}"

    def attach(self, loop) -> None:
        """Wrap the daemon's ``publish`` and ``_admit`` and start the view's 1 s timer on ``loop``."""
        d = self.daemon
        publish, admit = d.publish, d._admit
        latest = self.latest
        view = self

        period_us = int(round(self.period_s * 1e6))
        due = [0]  # arrival (us) from which the next pose asks for a flush
        flush = self._flush_safely

        def publish_and_view(poses) -> None:
            publish(poses)
            for pe in poses:
                latest[pe.dev] = pe
            if poses:
                a = poses[-1].arrival_us
                if a >= due[0] or due[0] - a > period_us:  # due (or the clock stepped back)
                    due[0] = a + period_us
                    flush()  # the pose is out; in this wake of the loop (no timer, no loop iteration of its own)

        if self.all_fixes:
            def admit_and_view(data, addr, now):
                msg = admit(data, addr, now)
                if msg is not None and (type(msg) is Pos or type(msg) is Dmp):
                    view.fixes.append((msg, now))
                return msg
        else:
            newest = self.newest

            def admit_and_view(data, addr, now):
                msg = admit(data, addr, now)
                t = type(msg)
                if t is Dmp or (t is Pos and msg.p is not None):  # a nil stereo fix never hides a real one
                    newest[(msg.dev, t)] = (msg, now)
                return msg

        d.publish = publish_and_view
        d._admit = admit_and_view
        self._loop = loop
        self._handle = loop.call_later(IDLE_S, self._tick)

    def _flush_safely(self) -> None:
        try:
            self.flush()
        except Exception:  # the view must never stop the daemon
            log.exception("live view: logging failed")

    def _tick(self) -> None:
        """The slow timer: the status document, and the fixes and box while no pose flows."""
        self._flush_safely()
        self._handle = self._loop.call_later(IDLE_S, self._tick)

    def flush(self, now_us: int | None = None) -> None:
        """Hand what arrived since the last call to the SDK (the fixes, the newest poses, scene, status)."""
        now = time.time_ns() // 1000 if now_us is None else now_us
        fl = self.log
        fl.begin()  # encode everything first, then hand it to the SDK back to back (one wake of its threads)
        try:
            if self.all_fixes:
                fixes, self.fixes = self.fixes, []
            else:
                fixes = list(self.newest.values())
                self.newest.clear()
            for msg, t in fixes:
                if type(msg) is Pos:
                    if msg.p is not None:
                        fl.stereo(msg.dev, msg.ts, msg.p, t)
                else:
                    fl.dmp(msg.dev, msg.ts, msg.q, t)
            latest = self.latest
            if latest:
                poses = list(latest.values())
                latest.clear()
                for pe in poses:
                    fl.pose(pe.dev, pe.ts_us, pe.p, pe.q, pe.p_sigma_mm, pe.q_sigma_deg, pe.m, None, now)
                    self.logged += 1
            self._ticks += 1
            if self._ticks % self.scene_every == 0 and fl.last:
                fl.scene(now, now)
            mono = time.monotonic()
            if mono - self._last_status >= 1.0:
                self._last_status = mono
                fl.status(self.daemon.status_document(), now)
                if not fl.last and fl.workspace_mm is not None:
                    fl.scene(now, now)  # the box before any stylus
        finally:
            fl.commit()

    def close(self) -> None:
        """Stop the timer and the server (the wrappers stay, flushing to channels without sinks)."""
        if self._handle is not None:
            self._handle.cancel()
        try:
            self.server.stop()
        except Exception:
            pass
        self.log.close()


def start_view(daemon, loop):
    """Start the live view of ``daemon.cfg.foxglove`` on ``loop``; a :class:`LiveView`."""
    view = LiveView(daemon, daemon.cfg.foxglove)
    view.attach(loop)
    log.info("live view (Foxglove) on %s: open it in Foxglove (Open connection > Foxglove WebSocket)", view.url)
    return view
