"""sd_notify against a real AF_UNIX datagram socket (path and abstract namespace)."""

import os
import socket

import pytest

from fusiond.service.sdnotify import Notifier


@pytest.fixture
def listener(tmp_path):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify.sock")
    s.bind(path)
    s.settimeout(2.0)
    yield path, s
    s.close()


def test_ready_and_status_arrive_as_one_datagram(listener):
    path, s = listener
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("listening")
    assert s.recv(4096) == b"READY=1\nSTATUS=listening"
    assert n.stopping()
    assert s.recv(4096) == b"STOPPING=1"
    n.close()


def test_abstract_namespace_socket_is_reached():
    name = f"fusiond-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(b"\0" + name.encode())
    s.settimeout(2.0)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.status("tracking\n2 styluses")
        assert s.recv(4096) == b"STATUS=tracking 2 styluses"
    finally:
        s.close()


def test_watchdog_pings_at_half_the_interval(listener):
    path, s = listener
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.ping_every_us == 1_000_000
    sent = [n.watchdog(t) for t in (0, 400_000, 999_999, 1_000_000, 1_500_000, 2_000_000)]
    assert sent == [True, False, False, True, False, True]
    assert [s.recv(64) for _ in range(3)] == [b"WATCHDOG=1"] * 3


def test_watchdog_for_another_pid_is_ignored(listener):
    path, _ = listener
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)})
    assert n.watchdog_us == 0 and not n.watchdog(10**9)


def test_without_notify_socket_everything_is_a_no_op():
    n = Notifier({})
    assert not n.enabled
    assert not n.ready() and not n.watchdog(10**9) and n.errors == 0


def test_vanished_systemd_is_counted_not_raised(tmp_path):
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert not n.ready()
    assert n.errors == 1
