"""Live-daemon test helpers: a subscribing pose receiver and a polling wait."""

from __future__ import annotations

import socket
import threading
import time

from fusiond.protocol import Pose, Sub, decode, encode


class PoseReceiver(threading.Thread):
    """Subscribes to all styluses (renewing every second) and collects poses until stopped."""

    def __init__(self, publish_addr) -> None:
        super().__init__(daemon=True)
        self.addr = publish_addr
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.poses: list[Pose] = []
        self.rx_us: list[int] = []  # receive instant of each pose, us (wall clock)
        self.acks = 0
        self.stop = threading.Event()

    def subscribe(self) -> None:
        self.sock.sendto(encode(Sub(None)), self.addr)

    def run(self) -> None:
        last_sub = 0.0
        while not self.stop.is_set():
            if time.monotonic() - last_sub > 1.0:
                self.subscribe()
                last_sub = time.monotonic()
            try:
                data = self.sock.recv(2048)
            except socket.timeout:
                continue
            t = time.time_ns() // 1000
            msg = decode(data)
            if type(msg) is Pose:
                self.poses.append(msg)
                self.rx_us.append(t)
            else:
                self.acks += 1
        self.sock.close()


def wait_for(pred, timeout_s: float, what: str, poll_s: float = 0.01):
    """Poll ``pred`` until it returns something true (returned) or ``timeout_s`` passes (AssertionError)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(poll_s)
    raise AssertionError(f"timed out waiting for {what}")
