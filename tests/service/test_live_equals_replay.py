"""The live daemon (batching its core calls) and replay (the shared driver) give the same run.

A two-stylus session with malformed and wrong-port datagrams mixed in is sent to an in-process daemon in
bursts, so that several datagrams wait in the socket at once and go through ``Fusion.ingest_many`` as one batch;
the daemon records what it took and what it published.  Replaying the recording must give back every field of
every published pose, in the published order, every counter of the core's status and every rejection count.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest

from fusiond.core.fusion import Fusion, FusionConfig
from fusiond.core.poses import pose_message
from fusiond.protocol.codec import decode, encode
from fusiond.protocol.messages import Sub
from fusiond.recording import read_datagrams, read_metadata
from fusiond.replay import fusion_config_from_metadata, limits_from_metadata, replay_datagrams
from fusiond.sim import simulate

pytestmark = pytest.mark.integration


def test_live_batched_daemon_and_replay_agree_on_every_pose_field_and_every_status_counter(tmp_path, run, svc,
                                                                                            acc):
    rec_path = tmp_path / "live.mcap"
    session = simulate(seed=21, duration_s=1.5, styluses=2)
    items, injected = acc.interleave_malformed(acc.session_items(session), fraction=0.05, seed=3)
    sub = encode(Sub(None))  # valid, but not a sensor message: wrong_port on the ingest socket
    t_first = items[0].log_time_us
    bursts: list[list[bytes]] = [[]]
    for it in items:  # 10 ms of the session per burst: 4-8 datagrams of two styluses wait together
        if it.stream not in ("imu", "dmp", "pos"):
            continue
        k = (it.log_time_us - t_first) // 10_000
        while len(bursts) <= k:
            bursts.append([])
        bursts[k].append(it.data)
    bursts[len(bursts) // 2].append(sub)

    async def body():
        cfg = svc.loopback_config(tmp_path, ingest={"batch_max": 4}, record={"path": str(rec_path)})
        d = await svc.start_daemon(cfg, Fusion(FusionConfig(), None))
        loop = asyncio.get_running_loop()
        ingest = d.ingest_sock.getsockname()[:2]
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sent = 0
        try:
            t0 = loop.time()
            for k, burst in enumerate(bursts):
                for data in burst:  # sent while the loop does not run: they wait in the kernel together
                    tx.sendto(data, ingest)
                sent += len(burst)
                await asyncio.sleep(max(0.0, t0 + (k + 1) * 0.010 - loop.time()))
            await svc.settle(d, lambda: sum(d.sources[s].packets for s in ("imu", "dmp", "pos"))
                             + sum(d.rejected.values()) >= sent, timeout=5.0)
        finally:
            tx.close()
            await d.shutdown()
        return d

    d = run(body())
    assert d.batches > 0 and d.batched > d.batches  # the core was given batches, not only single datagrams
    published = [decode(r.data) for r in read_datagrams(rec_path, streams=["pose"])]
    assert len(published) == d.ticks > 100

    meta = read_metadata(rec_path)
    res = replay_datagrams(read_datagrams(rec_path), None, fusion_config_from_metadata(meta),
                           limits_from_metadata(meta))
    # every field of every pose, in the published order (seq per stylus, lat as it was sent)
    assert len(res.poses) == len(published)
    for i, (pe, live) in enumerate(zip(res.poses, published)):
        assert pose_message(pe, live.seq, live.lat) == live, f"pose {i}"
    # every counter of the core's status, at the same instant
    last = max(r.log_time_us for r in read_datagrams(rec_path, streams=["imu", "dmp", "pos"]))
    assert res.status == d.fusion.status(last)
    assert res.status["ticks"] > 100 and set(res.status["styluses"]) == {"0", "1"}
    # every rejection the daemon counted before the core is the replay's count
    assert res.rejected == {k: d.rejected[k] for k in res.rejected}
    assert res.rejected["wrong_port"] == 1
    assert {k: v for k, v in res.rejected.items() if k != "wrong_port"} == {k: v for k, v in injected.items()}
    assert all(v == 0 for k, v in d.rejected.items() if k not in res.rejected)


def test_the_clock_alignment_a_live_run_used_is_recorded_and_replayed(tmp_path, run, svc):
    from fusiond.core.clock import ClockConfig
    from fusiond.replay import clock_config_from_metadata, replay

    rec_path = tmp_path / "live.mcap"
    # not the defaults: replay must use these.  The datagrams go in bursts, far faster than real time, so the
    # drift estimate runs into its bound: a bound other than the default's moves every stamp
    clock = ClockConfig(window_s=2.0, ready_samples=40, jump_count=7, max_drift_ppm=500.0)
    session = simulate(seed=22, duration_s=1.2, styluses=1)

    async def body():
        cfg = svc.loopback_config(tmp_path, record={"path": str(rec_path)})
        d = await svc.start_daemon(cfg, Fusion(FusionConfig(), None, clock_config=clock))
        ingest = d.ingest_sock.getsockname()[:2]
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for k, dg in enumerate(session.datagrams):
                tx.sendto(dg.data, ingest)
                if k % 8 == 7:
                    await asyncio.sleep(0.002)
            await svc.settle(d, lambda: sum(d.sources[s].packets for s in ("imu", "dmp", "pos"))
                             + sum(d.rejected.values()) >= len(session.datagrams), timeout=5.0)
        finally:
            tx.close()
            await d.shutdown()
        return d

    run(body())
    meta = read_metadata(rec_path)
    assert clock_config_from_metadata(meta) == clock
    published = [decode(r.data) for r in read_datagrams(rec_path, streams=["pose"])]
    assert len(published) > 50
    res = replay(rec_path)  # the fusion config, the clock alignment and the limits from the recording
    assert [pose_message(pe, live.seq, live.lat) for pe, live in zip(res.poses, published)] == published
    assert len(res.poses) == len(published)
    # the recorded values matter: with the defaults the same recording gives other poses
    other = replay(rec_path, clock_config=ClockConfig())
    assert [(p.ts_us, p.p) for p in other.poses] != [(p.ts_us, p.p) for p in res.poses]


def test_coalesced_wakeups_take_dense_datagrams_together_and_replay_alike(tmp_path, run, svc, acc):
    rec_path = tmp_path / "coalesced.mcap"
    session = simulate(seed=22, duration_s=1.0, styluses=2)
    datas = [it.data for it in acc.session_items(session) if it.stream in ("imu", "dmp", "pos")]

    async def body():
        # 2 ms of coalescing against datagrams sent one by one about 1 ms apart: dense traffic
        cfg = svc.loopback_config(tmp_path, ingest={"batch_max": 8, "coalesce_us": 2000},
                                  record={"path": str(rec_path)})
        d = await svc.start_daemon(cfg, Fusion(FusionConfig(), None))
        ingest = d.ingest_sock.getsockname()[:2]

        def send() -> None:  # another thread, as a sensor is: it keeps sending while the loop waits
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            for data in datas:
                tx.sendto(data, ingest)
                time.sleep(0.001)
            tx.close()

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        try:
            await svc.settle(d, lambda: sum(d.sources[s].packets for s in ("imu", "dmp", "pos")) >= len(datas),
                             timeout=30.0)
        finally:
            sender.join(30)
            await d.shutdown()
        return d

    d = run(body())
    assert d.coalesced > 0 and d.batches > 0 and d.batched > d.batches
    assert d.status_document()["batches"]["coalesced_wakeups"] == d.coalesced
    published = [decode(r.data) for r in read_datagrams(rec_path, streams=["pose"])]
    assert len(published) == d.ticks > 100
    meta = read_metadata(rec_path)
    res = replay_datagrams(read_datagrams(rec_path), None, fusion_config_from_metadata(meta),
                           limits_from_metadata(meta))
    assert [pose_message(pe, live.seq, live.lat) for pe, live in zip(res.poses, published)] == published


def test_samples_merged_under_overload_are_recorded_as_given_and_replay_alike(tmp_path, run, svc, acc):
    rec_path = tmp_path / "merged.mcap"
    session = simulate(seed=23, duration_s=1.5, styluses=1)
    items = [it for it in acc.session_items(session) if it.stream in ("imu", "dmp", "pos")]
    t_first = items[0].log_time_us
    bursts: list[list[bytes]] = [[]]
    for it in items:  # 40 ms of the session per burst
        k = (it.log_time_us - t_first) // 40_000
        while len(bursts) <= k:
            bursts.append([])
        bursts[k].append(it.data)

    async def body():
        cfg = svc.loopback_config(tmp_path, ingest={"batch_max": 4, "max_imu_age_ms": 2},
                                  record={"path": str(rec_path)})
        d = await svc.start_daemon(cfg, Fusion(FusionConfig(), None))
        ingest = d.ingest_sock.getsockname()[:2]
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sent = 0
        try:
            for burst in bursts:
                for data in burst:
                    tx.sendto(data, ingest)
                sent += len(burst)
                time.sleep(0.006)  # the loop blocked: the burst waits in the kernel past max_imu_age_ms
                await asyncio.sleep(0.03)
            await svc.settle(d, lambda: d.recorder is None or d.ticks > 0, timeout=5.0)
            await asyncio.sleep(0.2)
        finally:
            tx.close()
            await d.shutdown()
        return d

    d = run(body())
    assert d.overload["merged_imu"] > 0  # the overload path ran
    imu = [decode(r.data) for r in read_datagrams(rec_path, streams=["imu"])]
    # each recorded IMU sample is what the core was given: a merged one as encoded, standing for its n samples
    assert any((m.n or 1) > 1 for m in imu)
    assert all(b.seq > a.seq for a, b in zip(imu, imu[1:]))
    published = [decode(r.data) for r in read_datagrams(rec_path, streams=["pose"])]
    meta = read_metadata(rec_path)
    res = replay_datagrams(read_datagrams(rec_path), None, fusion_config_from_metadata(meta),
                           limits_from_metadata(meta))
    assert len(published) == d.ticks > 20
    assert [pose_message(pe, live.seq, live.lat) for pe, live in zip(res.poses, published)] == published
