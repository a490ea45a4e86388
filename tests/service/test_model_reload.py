"""SIGHUP loads a new model directory beside the running one; it takes over once warm, no tick lost."""

import asyncio

from fusiond.protocol import Imu, encode


def imu(seq, dev=0):
    return encode(Imu(dev, seq, 1_000_000 + 5_000 * seq, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)))


def _fakes(svc):
    class Fusion(svc.FakeFusion):
        def __init__(self, warm_after: int = 0, **kw):
            super().__init__(**kw)
            self.warm_after = warm_after

        @property
        def devs(self):
            return sorted({m.dev for m, _ in self.seen})

        def ingest(self, msg, arrival_us):
            poses = super().ingest(msg, arrival_us)
            return poses if len(self.seen) > self.warm_after else []  # a cold core: no pose for a while

    return Fusion


def test_sighup_model_takes_over_once_warm_and_every_tick_is_published(tmp_path, run, svc, caplog):
    from fusiond.service.daemon import Daemon

    Fusion = _fakes(svc)
    old, new = Fusion(), Fusion(warm_after=3)
    models = iter([(old, {"name": "old", "sha256": "a" * 64}), (new, {"name": "new", "sha256": "b" * 64})])

    async def body():
        d = Daemon(svc.loopback_config(tmp_path), engine_factory=lambda c: next(models), env={})
        await d.start()
        tx = svc.udp_client()
        try:
            addr = d.ingest_sock.getsockname()
            for s in range(5):
                tx.sendto(imu(s), addr)
            await svc.settle(d, lambda: d.ticks >= 5)
            with caplog.at_level("INFO", logger="fusiond"):
                d.reload()  # no config file: the same model directory, whose contents changed
                assert d.model["name"] == "old" and d._pending is not None
                for s in range(5, 12):
                    tx.sendto(imu(s), addr)
                    await svc.settle(d, lambda: d.ticks >= s + 1)
            assert d.model["name"] == "new" and d.fusion is new and d._pending is None
            doc = d.status_document()
            assert doc["model"]["sha256"] == "b" * 64 and doc["model_loaded_at"]
            assert d.ticks == 12  # every IMU datagram gave a pose: the old core published until the new was warm
            assert [m.seq for m, _ in new.seen][0] == 5  # the new core saw everything since the SIGHUP
            assert "now running, replacing old" in caplog.text
        finally:
            tx.close()
            await d.shutdown()

    run(body())


def test_sighup_model_that_fails_to_load_keeps_the_running_one(tmp_path, run, svc, caplog):
    from fusiond.service.daemon import Daemon, StartupError

    Fusion = _fakes(svc)
    calls = []

    def factory(cfg):
        calls.append(cfg)
        if len(calls) > 1:
            raise StartupError(3, "no orientation model sidecar at /x/orientation.json")
        return Fusion(), {"name": "old", "sha256": "a" * 64}

    async def body():
        d = Daemon(svc.loopback_config(tmp_path), engine_factory=factory, env={})
        await d.start()
        try:
            with caplog.at_level("ERROR", logger="fusiond"):
                d.reload()
            assert d.model["name"] == "old" and d._pending is None
            assert "not loaded, keeping old" in caplog.text
        finally:
            await d.shutdown()

    run(body())
