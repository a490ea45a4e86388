"""A pose client for haptic programs: subscribe, renew, receive decoded poses with their age.

Two front ends over one protocol state machine (:class:`ClientState`):

- :class:`PoseClient` (blocking socket, for a plain loop or a thread)::

      from fusiond.client import PoseClient
      with PoseClient(("127.0.0.1", 47810)) as c:
          for s in c:                      # forever; c.poll(timeout_s) for a loop of your own
              print(s.pose.p, s.age_us)

- :class:`AsyncPoseClient` (asyncio)::

      async with AsyncPoseClient(("127.0.0.1", 47810)) as c:
          async for s in c:
              ...

Both send ``sub`` once a second (the lease is 5 s), echo the return-address cookie of the
daemon's latest ``ack`` (PROTOCOL.md, "Return-address check"), and so reconnect by
themselves when the daemon restarts: the restarted daemon does not know the old cookie,
answers with a new one, and the client echoes it at once.  This module imports only the
protocol codec (no numpy, no asyncio for the blocking client).
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass

import msgpack

from fusiond.protocol.codec import decode, to_dict
from fusiond.protocol.limits import ProtocolError
from fusiond.protocol.messages import Ack, Pose, Sub

DEFAULT_PUBLISH = ("127.0.0.1", 47810)
RENEW_S = 1.0  # sub period, s (the lease is 5 s)
SUB_PAD_TO = 64  # bytes: a sub is padded (key "pad") to be longer than the daemon's challenge ack


def sub_datagram(dev: int | None = None, ck: bytes | None = None, seq: int | None = None) -> bytes:
    """A ``sub`` datagram echoing cookie ``ck`` (``b""`` when none yet), padded to :data:`SUB_PAD_TO` bytes.

    The padding (optional key ``pad``, MessagePack bin) lets the daemon answer a sub whose
    cookie it does not accept with a cookie of its own while sending no more bytes than
    it received.
    """
    d = to_dict(Sub(dev, seq, ck=b"" if ck is None else ck))
    data = msgpack.packb(d, use_bin_type=True)
    if len(data) < SUB_PAD_TO:
        d["pad"] = b""
        n = SUB_PAD_TO - len(msgpack.packb(d, use_bin_type=True))
        d["pad"] = bytes(max(0, n))
        data = msgpack.packb(d, use_bin_type=True)
    return data


def now_us() -> int:
    """The wall clock (UNIX epoch), us: the daemon's clock when both run on one host (or NTP-synced)."""
    return time.time_ns() // 1000


@dataclass(frozen=True, slots=True)
class PoseSample:
    """One received pose.

    Attributes
    ----------
    pose : fusiond.protocol.messages.Pose
        The decoded pose (``p`` mm, ``q`` ``[w, x, y, z]``, ``ps`` / ``qs`` sigmas when sent).
    rx_us : int
        Wall clock at reception, us.
    age_us : int
        ``rx_us - pose.ts``: how old the IMU sample behind the pose is, us (includes the
        daemon's processing and the network; meaningful when both clocks are one or synced).
    """

    pose: Pose
    rx_us: int
    age_us: int


class ClientState:
    """The subscription's protocol state (no socket): what to send, what a datagram means.

    Parameters
    ----------
    dev : int or None
        The stylus to receive, None for all.
    renew_s : float
        ``sub`` period, s.
    """

    def __init__(self, dev: int | None = None, renew_s: float = RENEW_S) -> None:
        self.dev = dev
        self.renew_s = renew_s
        self.cookie: bytes | None = None
        self.leased = False
        self.next_sub = 0.0  # monotonic s
        self.seq = 0
        self.received = 0
        self.acks = 0
        self.errors = 0

    def due(self, mono: float) -> bytes | None:
        """The ``sub`` to send now (``mono``: monotonic s), or None when not due."""
        if mono < self.next_sub:
            return None
        self.next_sub = mono + self.renew_s
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        return sub_datagram(self.dev, self.cookie, self.seq)

    def on_datagram(self, data: bytes, rx_us: int) -> PoseSample | None:
        """A received datagram: a :class:`PoseSample`, or None (an ack, or garbage, counted)."""
        try:
            msg = decode(data)
        except ProtocolError:
            self.errors += 1
            return None
        if type(msg) is Pose:
            self.received += 1
            return PoseSample(msg, rx_us, rx_us - msg.ts)
        if type(msg) is Ack:
            self.acks += 1
            if msg.ck is not None:
                fresh = msg.ck != self.cookie
                self.cookie = msg.ck
                if msg.lease_s == 0 and fresh:
                    self.next_sub = 0.0  # a challenge (first sub, or a restarted daemon): echo it at once
            self.leased = msg.lease_s > 0
        return None


