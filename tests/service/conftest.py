"""Shared helpers of the service tests: a fake fusion engine and an in-process daemon."""

from __future__ import annotations

import asyncio
import socket

import pytest

from fusiond.protocol.messages import Imu
from fusiond.service.config import DaemonConfig
from fusiond.service.config_load import parse_config
from fusiond.service.daemon import Daemon

try:
    from fusiond.core.fusion import PoseEstimate
except ImportError:  # the core is not there: the same fields
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class PoseEstimate:  # type: ignore[no-redef]
        dev: int
        imu_seq: int
        ts_us: int
        p: tuple
        q: tuple
        ypr: tuple
        m: int
        arrival_us: int


class FakeFusion:
    """One pose per Imu (p = (seq, 0, 0) mm), nothing for fixes; records what it saw."""

    def __init__(self, fail_on_dev: int | None = None) -> None:
        self.seen: list = []
        self.batches: list[int] = []
        self.fail_on_dev = fail_on_dev

    def ingest(self, msg, arrival_us: int):
        self.seen.append((msg, arrival_us))
        if msg.dev == self.fail_on_dev:
            raise RuntimeError("boom")
        if type(msg) is not Imu:
            return []
        return [PoseEstimate(msg.dev, msg.seq, msg.ts, (float(msg.seq), 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                             (0.0, 0.0, 0.0), 0, arrival_us)]

    def ingest_many(self, items):
        self.batches.append(len(items))
        return [pe for msg, t in items for pe in self.ingest(msg, t)]

    def settle(self) -> None:
        self.settles = getattr(self, "settles", 0) + 1

    def status(self, now_us: int) -> dict:
        devs = sorted({m.dev for m, _ in self.seen})
        return {"state": "tracking", "styluses": {str(d): {"state": "tracking", "ticks": 1} for d in devs}}


MODEL = {"name": "fake", "sha256": "0" * 64}


def loopback_config(tmp_path, **tables) -> DaemonConfig:
    # merging stale samples (overload) off unless a test asks: the tests send bursts of samples 5 ms apart
    # and no coalescing wait (the tests' datagrams come in bursts, their batches are asserted)
    base = {"ingest": {"listen": "127.0.0.1:0", "max_imu_age_ms": 0, "coalesce_us": 0},
            "publish": {"listen": "127.0.0.1:0"},
            "status": {"socket": str(tmp_path / "status.sock")}}
    for k, v in tables.items():
        base.setdefault(k, {}).update(v)
    return parse_config(base, "test.toml")


async def start_daemon(cfg: DaemonConfig, fusion=None, reload_config=None) -> Daemon:
    fusion = FakeFusion() if fusion is None else fusion
    d = Daemon(cfg, reload_config=reload_config, engine_factory=lambda c: (fusion, MODEL), env={})
    await d.start()
    return d


def udp_client(host: str = "127.0.0.1") -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    s.setblocking(False)
    return s


async def recv(sock: socket.socket, timeout: float = 2.0) -> bytes:
    return (await asyncio.wait_for(asyncio.get_running_loop().sock_recvfrom(sock, 2048), timeout))[0]


async def settle(d: Daemon, predicate, timeout: float = 2.0) -> None:
    """Let the loop run until ``predicate()`` holds (datagrams travel through the kernel)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not predicate():
        if loop.time() > end:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.005)


@pytest.fixture
def run():
    """Run a coroutine on a fresh event loop (the daemon's signal handlers need the main thread)."""
    return lambda coro: asyncio.run(coro)


@pytest.fixture
def svc():
    """The helpers above as one namespace (test modules cannot import conftest in importlib mode)."""
    import types

    return types.SimpleNamespace(FakeFusion=FakeFusion, PoseEstimate=PoseEstimate, MODEL=MODEL,
                                 loopback_config=loopback_config, start_daemon=start_daemon,
                                 udp_client=udp_client, recv=recv, settle=settle)
