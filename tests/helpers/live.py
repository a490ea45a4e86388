"""Live-daemon test helpers: starting and stopping ``fusiond run``, a subscribing pose receiver, a polling wait."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time

from fusiond.client import sub_datagram
from fusiond.protocol.codec import decode
from fusiond.protocol.messages import Pose
from fusiond.service.status_cli import StatusUnavailable, query

SYSTEMD_VARS = ("RUNTIME_DIRECTORY", "NOTIFY_SOCKET", "WATCHDOG_USEC")


def addr_of(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` (as the status document gives it) -> ``(host, port)``."""
    host, port = text.rsplit(":", 1)
    return host, int(port)


def status_or_none(path: str):
    """The daemon's status document, or None while it does not answer."""
    try:
        return query(path)
    except StatusUnavailable:
        return None


def start_daemon(args: list, status_path: str, cwd, **popen_kw):
    """Start ``fusiond run ARGS --status-socket STATUS_PATH`` (no systemd variables) and wait for its status.

    Returns ``(proc, status document)``; fails the test with the daemon's stderr if it exits first.
    """
    env = {k: v for k, v in os.environ.items() if k not in SYSTEMD_VARS}
    env["PYTHONUNBUFFERED"] = "1"
    cmd = [sys.executable, "-m", "fusiond", "run", "--ingest", "127.0.0.1:0", "--publish", "127.0.0.1:0",
           "--status-socket", status_path, *args]
    proc = subprocess.Popen(cmd, env=env, text=True, cwd=str(cwd), **popen_kw)
    before = wait_for(lambda: status_or_none(status_path) or proc.poll() is not None, 60, "the status socket")
    assert proc.poll() is None, proc.communicate()[1]
    return proc, before


def stop_all(proc, receiver=None) -> None:
    """Clean-up for a ``finally``: stop the receiver, kill the daemon if it still runs."""
    if receiver is not None:
        receiver.stop.set()
    if proc.poll() is None:
        proc.kill()
        proc.wait()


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
        self.ck = None  # the daemon's return-address cookie, echoed in every sub
        self.stop = threading.Event()

    def subscribe(self) -> None:
        self.sock.sendto(sub_datagram(None, self.ck), self.addr)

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
                if getattr(msg, "ck", None) is not None:
                    challenged, self.ck = msg.lease_s == 0, msg.ck
                    if challenged:
                        self.subscribe()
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