def _resolve(address) -> tuple:
    host, port = address
    info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
    return info[0], info[4]


class PoseClient:
    """Blocking pose client (see the module docstring).

    Parameters
    ----------
    address : (host, port)
        The daemon's publish socket (default ``127.0.0.1:47810``).
    dev : int or None
        Stylus id, None for all.
    renew_s : float
        ``sub`` period, s.
    rcvbuf : int
        SO_RCVBUF, bytes.
    """

    def __init__(self, address=DEFAULT_PUBLISH, dev: int | None = None, renew_s: float = RENEW_S,
                 rcvbuf: int = 1 << 20) -> None:
        family, self.address = _resolve(address)
        self.state = ClientState(dev, renew_s)
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        except OSError:
            pass
        self.sock.bind(("::" if family == socket.AF_INET6 else "0.0.0.0", 0))

    def _send_due(self) -> None:
        data = self.state.due(time.monotonic())
        if data is not None:
            try:
                self.sock.sendto(data, self.address)
            except OSError:  # daemon down (ICMP refused) or no route: try again at the next renewal
                pass

    def poll(self, timeout_s: float = 0.0) -> list[PoseSample]:
        """Renew when due; the poses waiting, else the first ones to arrive within ``timeout_s`` (s).

        ``poll(0)`` never blocks (a haptic loop's call); it returns an empty list when nothing waits.
        """
        out: list[PoseSample] = []
        sock, state = self.sock, self.state
        end = time.monotonic() + timeout_s
        while True:
            self._send_due()
            sock.setblocking(False)
            while True:  # everything already waiting
                try:
                    data = sock.recv(2048)
                except OSError:  # nothing waits (or an ICMP error of an earlier send)
                    break
                s = state.on_datagram(data, now_us())
                if s is not None:
                    out.append(s)
            left = end - time.monotonic()
            if out or left <= 0:
                return out
            sock.settimeout(max(0.001, min(left, state.next_sub - time.monotonic())))
            try:
                data = sock.recv(2048)
            except OSError:  # timeout, or an ICMP error
                continue
            s = state.on_datagram(data, now_us())
            if s is not None:
                out.append(s)

    def __iter__(self):
        while True:
            yield from self.poll(self.state.renew_s)

    def close(self) -> None:
        """Close the socket (the lease runs out by itself)."""
        self.sock.close()

    def __enter__(self) -> "PoseClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncPoseClient:
    """asyncio pose client: ``async with`` it, then ``async for sample in client`` (or ``await client.get()``).

    Parameters are those of :class:`PoseClient`, plus ``maxsize``: poses queued for a slow
    consumer before the oldest are dropped (counted in ``dropped``).
    """

    def __init__(self, address=DEFAULT_PUBLISH, dev: int | None = None, renew_s: float = RENEW_S,
                 maxsize: int = 1024) -> None:
        self._address = address
        self.state = ClientState(dev, renew_s)
        self.maxsize = maxsize
        self.dropped = 0
        self._transport = None
        self._renewer = None
        self._queue = None

    async def start(self) -> None:
        """Open the socket and start renewing."""
        import asyncio

        family, self.address = _resolve(self._address)
        self._queue = asyncio.Queue(self.maxsize)
        loop = asyncio.get_running_loop()
        client = self

        class _Proto(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                s = client.state.on_datagram(data, now_us())
                if s is not None:
                    if client._queue.full():
                        client._queue.get_nowait()
                        client.dropped += 1
                    client._queue.put_nowait(s)
                elif client.state.next_sub == 0.0:
                    client._send_due()

            def error_received(self, exc):
                pass

        self._transport, _ = await loop.create_datagram_endpoint(
            _Proto, local_addr=("::" if family == socket.AF_INET6 else "0.0.0.0", 0), family=family)
        self._renewer = asyncio.create_task(self._renew())

    def _send_due(self) -> None:
        data = self.state.due(time.monotonic())
        if data is not None and self._transport is not None:
            try:
                self._transport.sendto(data, self.address)
            except OSError:
                pass

    async def _renew(self) -> None:
        import asyncio

        while True:
            self._send_due()
            await asyncio.sleep(max(0.01, self.state.next_sub - time.monotonic()))

    async def get(self) -> PoseSample:
        """The next pose."""
        return await self._queue.get()

    def __aiter__(self):
        return self

    async def __anext__(self) -> PoseSample:
        return await self._queue.get()

    async def close(self) -> None:
        """Stop renewing and close the socket."""
        if self._renewer is not None:
            self._renewer.cancel()
        if self._transport is not None:
            self._transport.close()

    async def __aenter__(self) -> "AsyncPoseClient":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()
