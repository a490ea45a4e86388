"""Publishing: poses to subscribers and static destinations, and the publish socket's sub / unsub traffic.

A part of :class:`fusiond.service.daemon.Daemon` (a mixin: its state lives on the daemon).
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time

from fusiond.core.poses import pose_datagram
from fusiond.protocol.codec import decode, encode
from fusiond.protocol.limits import LEASE_S, ProtocolError
from fusiond.protocol.messages import Ack, Sub, Unsub
from fusiond.service.net import _errname
from fusiond.validate import ConfigError, parse_hostport

log = logging.getLogger("fusiond")

_time_ns = time.time_ns


class _PublishProtocol(asyncio.DatagramProtocol):
    def __init__(self, daemon) -> None:  # the Daemon
        self.datagram_received = daemon._on_client_datagram  # type: ignore[method-assign]
        self._daemon = daemon

    def error_received(self, exc: Exception) -> None:  # ECONNREFUSED from a vanished client
        self._daemon.bump_send_error(_errname(exc))


# ----------------------------------------------------------------------------
# the daemon




class Publisher:
    """The daemon's publishing: :meth:`publish` on the tick path, :meth:`_on_client_datagram` for subscriptions."""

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


    def publish(self, poses) -> None:
        """Send each ``PoseEstimate`` to its stylus's subscribers and static destinations (and, once a view
        period, each stylus's newest to the live view)."""
        sock = self.publish_sock
        leases = self.leases
        leases.expire(_time_ns() // 1000)  # O(1) until the earliest lease is due
        rec = self.recorder
        seqs = self._pose_seq
        view = self.view
        latest = None if view is None else view.latest  # the live view's: dev -> (newest pose, its datagram or None)
        for pe in poses:
            dev = pe.dev
            seq = seqs.get(dev, 0)
            seqs[dev] = (seq + 1) & 0xFFFFFFFF  # seq wraps at 2^32
            self.ticks += 1
            targets = leases.targets(dev)
            static = self._static_targets(dev)
            if not targets and not static and rec is None:
                self.latency.add(_time_ns() // 1000 - pe.arrival_us)
                if latest is not None:
                    latest[dev] = (pe, None)  # nothing encoded: the view's frame encodes it, if still the newest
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
            if latest is not None:
                latest[dev] = (pe, data)  # the view's frame reuses these bytes rather than encoding the pose again
        if latest is not None and poses:
            # the live view (fusiond.service.foxglove_view): each stylus's newest pose kept (above), forwarded to
            # the view's process once a view period, after these poses are out and their latency counted
            a = poses[-1].arrival_us
            due = view.due_us
            if a >= due or due - a > view.period_us:  # due (or the clock stepped back)
                view.forward(a)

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
            cookies = self.cookies
            if cookies.needs_proof(addr[0]) and not cookies.valid(addr, msg.ck, now):
                # a forged source address must not end someone else's lease: the cookie proves the sender
                cookies.counts["unsub_refused"] += 1
                return
            self.leases.unsubscribe(addr, msg.dev)
        else:
            self.rejected["wrong_port"] += 1

