"""SIGHUP loads a new model directory beside the running one; it takes over once warm, no tick lost."""

import asyncio

import pytest

from fusiond.protocol.codec import encode
from fusiond.protocol.messages import Imu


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

    mdir = tmp_path / "m"
    mdir.mkdir()
    (mdir / "orientation.json").write_text('{"v": 1}')

    async def body():
        d = Daemon(svc.loopback_config(tmp_path, model={"dir": str(mdir)}), engine_factory=lambda c: next(models),
                   env={})
        await d.start()
        tx = svc.udp_client()
        try:
            addr = d.ingest_sock.getsockname()
            for s in range(5):
                tx.sendto(imu(s), addr)
            await svc.settle(d, lambda: d.ticks >= 5)
            with caplog.at_level("INFO", logger="fusiond"):
                d.reload()  # no config file, the same directory, unchanged: nothing loaded
                await asyncio.sleep(0.05)
                assert d._pending is None
                (mdir / "orientation.json").write_text('{"v": 2}')
                d.reload()  # its contents changed
                await svc.settle(d, lambda: d._pending is not None)  # loaded in a worker thread
                assert d.model["name"] == "old"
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
    from fusiond.service.daemon import Daemon
    from fusiond.service.engine import StartupError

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
        d._model_fp = None  # as if the directory had changed
        try:
            with caplog.at_level("ERROR", logger="fusiond"):
                d.reload()
                await svc.settle(d, lambda: "not loaded" in caplog.text)
            assert d.model["name"] == "old" and d._pending is None
            assert "not loaded, keeping old" in caplog.text
        finally:
            await d.shutdown()

    run(body())


def _send_paced(session, t0_us, addr, stop_after_s=None):
    import socket as _s
    import time

    sensor = _s.socket(_s.AF_INET, _s.SOCK_DGRAM)
    start_us = time.time_ns() // 1000
    for dg in session:
        lag = (dg.arrival_us - t0_us + start_us - time.time_ns() // 1000) / 1e6
        if lag > 0:
            time.sleep(lag)
        sensor.sendto(dg.data, addr)
    sensor.close()


@pytest.mark.integration
def test_record_train_all_quick_sighup_and_the_new_models_publish(tmp_path):
    """Record a short simulated session through the live daemon, `train all --quick`, SIGHUP: the new cells run."""
    import shutil
    import signal
    import subprocess
    import sys
    import threading
    import time
    from pathlib import Path

    from fusiond.core.cells import load_cells
    from fusiond.protocol.codec import decode
    from fusiond.service.engine import model_info
    from fusiond.service.status_cli import query
    from fusiond.sim import simulate
    from helpers.live import PoseReceiver, addr_of, start_daemon, stop_all, wait_for

    pytest.importorskip("torch")
    root = Path(__file__).resolve().parents[2]
    shipped = tmp_path / "shipped"
    shutil.copytree(root / "models", shipped)
    conf = tmp_path / "fusiond.toml"
    conf.write_text(f'[fusion]\nestimator = "cascade"\n[model]\ndir = "{shipped}"\n[log]\nlevel = "info"\n')
    status = str(tmp_path / "status.sock")
    rec = tmp_path / "rig.mcap"

    # 1. record 12 s through the daemon
    proc, doc = start_daemon(["--config", str(conf), "--record", str(rec)], status, tmp_path,
                             stderr=subprocess.PIPE)
    try:
        sess = simulate(seed=2108, duration_s=12.0)
        _send_paced(sess.datagrams, sess.t0_us, addr_of(doc["ingest"]))
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        stop_all(proc)

    # 2. train all --quick on that recording
    new = tmp_path / "myrig"
    r = subprocess.run([sys.executable, "-m", "fusiond", "train", "all", "--data", str(rec), "--out", str(new),
                        "--quick", "--no-progress"], cwd=root, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    want = model_info(load_cells(new))["sha256"]

    # 3. a daemon on the shipped cells; SIGHUP with [model] dir = the new directory, mid-session
    proc, doc = start_daemon(["--config", str(conf)], status, tmp_path, stderr=subprocess.PIPE)
    receiver = None
    try:
        assert doc["model"]["sha256"] != want
        receiver = PoseReceiver(addr_of(doc["publish"]))
        receiver.start()
        wait_for(lambda: receiver.acks >= 1, 5, "ack")
        sess = simulate(seed=2109, duration_s=8.0)
        sender = threading.Thread(target=_send_paced, args=(sess.datagrams, sess.t0_us, addr_of(doc["ingest"])))
        sender.start()
        wait_for(lambda: len(receiver.poses) > 200, 20, "poses from the shipped cells")
        conf.write_text(conf.read_text().replace(str(shipped), str(new)))
        proc.send_signal(signal.SIGHUP)
        after = wait_for(lambda: (lambda d: d if d["model"]["sha256"] == want else None)(query(status)), 10,
                         "the new model running")
        n_switch = len(receiver.poses)
        sender.join(30)
        wait_for(lambda: query(status)["sources"]["imu"]["packets"] > 0, 5, "status")
        time.sleep(0.5)
        assert len(receiver.poses) > n_switch + 100  # poses from the new cells
        assert all(p.p is not None for p in receiver.poses[n_switch:])
        assert after["model_loaded_at"] > doc["model_loaded_at"]  # ISO UTC seconds; the SIGHUP came > 1 s later
        got = [p.imu_seq for p in receiver.poses if p.dev == 0]
        assert got == sorted(set(got)), "poses out of order or repeated across the switch"
        covered = {p.imu_seq - k for p in receiver.poses if p.dev == 0 for k in range(p.ov or 1)}  # merged ticks
        sent = sorted({decode(d.data).seq for d in sess.datagrams if d.stream == "imu"})
        missing = [q for q in sent if q >= got[0] and q not in covered]
        # Loading the new cells (ONNX sessions, ~0.3 s in a worker thread) can hold the loop up: the samples that
        # waited are merged (overload) into poses flagged ov, which cover them; none may go without a pose.  (43
        # and 44 of 1599 went uncovered before the cascade engine flagged the merges it bridges.)
        print(f"IMU ticks without a pose after the first one: {len(missing)} of {len(sent)}")
        assert not missing, f"{len(missing)} IMU ticks without a pose across the reload"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        err = proc.stderr.read()
        assert "now running, replacing" in err, err[-2000:]
    finally:
        stop_all(proc, receiver)
