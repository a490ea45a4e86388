"""The publish socket's return-address check: a forged sub earns its victim one small ack, nothing more."""

from __future__ import annotations

import asyncio
import os
import socket
import struct

import pytest

from fusiond.client import sub_datagram
from fusiond.protocol.codec import decode, encode
from fusiond.protocol.messages import Ack, Imu, Pose, Sub
from fusiond.service.cookies import ReturnCheck

VICTIM = "127.0.0.9"  # a loopback address nobody uses: the forged source (loopback not exempt here)


def imu(seq: int, dev: int = 0) -> bytes:
    return encode(Imu(dev, seq, 1_000_000 + 5000 * seq, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)))


def addr_of(text: str) -> tuple[str, int]:
    host, port = text.rsplit(":", 1)
    return host, int(port)


def spoofed_udp(payload: bytes, src: tuple[str, int], dst: tuple[str, int]) -> None:
    """Send ``payload`` as a UDP datagram whose IPv4 source is ``src`` (raw socket, needs root)."""
    udp = struct.pack("!HHHH", src[1], dst[1], 8 + len(payload), 0) + payload  # checksum 0: none (IPv4)
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 0, 0, 64, socket.IPPROTO_UDP, 0,
                     socket.inet_aton(src[0]), socket.inet_aton(dst[0]))  # length, id, checksum: kernel
    s = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
    try:
        s.sendto(ip + udp, (dst[0], 0))
    finally:
        s.close()


def drain(sock: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096))
        except BlockingIOError:
            return out


needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="forging a source address needs a raw socket (root)")


def _strict(svc, tmp_path, **publish):
    return svc.loopback_config(tmp_path, publish={"cookie_exempt_loopback": False, **publish})


@needs_root
@pytest.mark.parametrize("sub", [encode(Sub(None)), sub_datagram(None)], ids=["old-short-sub", "padded-sub"])
def test_forged_sub_sends_victim_nothing_beyond_one_ack_no_larger_than_the_sub(tmp_path, run, svc, sub):
    async def body():
        d = await svc.start_daemon(_strict(svc, tmp_path))
        ingest, publish = addr_of(d.status_document()["ingest"]), addr_of(d.status_document()["publish"])
        victim, sensor = svc.udp_client(VICTIM), svc.udp_client()
        try:
            for _ in range(3):
                spoofed_udp(sub, victim.getsockname(), publish)
            await svc.settle(d, lambda: d.subs_received == 3)
            for k in range(20):
                sensor.sendto(imu(k), ingest)
            await svc.settle(d, lambda: d.ticks == 20)
            await asyncio.sleep(0.05)
            got = drain(victim)
            assert len(d.leases) == 0 and d.published == 0
            assert all(len(g) <= len(sub) for g in got)  # never more bytes than were received
            assert all(type(decode(g)) is Ack and decode(g).lease_s == 0 for g in got)
            assert len(got) == (3 if len(sub) >= 40 else 0)  # a short (old-style) sub gets no answer at all
            assert d.status_document()["cookies"]["too_short"] == (0 if len(sub) >= 40 else 3)
        finally:
            victim.close(), sensor.close()
            await d.shutdown()

    run(body())


@needs_root
def test_forged_sub_streams_to_victim_when_the_check_is_off(tmp_path, run, svc):
    # the control: the same forgery against require_cookie = false amplifies (what the check prevents)
    async def body():
        d = await svc.start_daemon(_strict(svc, tmp_path, require_cookie=False))
        ingest, publish = addr_of(d.status_document()["ingest"]), addr_of(d.status_document()["publish"])
        victim, sensor = svc.udp_client(VICTIM), svc.udp_client()
        try:
            spoofed_udp(encode(Sub(None)), victim.getsockname(), publish)
            await svc.settle(d, lambda: len(d.leases) == 1)
            for k in range(20):
                sensor.sendto(imu(k), ingest)
            await svc.settle(d, lambda: d.published == 20)
            await asyncio.sleep(0.05)
            assert sum(type(decode(g)) is Pose for g in drain(victim)) == 20
        finally:
            victim.close(), sensor.close()
            await d.shutdown()

    run(body())


