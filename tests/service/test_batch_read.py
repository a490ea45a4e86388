"""The ingest socket's batched read: recvmmsg (fusiond/service/_udp.c) gives what the recvmsg loop gives."""

from __future__ import annotations

import os
import select
import socket
import time

import pytest

from fusiond.protocol.limits import MAX_DATAGRAM
from fusiond.service import net
from fusiond.service.net import _bind_udp, batch_reader, recv_batch_py

needs_build = pytest.mark.skipif(net._udp is None, reason="fusiond.service._udp is not built")


def test_the_compiled_reader_is_built():
    """The venv of `make test` builds it on Linux; FUSIOND_PURE_PYTHON marks a deliberate pure run."""
    assert net._udp is not None or os.environ.get("FUSIOND_PURE_PYTHON")


def _until(read, n: int, got: list) -> list:
    """``read`` again until ``n`` datagrams are in ``got`` (loopback may deliver a little after the sendto)."""
    deadline = time.monotonic() + 10.0
    while len(got) < n and time.monotonic() < deadline:
        more = read(n - len(got))
        if not more:
            select.select([], [], [], 0.005)
        got += more
    return got


@pytest.fixture(params=["127.0.0.1:0", "[::1]:0"], ids=["ipv4", "ipv6"])
def pair(request):
    try:
        rx, _ = _bind_udp(request.param, 1 << 20)
    except OSError as exc:
        pytest.skip(f"cannot bind {request.param}: {exc}")
    tx = socket.socket(rx.family, socket.SOCK_DGRAM)
    yield rx, tx
    rx.close()
    tx.close()


def _send(tx, rx, payloads) -> None:
    for p in payloads:
        tx.sendto(p, rx.getsockname())
    select.select([rx], [], [], 10.0)


@needs_build
def test_compiled_batched_read_gives_the_datagrams_addresses_and_receive_times_of_the_recvmsg_loop(pair):
    rx, tx = pair
    read = batch_reader(rx)
    payloads = [bytes([i]) * (i + 1) for i in range(10)] + [b"z" * (MAX_DATAGRAM + 50)]  # the last one too long
    _send(tx, rx, payloads)
    t_sent = time.time_ns() // 1000
    first = read(4)  # compiled: at most 4 of the 11
    ref = recv_batch_py(rx, 4)  # the Python: at most the next 4
    assert 1 <= len(first) <= 4 and len(ref) <= 4
    both = _until(read, 11, first + ref)  # compiled: the rest
    assert [d for d, _, _ in both] == payloads[:10] + [payloads[10][: MAX_DATAGRAM + 1]]  # too long: seen as such
    me = (rx.getsockname()[0], tx.getsockname()[1])  # loopback, from the sender's port
    for _, addr, t in both:
        assert addr[:2] == me and type(addr) is tuple and len(addr) == (2 if rx.family == socket.AF_INET else 4)
        assert type(t) is int and abs(t - t_sent) < 5_000_000  # SO_TIMESTAMPNS: the epoch, us
    ts = [t for _, _, t in both]
    assert ts == sorted(ts)
    assert read(10) == [] and recv_batch_py(rx, 10) == []  # nothing waits: empty, no exception


@needs_build
def test_a_read_of_more_than_one_recvmmsg_takes_holds_them_all_in_order(pair):
    rx, tx = pair
    payloads = [i.to_bytes(2, "big") for i in range(150)]  # more than the 64 one call reads
    _send(tx, rx, payloads)
    got = _until(batch_reader(rx), 150, [])
    assert [d for d, _, _ in got] == payloads


@needs_build
def test_a_read_of_a_closed_socket_raises_oserror_as_recvmsg_does():
    rx, _ = _bind_udp("127.0.0.1:0", 1 << 16)
    read = batch_reader(rx)
    rx.close()
    with pytest.raises(OSError):
        read(4)
    with pytest.raises(OSError):
        recv_batch_py(rx, 4)
