"""The demo's loopback actors: the simulated controllers (a thread at real-time pace) and the subscribing client.

:class:`_Simulator` sends a simulated session's datagrams to the daemon's ingest
port when they are due and keeps what the scoring needs: the truth per
``(dev, imu_seq)``, the stereo fixes, the fixless stereo frames (occlusions) and
the DMP fixes, each with its arrival time, us on the daemon clock.
:class:`_Client` subscribes to the daemon's poses (``sub`` every second, echoing
the return-address cookie) and collects the ``pose`` datagrams.
"""

from __future__ import annotations

import socket
import threading
import time

import msgpack

from fusiond.protocol.codec import decode, encode
from fusiond.protocol.limits import ProtocolError
from fusiond.protocol.messages import Ack, Pose, Unsub
from fusiond.client import sub_datagram


class _Simulator(threading.Thread):
    """Sends a simulated session to the daemon at real-time pace and keeps the truth.

    The simulator is imported here, before the thread starts, and the session starts
    ``lead_s`` after the thread does, so its first chunk (tens of ms) is generated
    before its datagrams are due and they are not sent in a late burst;
    :attr:`started` is set once the first datagram is sent.
    """

    def __init__(self, seed: int, duration_s: float, styluses: int, ingest: tuple[str, int], config=None,
                 lead_s: float = 0.5):
        super().__init__(daemon=True, name="simulator")
        from fusiond.sim import iter_datagrams, lab_timing

        self.seed, self.duration_s, self.styluses, self.ingest = seed, duration_s, styluses, ingest
        self.config = lab_timing() if config is None else config
        self.lead_s = lead_s
        self._iter = iter_datagrams
        self.truth: dict[tuple[int, int], tuple] = {}  # (dev, imu_seq) -> (ts, p, q)
        self.fixes: list[tuple[int, int, tuple]] = []  # (dev, arrival_us, p) stereo fixes
        self.gaps: list[tuple[int, int]] = []  # (dev, arrival_us) stereo frames without a fix (occlusions)
        self.dmp: list[tuple[int, int, tuple]] = []  # (dev, arrival_us, q) DMP fixes
        self.sent = {"imu": 0, "dmp": 0, "pos": 0}
        self.stop_event = threading.Event()
        self.started = threading.Event()
        self.t0_us = 0

    def run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.t0_us = time.time_ns() // 1000 + int(self.lead_s * 1e6)
        for d in self._iter(self.seed, styluses=self.styluses, config=self.config, t0_us=self.t0_us,
                            duration_s=self.duration_s):
            if self.stop_event.is_set():
                break
            if d.stream == "truth":
                r = msgpack.unpackb(d.data)
                self.truth[(r["dev"], r["imu_seq"])] = (r["ts"], tuple(r["p"]), tuple(r["q"]))
                continue
            lag = d.arrival_us / 1e6 - time.time()
            if lag > 0:
                time.sleep(lag)
            sock.sendto(d.data, self.ingest)
            self.started.set()
            self.sent[d.stream] += 1
            if d.stream == "pos":
                msg = decode(d.data)
                if msg.p is not None:
                    self.fixes.append((msg.dev, d.arrival_us, msg.p))
                else:
                    self.gaps.append((msg.dev, d.arrival_us))
            elif d.stream == "dmp":
                msg = decode(d.data)
                self.dmp.append((msg.dev, d.arrival_us, msg.q))
        self.started.set()
        sock.close()


class _Client:
    """A subscribing pose client: ``sub`` every second, collects ``pose`` datagrams."""

    def __init__(self, publish: tuple[str, int]):
        self.publish = publish
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.poses: list[Pose] = []
        self.acked = False
        self.ck = None  # the daemon's return-address cookie, echoed in every sub
        self.last_sub = 0.0

    def pump(self, until: float) -> None:
        while time.monotonic() < until:
            now = time.monotonic()
            if now - self.last_sub >= 1.0:
                self.sock.sendto(sub_datagram(None, self.ck), self.publish)
                self.last_sub = now
            try:
                data, _ = self.sock.recvfrom(2048)
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                continue
            try:
                msg = decode(data)
            except ProtocolError:
                continue
            if isinstance(msg, Pose):
                self.poses.append(msg)
            elif isinstance(msg, Ack):
                self.acked = msg.lease_s > 0
                if msg.ck is not None:
                    self.ck = msg.ck
                    if not self.acked:
                        self.last_sub = 0.0  # a cookie challenge: echo it at once

    def close(self) -> None:
        try:
            self.sock.sendto(encode(Unsub()), self.publish)
        finally:
            self.sock.close()
