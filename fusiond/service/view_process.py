"""The live view's own process: the daemon's feed in, the Foxglove WebSocket server out.

``fusiond run --foxglove`` starts ``python -m fusiond.service.view_process --fd N --config JSON``
(:mod:`fusiond.service.foxglove_view`, the daemon's side).  Everything the view costs lives here:
the Foxglove SDK (imported only in this process), its server threads, the decoding of what the
daemon forwards and the building of every message.  The daemon never imports this module's
:func:`import_sdk`; it imports the framing below and nothing that pulls in the SDK.  Neither side
imports torch.

The feed is a connected ``AF_UNIX`` ``SOCK_SEQPACKET`` socket pair (message boundaries kept, and
an end of file when the other side goes away): one message of the daemon is one *frame*, a run of
records, each ``kind`` (1 byte) + ``t_us`` (int64, the daemon clock, us) + ``length`` (uint32) +
payload:

===========  ======================================================================================
``TICK``     a view tick at ``t_us`` (no payload): counts towards the scene's rate
``POSE``     a ``pose`` wire datagram (docs/PROTOCOL.md), handed over at ``t_us``
``POS``      a ``pos`` datagram as received, arriving at ``t_us``
``DMP``      a ``dmp`` datagram as received, arriving at ``t_us``
``STATUS``   the status document (JSON), at ``t_us``
===========  ======================================================================================

This framing is internal to the two processes, not a protocol.  The process answers on the same
socket with one JSON report: ``{"port": P}`` once its server listens, or ``{"error": "..."}`` (then
it exits 1).  It polls the feed (:func:`drain`: a view blocked on it would make every frame's send
wake it, paid on the daemon's tick path).  It exits when the feed ends (the daemon stopped, or died:
the kernel closes its end), on SIGTERM, and ignores SIGINT (a terminal's Ctrl-C reaches the daemon,
which then closes the feed).
It runs below the daemon (:func:`_lower_priority`): ``SCHED_IDLE`` where the kernel allows it, else
``SCHED_OTHER`` at nice :data:`NICE`.  When the machine is short of CPU the view lags (its frames
wait in the feed, then drop, counted), not the tick path; on a machine whose every core is kept
busy by normal-priority work, a ``SCHED_IDLE`` view gets next to nothing.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import struct
import sys
import time

TICK, POSE, POS, DMP, STATUS = 0, 1, 2, 3, 4
RECORD = struct.Struct("<BqI")  # kind, t_us, payload length
FRAME_MAX = 1 << 17  # the largest frame the daemon sends, bytes (below the feed's send buffer)
NICE = 10  # the view process's niceness where SCHED_IDLE is refused (the daemon's tick path first)
POLLS_PER_FRAME = 2  # the view polls its feed this many times a view period (drain)
SCENE_HZ = 10.0  # the scene's rate at most, Hz (every view tick below it)

log = logging.getLogger("fusiond.view")


def record(kind: int, t_us: int, payload: bytes = b"") -> bytes:
    """One record of a frame: the header and ``payload``."""
    return RECORD.pack(kind, t_us, len(payload)) + payload


def records(frame):
    """The ``(kind, t_us, payload bytes)`` of a frame, in order.

    Raises
    ------
    ValueError
        A record runs past the frame's end.
    """
    mv = memoryview(frame)
    off, n, size = 0, len(mv), RECORD.size
    while off < n:
        if off + size > n:
            raise ValueError(f"a record header cut at byte {off} of {n}")
        kind, t, ln = RECORD.unpack_from(mv, off)
        off += size
        if off + ln > n:
            raise ValueError(f"a record of {ln} bytes cut at byte {off} of {n}")
        yield kind, t, bytes(mv[off:off + ln])
        off += ln


class ViewSink:
    """Frames of the feed -> Foxglove messages (:class:`fusiond.foxglove_log.FoxgloveLog`).

    Per frame: the fixes and poses it carries (decoded with :func:`fusiond.protocol.codec.decode`),
    the scene every ``scene_every`` view ticks once a stylus has a pose, the status document (and
    the workspace box alone while no stylus has one).  The frame's messages are built first and
    handed to the SDK back to back (:meth:`FoxgloveLog.begin`).

    Parameters
    ----------
    flog : fusiond.foxglove_log.FoxgloveLog
        Where the messages go (or a stand-in with its methods).
    view_hz : float
        The daemon's view rate, Hz (the scene goes at ``min(view_hz, SCENE_HZ)``).
    limits : fusiond.protocol.limits.Limits, optional
        Decode limits (default: the protocol's).
    """

    def __init__(self, flog, view_hz: float, limits=None) -> None:
        from fusiond.protocol.codec import decode
        from fusiond.protocol.limits import DEFAULT_LIMITS

        self.log = flog
        self.scene_every = max(1, round(view_hz / SCENE_HZ))  # view ticks per scene
        self._decode = decode
        self.limits = DEFAULT_LIMITS if limits is None else limits
        self.ticks = 0
        self.counts = {"frames": 0, "poses": 0, "stereo": 0, "dmp": 0, "status": 0, "bad": 0}
        self.failed_logged = False

    def frame(self, data) -> None:
        """Log what one frame carries."""
        fl, c = self.log, self.counts
        c["frames"] += 1
        tick_at = None
        fl.begin()
        try:
            for kind, t, payload in records(data):
                if kind == TICK:
                    self.ticks += 1
                    tick_at = t
                    continue
                if kind == STATUS:
                    fl.status(json.loads(payload), t)
                    c["status"] += 1
                    if not fl.last and fl.workspace_mm is not None:
                        fl.scene(t, t)  # the box before any stylus
                    continue
                try:
                    msg = self._decode(payload, self.limits)
                except Exception:
                    c["bad"] += 1
                    continue
                if kind == POSE:
                    fl.pose(msg.dev, msg.ts, msg.p, msg.q, msg.p_sigma, msg.q_sigma, msg.m, None, t)
                    c["poses"] += 1
                elif kind == POS:
                    if msg.p is not None:
                        fl.stereo(msg.dev, msg.ts, msg.p, t)
                        c["stereo"] += 1
                elif kind == DMP:
                    fl.dmp(msg.dev, msg.ts, msg.q, t)
                    c["dmp"] += 1
                else:
                    c["bad"] += 1
            if tick_at is not None and self.ticks % self.scene_every == 0 and fl.last:
                fl.scene(tick_at, tick_at)
        finally:
            fl.commit()


def drain(sock: socket.socket, sink: ViewSink, buf: bytearray | None = None) -> bool:
    """Log every frame waiting on the feed (without waiting for one); False once the feed has ended.

    The view polls its feed rather than waiting on it: a process blocked on the socket would be woken
    by every frame, and on a virtual machine that wake-up is paid by the sender (the daemon's tick
    path: ~80 us a frame on the lab VM, against ~15 us to build and send it).  Frames wait up to a
    poll period (``1 / (POLLS_PER_FRAME * view_hz)``) instead.
    """
    buf = bytearray(FRAME_MAX + 1) if buf is None else buf
    while True:
        try:
            n = sock.recv_into(buf, 0, socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:
            return False
        if n == 0:
            return False  # the daemon closed the feed, or died
        try:
            sink.frame(buf[:n])
        except Exception:  # one bad frame must not end the view
            sink.counts["bad"] += 1
            if not sink.failed_logged:
                sink.failed_logged = True
                log.exception("live view: a frame of the daemon's feed failed (further failures are not logged)")


def import_sdk():
    """The modules the view process needs beyond the framing: ``(foxglove, FoxgloveLog)``."""
    import foxglove

    from fusiond.foxglove_log import FoxgloveLog

    return foxglove, FoxgloveLog


def _lower_priority() -> str:
    """Put this process below the daemon, before it starts any thread (the SDK's threads inherit it).

    ``SCHED_IDLE`` where the kernel allows it (Linux lets any process lower itself to it): the fair
    scheduler runs the view only on time no other task wants, a waking daemon preempts it at once,
    and a core running only the view counts as idle when the kernel places a waking task.  Else
    ``SCHED_OTHER`` at nice :data:`NICE` (or the daemon's own nice, if higher), which only weights the
    view at ~1/9 of a nice-0 task.  The nice level is raised in both cases (it shows in ``ps``).
    A daemon under ``chrt`` never passes its real-time policy on to the view.

    Returns
    -------
    str
        ``"SCHED_IDLE"``, or ``"SCHED_OTHER nice N"``, or ``"unchanged"`` when the kernel refused both.
    """
    try:
        os.setpriority(os.PRIO_PROCESS, 0, max(NICE, os.getpriority(os.PRIO_PROCESS, 0)))
    except (OSError, AttributeError):
        pass
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return "SCHED_IDLE"
    except (OSError, AttributeError):
        pass
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:  # a daemon under chrt: the view does not share its policy
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return f"SCHED_OTHER nice {os.getpriority(os.PRIO_PROCESS, 0)}"
    except (OSError, AttributeError):
        return "unchanged"


def _report(sock: socket.socket, **doc) -> None:
    try:
        sock.send(json.dumps(doc).encode())
    except OSError:
        pass


def serve(sock: socket.socket, cfg: dict) -> int:
    """Serve the view fed by ``sock`` until the feed ends; the exit status.

    ``cfg``: ``host``, ``port``, ``view_hz``, ``workspace_mm`` (``[min, max]`` or None),
    ``cameras_mm`` (a list of ``[x, y, z]``).
    """
    try:
        foxglove, FoxgloveLog = import_sdk()
        context = foxglove.Context()
        ws = cfg.get("workspace_mm")
        flog = FoxgloveLog(context, None if ws is None else (tuple(ws[0]), tuple(ws[1])), cfg.get("cameras_mm", ()))
        for topic, kind in (("/scene", "SceneUpdateChannel"), ("/status", "json")):
            flog._channel(topic, kind)  # advertised before any client connects (the per-stylus ones come later)
        server = foxglove.start_server(name="fusiond", host=cfg["host"], port=int(cfg["port"]), context=context)
    except Exception as exc:
        _report(sock, error=f"{type(exc).__name__}: {exc}")
        return 1
    _report(sock, port=server.port)
    sink = ViewSink(flog, float(cfg["view_hz"]))
    poll_s = 1.0 / (POLLS_PER_FRAME * float(cfg["view_hz"]))
    buf = bytearray(FRAME_MAX + 1)
    try:
        while drain(sock, sink, buf):
            time.sleep(poll_s)
    finally:
        try:
            server.stop()
        except Exception:
            pass
        flog.close()
        log.info("live view: the feed ended after %s; messages logged to a client: %s", sink.counts, flog.counts)
    return 0


def main(argv=None) -> int:
    """``python -m fusiond.service.view_process --fd N --config JSON``."""
    ap = argparse.ArgumentParser(description="the live view's process (started by fusiond run --foxglove)")
    ap.add_argument("--fd", type=int, required=True, help="the feed: a connected AF_UNIX SOCK_SEQPACKET socket")
    ap.add_argument("--config", required=True, help="JSON: host, port, view_hz, workspace_mm, cameras_mm, log_level")
    args = ap.parse_args(argv)
    cfg = json.loads(args.config)
    logging.basicConfig(level=str(cfg.get("log_level", "info")).upper(), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    log.debug("live view: its process runs at %s", _lower_priority())
    sock = socket.socket(fileno=args.fd)
    sock.setblocking(True)
    try:
        return serve(sock, cfg)
    finally:
        sock.close()


if __name__ == "__main__":
    sys.exit(main())