def test_client_gets_poses_after_echoing_the_cookie(tmp_path, run, svc):
    async def body():
        d = await svc.start_daemon(_strict(svc, tmp_path))
        loop = asyncio.get_running_loop()
        ingest, publish = addr_of(d.status_document()["ingest"]), addr_of(d.status_document()["publish"])
        client, sensor = svc.udp_client(VICTIM), svc.udp_client()
        try:
            await loop.sock_sendto(client, sub_datagram(None), publish)
            challenge = decode(await svc.recv(client))
            assert challenge.lease_s == 0 and len(challenge.ck) == 16 and len(d.leases) == 0
            sensor.sendto(imu(0), ingest)
            await svc.settle(d, lambda: d.ticks == 1)
            await loop.sock_sendto(client, sub_datagram(None, challenge.ck), publish)
            ack = decode(await svc.recv(client))
            assert ack.lease_s == 5 and ack.ck and len(d.leases) == 1
            for k in range(1, 6):
                sensor.sendto(imu(k), ingest)
            poses = [decode(await svc.recv(client)) for _ in range(5)]
            assert [p.imu_seq for p in poses] == [1, 2, 3, 4, 5]
            assert d.status_document()["cookies"]["validated"] == 1
        finally:
            client.close(), sensor.close()
            await d.shutdown()

    run(body())


def test_loopback_client_without_cookie_is_exempt_by_default(tmp_path, run, svc):
    async def body():
        d = await svc.start_daemon(svc.loopback_config(tmp_path))
        loop = asyncio.get_running_loop()
        publish = addr_of(d.status_document()["publish"])
        client = svc.udp_client()
        try:
            await loop.sock_sendto(client, encode(Sub(None, seq=3)), publish)
            ack = decode(await svc.recv(client))
            assert ack == Ack(5, None, 3) and len(d.leases) == 1  # the old exchange, byte for byte the old ack
        finally:
            client.close()
            await d.shutdown()

    run(body())


def test_cookie_is_accepted_in_its_window_and_the_next_then_expires():
    check = ReturnCheck(key=b"k" * 32, window_us=1_000_000)
    addr = ("10.0.0.7", 5000)
    ck = check.cookie(addr, 10_500_000)
    assert check.valid(addr, ck, 10_999_999) and check.valid(addr, ck, 11_900_000)
    assert not check.valid(addr, ck, 12_000_000)
    assert not check.valid(("10.0.0.7", 5001), ck, 10_500_000)  # bound to the port too
    assert not ReturnCheck(window_us=1_000_000).valid(addr, ck, 10_500_000)  # a restarted daemon's key


def test_unsub_without_the_cookie_does_not_end_the_lease_and_with_it_does(tmp_path, run, svc):
    from fusiond.protocol.messages import Unsub

    async def body():
        d = await svc.start_daemon(_strict(svc, tmp_path))
        loop = asyncio.get_running_loop()
        publish = addr_of(d.status_document()["publish"])
        client = svc.udp_client(VICTIM)
        try:
            await loop.sock_sendto(client, sub_datagram(None), publish)
            challenge = decode(await svc.recv(client))
            await loop.sock_sendto(client, sub_datagram(None, challenge.ck), publish)
            ack = decode(await svc.recv(client))
            assert ack.lease_s == 5 and len(d.leases) == 1
            # an unsub with the client's source address but no cookie (what a forger can send) is ignored ...
            await loop.sock_sendto(client, encode(Unsub()), publish)
            await loop.sock_sendto(client, encode(Unsub(ck=b"\0" * 16)), publish)
            await svc.settle(d, lambda: d.status_document()["cookies"]["unsub_refused"] == 2)
            assert len(d.leases) == 1
            # ... one echoing the daemon's cookie ends the lease at once
            await loop.sock_sendto(client, encode(Unsub(ck=ack.ck)), publish)
            await svc.settle(d, lambda: len(d.leases) == 0)
        finally:
            client.close()
            await d.shutdown()

    run(body())
