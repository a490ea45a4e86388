"""The daemon shell in-process, with a fake fusion engine: ingest, publish, leases, status, reload."""

import asyncio
import json
import subprocess
import sys

import msgpack
import pytest

from fusiond.protocol.codec import decode, encode
from fusiond.protocol.messages import Dmp, Imu, Pos, Sub, Unsub
from fusiond.protocol.messages import Pose as PoseMsg


def imu(seq, dev=0):
    return encode(Imu(dev, seq, 1_000_000 + 5_000 * seq, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)))


def addr_of(text):
    host, port = text.rsplit(":", 1)
    return host, int(port)


def test_daemon_modules_do_not_import_torch():
    code = ("import sys, fusiond.service.daemon, fusiond.service.cli, fusiond.service.status_cli, "
            "fusiond.core.fusion, fusiond.core.cells; print(sorted(m for m in sys.modules if m.split('.')[0] == 'torch'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_subscriber_gets_ack_then_one_pose_per_imu_sample(tmp_path, run, svc):
    async def body():
        d = await svc.start_daemon(svc.loopback_config(tmp_path))
        loop = asyncio.get_running_loop()
        ingest, publish = addr_of(d.status_document()["ingest"]), addr_of(d.status_document()["publish"])
        client, sensor = svc.udp_client(), svc.udp_client()
        try:
            await loop.sock_sendto(client, encode(Sub(None, seq=7)), publish)
            ack = decode(await svc.recv(client))
            assert ack.lease_s == 5 and ack.seq == 7
            for k in range(5):
                await loop.sock_sendto(sensor, imu(k), ingest)
            await loop.sock_sendto(sensor, encode(Dmp(0, 0, 1_000_000, (1.0, 0.0, 0.0, 0.0))), ingest)
            poses = [decode(await svc.recv(client)) for _ in range(5)]
            assert all(type(p) is PoseMsg for p in poses)
            assert [p.imu_seq for p in poses] == [0, 1, 2, 3, 4]
            assert [p.seq for p in poses] == [0, 1, 2, 3, 4]  # per-dev pose seq
            assert [p.p[0] for p in poses] == [0.0, 1.0, 2.0, 3.0, 4.0]
            assert all(p.lat >= 0 for p in poses)
            doc = d.status_document()
            assert doc["ticks"] == 5 and doc["published"] == 5 and doc["subscribers"] == 1
            assert doc["sources"]["imu"]["packets"] == 5 and doc["sources"]["dmp"]["packets"] == 1
            assert doc["tick_latency_us"]["n"] == 5
        finally:
            client.close(), sensor.close()
            await d.shutdown()

    run(body())


def test_dev_filter_and_unsub(tmp_path, run, svc):
    async def body():
        d = await svc.start_daemon(svc.loopback_config(tmp_path))
        loop = asyncio.get_running_loop()
        ingest, publish = addr_of(d.status_document()["ingest"]), addr_of(d.status_document()["publish"])
        client, sensor = svc.udp_client(), svc.udp_client()
        try:
            await loop.sock_sendto(client, encode(Sub(1)), publish)
            await svc.recv(client)
            await loop.sock_sendto(sensor, imu(0, dev=0), ingest)
            await loop.sock_sendto(sensor, imu(0, dev=1), ingest)
            assert decode(await svc.recv(client)).dev == 1
            await loop.sock_sendto(client, encode(Unsub()), publish)
            await svc.settle(d, lambda: len(d.leases) == 0)
            await loop.sock_sendto(sensor, imu(1, dev=1), ingest)
            await svc.settle(d, lambda: d.ticks == 3)
            assert d.published == 1
        finally:
            client.close(), sensor.close()
            await d.shutdown()

    run(body())


def test_bad_and_unlisted_datagrams_are_counted_and_never_reach_the_core(tmp_path, run, svc):
    async def body():
        fusion = svc.FakeFusion()
        cfg = svc.loopback_config(tmp_path, ingest={"allow": {"imu": ["127.0.0.1"], "pos": ["10.9.9.9"]}})
        d = await svc.start_daemon(cfg, fusion)
        loop = asyncio.get_running_loop()
        ingest = addr_of(d.status_document()["ingest"])
        sensor = svc.udp_client()
        try:
            await loop.sock_sendto(sensor, b"\xc1garbage", ingest)
            await loop.sock_sendto(sensor, msgpack.packb({"v": 1, "t": "imu", "dev": 0}), ingest)
            await loop.sock_sendto(sensor, encode(Pos(0, 0, 1, (0.0, 0.0, 5000.0))), ingest)  # outside workspace
            await loop.sock_sendto(sensor, encode(Pos(0, 1, 1, (0.0, 0.0, 0.0))), ingest)  # pos not from here
            await loop.sock_sendto(sensor, encode(Sub(None)), ingest)  # a client message at the ingest port
            await loop.sock_sendto(sensor, imu(0), ingest)
            await svc.settle(d, lambda: d.ticks == 1)
            r = d.status_document()["rejected"]
            assert r["bad_msgpack"] == 1 and r["missing_key"] == 1 and r["out_of_range"] == 1
            assert r["not_allowed"] == 1 and r["wrong_port"] == 1
            assert [type(m) for m, _ in fusion.seen] == [Imu]
            assert fusion.settles == 1  # deferred fix work is run after the one datagram the core took
        finally:
            sensor.close()
            await d.shutdown()

    run(body())


def test_subscriptions_from_outside_the_client_networks_are_refused(tmp_path, run, svc):
    async def body():
        d = await svc.start_daemon(svc.loopback_config(tmp_path, publish={"clients": ["10.0.0.0/8"]}))
        loop = asyncio.get_running_loop()
        client = svc.udp_client()
        try:
            await loop.sock_sendto(client, encode(Sub(None)), addr_of(d.status_document()["publish"]))
            await svc.settle(d, lambda: d.rejected["not_allowed"] == 1)
            assert len(d.leases) == 0
        finally:
            client.close()
            await d.shutdown()

    run(body())


def test_subscriber_cap_refuses_the_extra_client(tmp_path, run, svc):
    async def body():
        d = await svc.start_daemon(svc.loopback_config(tmp_path, publish={"max_subscribers": 1}))
        loop = asyncio.get_running_loop()
        publish = addr_of(d.status_document()["publish"])
        a, b = svc.udp_client(), svc.udp_client()
        try:
            await loop.sock_sendto(a, encode(Sub(None)), publish)
            await svc.recv(a)
            await loop.sock_sendto(b, encode(Sub(None)), publish)
            await svc.settle(d, lambda: d.rejected["too_many_subscribers"] == 1)
            assert len(d.leases) == 1
        finally:
            a.close(), b.close()
            await d.shutdown()

    run(body())


def test_vanished_subscriber_does_not_stop_the_others(tmp_path, run, svc):
    async def body():
        cfg = svc.loopback_config(tmp_path)
        d = await svc.start_daemon(cfg)
        loop = asyncio.get_running_loop()
        ingest, publish = addr_of(d.status_document()["ingest"]), addr_of(d.status_document()["publish"])
        gone, alive, sensor = svc.udp_client(), svc.udp_client(), svc.udp_client()
        try:
            for c in (gone, alive):
                await loop.sock_sendto(c, encode(Sub(None)), publish)
                await svc.recv(c)
            gone.close()  # ICMP port unreachable from now on
            for k in range(20):
                await loop.sock_sendto(sensor, imu(k), ingest)
            got = [decode(await svc.recv(alive)).imu_seq for _ in range(20)]
            assert got == list(range(20))
            assert d.ticks == 20
        finally:
            alive.close(), sensor.close()
            await d.shutdown()

    run(body())


def test_static_destination_receives_poses_without_subscribing(tmp_path, run, svc):
    async def body():
        listener = svc.udp_client()
        port = listener.getsockname()[1]
        d = await svc.start_daemon(svc.loopback_config(tmp_path, publish={"static": [f"127.0.0.1:{port}"]}))
        loop = asyncio.get_running_loop()
        sensor = svc.udp_client()
        try:
            await loop.sock_sendto(sensor, imu(3), addr_of(d.status_document()["ingest"]))
            assert decode(await svc.recv(listener)).imu_seq == 3
        finally:
            listener.close(), sensor.close()
            await d.shutdown()

    run(body())


@pytest.mark.parametrize("batch_max", [1, 8])
def test_core_error_is_counted_and_other_styluses_keep_going(tmp_path, run, svc, batch_max):
    import socket

    async def body():
        fusion = svc.FakeFusion(fail_on_dev=1)
        d = await svc.start_daemon(svc.loopback_config(tmp_path, ingest={"batch_max": batch_max}), fusion)
        ingest = addr_of(d.status_document()["ingest"])
        sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sensor.sendto(imu(0, dev=1), ingest)  # both wait in the kernel: one batch when batch_max > 1
            sensor.sendto(imu(0, dev=0), ingest)
            await svc.settle(d, lambda: d.ticks == 1)
            assert d.rejected["core_error"] == 1
            assert fusion.batches == ([] if batch_max == 1 else [2])
        finally:
            sensor.close()
            await d.shutdown()

    run(body())


def test_status_socket_answers_one_json_document_with_the_protocol_keys(tmp_path, run, svc):
    async def body():
        d = await svc.start_daemon(svc.loopback_config(tmp_path))
        path = d.status_path
        try:
            docs = []
            for greeting in (b"", b"status\n"):
                reader, writer = await asyncio.open_unix_connection(path)
                if greeting:
                    writer.write(greeting)
                    await writer.drain()
                raw = await asyncio.wait_for(reader.read(), 2.0)  # until the daemon closes
                writer.close()
                docs.append(json.loads(raw))
            for doc in docs:
                assert {"state", "uptime_s", "ticks", "published", "subscribers", "sources", "rejected",
                        "tick_latency_us", "model", "styluses"} <= set(doc)
                assert set(doc["sources"]) == {"imu", "dmp", "pos"}
                assert {"packets", "rate_hz", "last_age_ms"} <= set(doc["sources"]["imu"])
                assert {"p50", "p99", "max"} <= set(doc["tick_latency_us"])
                assert doc["model"] == svc.MODEL
                assert doc["state"] == "initializing"
        finally:
            await d.shutdown()
        assert not (tmp_path / "status.sock").exists()

    run(body())


def test_second_daemon_on_the_same_status_socket_refuses_to_start(tmp_path, run, svc):
    from fusiond.service.engine import StartupError

    async def body():
        d = await svc.start_daemon(svc.loopback_config(tmp_path))
        try:
            try:
                await svc.start_daemon(svc.loopback_config(tmp_path))
            except StartupError as exc:
                assert "another fusiond" in str(exc)
            else:
                raise AssertionError("second daemon started")
        finally:
            await d.shutdown()

    run(body())


def test_sighup_reload_applies_allowlists_and_reports_what_needs_a_restart(tmp_path, run, svc, caplog):
    from fusiond.service.config_load import parse_config

    async def body():
        cfg = svc.loopback_config(tmp_path)
        new = parse_config({**{"ingest": {"listen": "127.0.0.1:1", "allow": {"imu": ["10.0.0.0/8"]}},
                               "publish": {"listen": "127.0.0.1:0", "max_subscribers": 3}},
                            "status": {"socket": str(tmp_path / "status.sock")}}, "test.toml")
        d = await svc.start_daemon(cfg, reload_config=lambda: new)
        try:
            with caplog.at_level("INFO", logger="fusiond"):
                d.reload()
            assert d.policy.may_send("imu", "10.1.2.3") and not d.policy.may_send("imu", "127.0.0.1")
            assert d.leases.max_subscribers == 3
            assert d.cfg.ingest.listen == "127.0.0.1:0"  # not applied live
            assert "needs a restart: ingest.listen" in caplog.text
        finally:
            await d.shutdown()

    run(body())


def test_reload_with_a_bad_file_keeps_the_running_config(tmp_path, run, svc, caplog):
    from fusiond.validate import ConfigError

    def bad():
        raise ConfigError("test.toml", "publish.max_subscribers", "must be >= 1, got 0")

    async def body():
        d = await svc.start_daemon(svc.loopback_config(tmp_path), reload_config=bad)
        try:
            with caplog.at_level("ERROR", logger="fusiond"):
                d.reload()
            assert d.leases.max_subscribers == 16
            assert "publish.max_subscribers" in caplog.text
        finally:
            await d.shutdown()

    run(body())


class _FlakySocket:
    """sendto raising a queue of errors first (what a vanished client or a full buffer looks like)."""

    def __init__(self, errors):
        self.errors = list(errors)
        self.sent = []

    def sendto(self, data, addr):
        if self.errors:
            raise self.errors.pop(0)
        self.sent.append(addr)


def test_send_errors_are_counted_and_dropped_and_refused_is_retried_once(tmp_path, svc):
    from fusiond.service.daemon import Daemon

    d = Daemon(svc.loopback_config(tmp_path), engine_factory=lambda c: (svc.FakeFusion(), svc.MODEL), env={})
    s = _FlakySocket([ConnectionRefusedError(111, "refused")])
    assert d._sendto(s, b"x", ("127.0.0.1", 1)) == 1 and s.sent == [("127.0.0.1", 1)]
    s = _FlakySocket([BlockingIOError(11, "again"), OSError(105, "No buffer space")])
    assert d._sendto(s, b"x", ("127.0.0.1", 1)) == 0
    assert d._sendto(s, b"x", ("127.0.0.1", 1)) == 0
    assert d._sendto(s, b"x", ("127.0.0.1", 1)) == 1
    assert d.send_errors == {"refused": 1, "would_block": 1, "enobufs": 1}


def test_taken_port_is_a_startup_error_naming_the_address(tmp_path, run, svc):
    import socket

    from fusiond.service.engine import StartupError

    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    port = taken.getsockname()[1]

    async def body():
        try:
            await svc.start_daemon(svc.loopback_config(tmp_path, ingest={"listen": f"127.0.0.1:{port}"}))
        except StartupError as exc:
            assert exc.code == 1 and f"127.0.0.1:{port}" in str(exc)
        else:
            raise AssertionError("started on a taken port")

    try:
        run(body())
    finally:
        taken.close()
    assert not (tmp_path / "status.sock").exists()


def test_open_ingest_without_allowlist_warns_at_start(tmp_path, run, svc, caplog):
    async def body():
        with caplog.at_level("WARNING", logger="fusiond"):
            d = await svc.start_daemon(svc.loopback_config(tmp_path, ingest={"listen": "0.0.0.0:0"}))
        await d.shutdown()

    run(body())
    assert "[ingest.allow] is not set" in caplog.text


def test_missing_uvloop_falls_back_to_asyncio_with_one_log_line(monkeypatch, caplog):
    from fusiond.service import daemon

    monkeypatch.setitem(sys.modules, "uvloop", None)  # import uvloop now raises ImportError
    with caplog.at_level("INFO", logger="fusiond"):
        assert daemon.new_event_loop_factory() is None
    assert caplog.text.count("uvloop is not installed") == 1


def test_waiting_datagrams_are_taken_as_one_core_batch_and_all_published(tmp_path, run, svc):
    import socket

    async def body():
        fusion = svc.FakeFusion()
        d = await svc.start_daemon(svc.loopback_config(tmp_path, ingest={"batch_max": 8}), fusion)
        loop = asyncio.get_running_loop()
        ingest, publish = addr_of(d.status_document()["ingest"]), addr_of(d.status_document()["publish"])
        client = svc.udp_client()
        sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            await loop.sock_sendto(client, encode(Sub(None)), publish)
            await svc.recv(client)
            for k in range(10):  # sent while the loop does not run: all wait in the kernel
                sensor.sendto(imu(k, dev=k % 2), ingest)
            await svc.settle(d, lambda: d.ticks == 10)
            assert fusion.batches == [8, 2]  # batch_max caps a batch
            assert d.status_document()["batches"] == {"count": 2, "datagrams": 10, "coalesced_wakeups": 0}
            got = sorted((p.dev, p.imu_seq) for p in [decode(await svc.recv(client)) for _ in range(10)])
            assert got == sorted((k % 2, k) for k in range(10))
        finally:
            client.close(), sensor.close()
            await d.shutdown()

    run(body())


def _rate_daemon(tmp_path, svc, periods: dict, config=None):
    """A daemon whose fake core reports the given IMU periods (us) per stylus, with 200 Hz cells."""
    from fusiond.service.daemon import Daemon

    class RateFusion(svc.FakeFusion):
        devs = sorted(periods)

        def imu_periods(self):
            return dict(periods)

    if config is not None:
        RateFusion.config = config
    model = dict(svc.MODEL, orientation={"name": "o", "sha256": "1", "imu_rate_hz": 200.0},
                 position={"name": "p", "sha256": "2", "imu_rate_hz": 200.0})
    d = Daemon(svc.loopback_config(tmp_path), engine_factory=lambda c: (RateFusion(), model), env={})
    d.fusion, d.model = RateFusion(), model
    return d


def test_stylus_streaming_at_another_rate_than_the_models_is_warned_once(tmp_path, svc, caplog):
    import logging

    d = _rate_daemon(tmp_path, svc, {0: 5000.0, 1: 1000.0})  # stylus 1 at 1 kHz; a core with no config: cells
    with caplog.at_level(logging.WARNING, logger="fusiond"):
        d._check_imu_rates()
        d._check_imu_rates()
    warned = [r for r in caplog.records if "1000 Hz" in r.getMessage()]
    assert len(warned) == 1 and "stylus 1" in warned[0].getMessage() and "200 Hz" in warned[0].getMessage()
    doc = d.status_document()
    assert len(doc["warnings"]) == 1 and "stylus 1" in doc["warnings"][0]
    from fusiond.service.status_cli import render

    assert "WARNING: stylus 1 sends IMU samples at 1000 Hz" in render(doc)


def test_the_filter_engine_is_not_warned_about_the_cells_rate(tmp_path, svc, caplog):
    """The filter integrates whatever period the stream has; only cells are trained for one rate."""
    import logging

    from fusiond.core.fusion import FusionConfig

    d = _rate_daemon(tmp_path, svc, {0: 1000.0}, FusionConfig())  # the default engine, no residual cells
    with caplog.at_level(logging.WARNING, logger="fusiond"):
        d._check_imu_rates()
    assert not [r for r in caplog.records if "Hz" in r.getMessage()]
    assert not d.status_document().get("warnings")


@pytest.mark.parametrize("kind", ["missing", "file"])
def test_status_socket_in_a_missing_directory_is_refused_naming_it_and_nothing_is_created(tmp_path, run, svc, kind):
    from fusiond.service.engine import StartupError

    parent = tmp_path / "no-such-dir"
    if kind == "file":
        parent.write_text("")
    cfg = svc.loopback_config(tmp_path, status={"socket": str(parent / "status.sock")})

    async def body():
        try:
            await svc.start_daemon(cfg)
        except StartupError as exc:
            assert exc.code == 2  # a configuration to fix: systemd does not restart it
            words = "does not exist" if kind == "missing" else "is not a directory"
            assert f"status socket's directory {parent} {words}" in str(exc)
        else:
            raise AssertionError("started with its status socket in a missing directory")

    run(body())
    assert (kind == "missing") == (not parent.exists())


@pytest.mark.parametrize("devs, warmed", [([], 1), ([0], 0)], ids=["no stylus yet", "a stylus seen"])
def test_the_core_is_warmed_up_once_after_start_up_unless_a_stylus_was_seen(tmp_path, run, svc, devs, warmed):
    class WarmFusion(svc.FakeFusion):
        def warm_up(self):
            self.warmed += 1
            return 7

    async def body():
        fusion = WarmFusion()
        fusion.warmed, fusion.devs = 0, devs  # devs: a stylus's datagram came before the warm-up was due
        d = await svc.start_daemon(svc.loopback_config(tmp_path), fusion=fusion)
        try:
            assert fusion.warmed == 0  # not in start-up: the status socket answers first
            await svc.settle(d, lambda: d._warm_handle is None)  # the warm-up's turn came
            await asyncio.sleep(0.1)
            assert fusion.warmed == warmed and fusion.seen == []  # once at most, and no datagram reached the core
        finally:
            await d.shutdown()

    run(body())
