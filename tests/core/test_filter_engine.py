"""Behaviours of the default engine, the physics-first filter, through the fusion core on simulated sessions.

Seeds 2200+ (never trained on, not used by the benches).  The sessions are short; every bound is a
behaviour (converges, is rejected, grows, shrinks), with the measured values in the comments.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusiond.core.fusion import Fusion, FusionConfig
from fusiond.metrics import interpolate_reference
from fusiond.protocol.codec import decode
from fusiond.protocol.messages import M_POS, Pos
from fusiond.sim import SimConfig, simulate


class _NoCells:
    """The filter engine needs no cells; the core is built with none."""

    orientation = None
    position = None


def _items(sess):
    return [(decode(d.data), d.arrival_us) for d in sess.datagrams]


def _run(items, config=FusionConfig()):
    fusion = Fusion(config, _NoCells())
    poses = []
    for msg, arr in items:
        poses += fusion.ingest(msg, arr)
        fusion.settle()
    return fusion, poses


def _truth(sess):
    import msgpack

    rows = [msgpack.unpackb(d.data) for d in sess.truth]
    return (np.array([r["ts"] for r in rows], dtype=np.int64), np.array([r["p"] for r in rows]),
            np.array([r["q"] for r in rows]))


def test_gyro_bias_converges_on_a_still_period():
    cfg = SimConfig().at_rest()
    sess = simulate(2200, 20.0, config=cfg)
    fusion, poses = _run(_items(sess))
    est = fusion.tracker(0).engine.est
    imu = sess.params[0]["imu"]
    # at rest the gyro reads its bias plus its g-sensitivity to the 1 g it feels: that is what it learns
    G = np.array(imu["gyro_G_rps_per_mps2"])
    f_rest = np.array(imu["accel_M"]) @ np.array([0.0, 0.0, 9.80665])
    want = np.array(imu["gyro_bias_rps"]) + G @ f_rest
    got = np.array(est.m[15:18])
    sd = np.sqrt(np.diag(est.P)[14:17])
    assert np.all(np.abs(got - want) < 4 * sd + np.radians(0.005)), (np.degrees(got), np.degrees(want))
    assert np.all(np.degrees(sd) < 0.01)  # started at 0.3 deg/s; measured ~0.002 deg/s after 20 s
    assert np.all(np.abs(np.degrees(got - want)) < 0.02)
    # and the accelerometer's error at this attitude is learned too: the still tip does not drift, and the
    # track is closer to it than the stereo fixes are (this rig's fixes: 0.17 / 0.44 / 0.72 mm sd)
    ts, tp, _ = _truth(sess)
    late = [p for p in poses if p.ts_us > ts[0] + 10_000_000]
    e = np.array([p.p for p in late]) - tp[0]
    fixes = np.array([m.p for m in (decode(d.data) for d in sess.datagrams if d.stream == "pos")
                      if m.p is not None])
    assert np.abs(e).mean() < 0.8 * np.abs(fixes - tp[0]).mean(), (np.abs(e).mean(), np.abs(fixes - tp[0]).mean())
    assert np.abs(e.mean(axis=0)).max() < 0.1  # no drift: measured 0.02 mm


@pytest.fixture(scope="module")
def moving():
    sess = simulate(2201, 12.0)
    return sess, _items(sess)


def test_outlier_fix_is_gated_counted_and_changes_no_pose(moving):
    sess, items = moving
    _, ref = _run(items)
    # a fix 25 mm off the track, claiming to be the visual controller's next frame, 6 s in
    k = next(i for i, (m, a) in enumerate(items) if type(m) is Pos and m.p is not None and a > items[0][1] + 6_000_000)
    good = items[k][0]
    bad = Pos(good.dev, (good.seq + 100_000) & 0xFFFFFFFF, good.ts + 1000, (good.p[0] + 25.0, good.p[1], good.p[2]), good.tx)
    fusion, poses = _run(items[:k + 1] + [(bad, items[k][1] + 10)] + items[k + 1:])
    st = fusion.status(poses[-1].ts_us)["styluses"]["0"]
    assert st["gated"]["pos"] == 1 and st["gated"]["resets"] == 0
    assert [(p.imu_seq, p.p, p.q, p.m, p.p_sigma_mm) for p in poses] == \
        [(p.imu_seq, p.p, p.q, p.m, p.p_sigma_mm) for p in ref]


def test_every_pose_carries_its_sigma_and_it_is_honest_in_vision(moving):
    sess, items = moving
    _, poses = _run(items)
    assert all(p.p_sigma_mm is not None and p.q_sigma_deg is not None for p in poses)
    ts, tp, tq = _truth(sess)
    late = [p for p in poses if p.ts_us > ts[0] + 3_000_000]
    P = np.array([p.p for p in late])
    rp, _, ok = interpolate_reference(ts, tp, tq, np.array([p.ts_us for p in late]))
    s = np.array([p.p_sigma_mm for p in late])
    inside = np.abs(P - rp)[ok] <= 2 * s[ok, None]
    assert 0.85 < inside.mean() < 0.995, inside.mean()  # measured 0.95


def _occluded(items, start_us, end_us):
    """The session with every stereo fix sampled in [start, end) sent as an occlusion (p nil)."""
    out = []
    t0 = None
    for msg, arr in items:
        if type(msg) is Pos:
            t0 = msg.ts if t0 is None else t0
            if start_us <= msg.ts - t0 < end_us and msg.p is not None:
                msg = dataclasses.replace(msg, p=None, e=None, n=0)
        out.append((msg, arr))
    return out


def test_sigma_grows_during_an_occlusion_and_shrinks_after_it(moving):
    sess, items = moving
    _, poses = _run(_occluded(items, 6_000_000, 7_500_000))
    t0 = poses[0].ts_us

    def sig(a_s, b_s):
        return float(np.median([p.p_sigma_mm for p in poses if a_s * 1e6 <= p.ts_us - t0 < b_s * 1e6]))

    before, into, after = sig(5.0, 5.9), sig(7.0, 7.3), sig(8.5, 9.5)
    assert into > 4 * before, (before, into)  # measured 0.2 -> 1.5 mm
    assert after < 2 * before and after < into / 3, (before, into, after)
    # and a pose flags the first fix after it
    first = next(p for p in poses if p.ts_us - t0 > 7.6e6 and p.m & M_POS)
    assert first.p_sigma_mm < into


class _ConstantResidual:
    """A residual cell that always predicts the same step (deg or mm)."""

    def __init__(self, value, m=4):
        self.m, self.n = m, 2
        self.value = np.asarray(value, dtype=np.float32)
        self.calls = 0

    def predict(self, windows):
        assert windows.shape[1:] == (self.m, 9)
        self.calls += 1
        return np.broadcast_to(self.value, (windows.shape[0], 3)).copy()


class _WithResidual:
    orientation = position = None

    def __init__(self, o, p):
        self.residual = (o, p)


def test_residual_cells_correct_every_tick_and_rewinds_reuse_the_stored_correction(moving):
    sess, items = moving
    items = items[: len(items) // 3]
    _, plain = _run(items)
    cells = _WithResidual(_ConstantResidual((0.0, 0.0, 0.0)), _ConstantResidual((0.001, 0.0, 0.0)))
    fusion = Fusion(FusionConfig(residual_cells=True), cells)
    poses = []
    for msg, arr in items:
        poses += fusion.ingest(msg, arr)
        fusion.settle()
    tr = fusion.tracker(0)
    ticks = tr.counts["ticks"]
    # one call of each cell per forward tick once the windows are full, none for the ticks a rewind re-ran
    assert ticks - 5 <= cells.residual[1].calls <= ticks
    assert tr.engine.tl.counts["rewound_ticks"] > cells.residual[1].calls  # the rewinds did not call them
    # every recent tick carries the cells' correction (radians, mm), stored for the rewinds to re-apply
    stored = [r for r in tr.engine.tl.res if r is not None]
    assert len(stored) > 100 and all(r == ((0.0, 0.0, 0.0), (pytest.approx(0.001), 0.0, 0.0)) for r in stored)
    # and it acts: a steady 1 um per tick east is a velocity the filter's state learns to cancel against the
    # fixes, so the track departs from the plain filter's, by no more than a fraction of a millimetre
    d = np.abs(np.array([p.p for p in poses]) - np.array([p.p for p in plain])).max()
    assert 1e-4 < d < 0.5, d


def test_residual_cells_missing_from_the_model_set_say_how_to_train_them():
    from fusiond.core.cells import ModelNotFoundError

    fusion = Fusion(FusionConfig(residual_cells=True), _NoCells())
    msg, arr = _items(simulate(2202, 0.5))[0]
    with pytest.raises(ModelNotFoundError, match="tools/train_residual.py"):
        fusion.ingest(msg, arr)


def test_an_early_occlusion_of_a_nearly_still_hand_stays_near_the_held_fix():
    # seed 6, lab timing: a 2 s occlusion 4.2 s in, the tip moving < 2 mm; the strapdown, its calibration
    # still settling, drifts ~70 mm; weighed against holding the fix (hold_blend_after_s) it stays close
    from fusiond.sim import lab_timing

    sess = simulate(seed=6, duration_s=8.0, config=lab_timing(SimConfig()))
    items = _items(sess)
    t_ref, p_ref, q_ref = _truth(sess)

    def occlusion_error(config):
        _, poses = _run(items, config)
        ts = np.array([p.ts_us for p in poses])
        P = np.array([p.p for p in poses])
        sel = (ts > ts[0] + 4_400_000) & (ts < ts[0] + 6_200_000)  # inside the occlusion
        ref, _, ok = interpolate_reference(t_ref, p_ref, q_ref, ts[sel])
        assert ok.all()
        ps = np.array([p.p_sigma_mm for p in poses])[sel]
        return np.abs(P[sel] - ref).mean(), np.abs(P[sel] - ref).max(axis=1), ps

    blend, blend_max, ps = occlusion_error(FusionConfig())
    drift, _, _ = occlusion_error(dataclasses.replace(FusionConfig(), hold_blend_after_s=0.0))
    assert drift > 10.0  # what the filter alone does here
    assert blend < 2.5 and blend < drift / 5  # measured 1.8 against 17.2 mm
    assert np.all(ps > 0) and np.mean(blend_max < 3 * ps + 1.0) > 0.9  # the blended sigma still covers the error


def test_warm_up_runs_a_throwaway_stylus_and_leaves_the_core_as_it_was():
    items = _items(simulate(2230, 3.0))
    _, cold = _run(items)
    fusion = Fusion(FusionConfig(), _NoCells())
    assert fusion.warm_up() > 50  # the synthetic still stylus was tracked (measured 99 poses in 0.5 s)
    assert fusion.devs == [] and fusion.events == []
    poses = []
    for msg, arr in items:
        poses += fusion.ingest(msg, arr)
        fusion.settle()
    assert poses == cold  # every field of every pose: a warmed-up core tracks as a cold one


def test_dmp_work_waits_for_its_batch_and_shares_a_rewind_batched_or_one_by_one():
    items = _items(simulate(2231, 4.0))
    cfg = dataclasses.replace(FusionConfig(), dmp_batch_ms=20.0)  # 4 IMU datagrams at 200 Hz
    fusion, ref = _run(items, cfg)
    tr = fusion.tracker(0)
    # every DMP datagram's work waited for a multiple of 4 IMU datagrams: far fewer rewinds than DMP fixes
    assert tr.counts["dmp_packets"] > 350
    assert tr.engine.tl.counts["rewinds"] < 0.75 * (tr.counts["dmp_packets"] + tr.counts["pos_packets"])
    _, unbatched = _run(items)
    assert len(unbatched) == len(ref) and [p.imu_seq for p in unbatched] == [p.imu_seq for p in ref]
    batched = Fusion(cfg, _NoCells())  # the daemon's batched ingest: the same poses
    got = []
    for k in range(0, len(items), 7):
        got += batched.ingest_many(items[k:k + 7])
        batched.settle()
    assert got == ref


def test_dmp_work_is_due_at_the_next_multiple_of_the_batch():
    from fusiond.protocol.messages import Dmp, Imu

    cfg = dataclasses.replace(FusionConfig(), dmp_batch_ms=20.0)
    fusion = Fusion(cfg, _NoCells())
    tr = fusion.tracker(0)
    t = 1 << 40
    for k in range(6):  # IMU datagrams 1..6
        fusion.ingest(Imu(0, k, t + 5000 * k, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0)), t + 5000 * k + 300)
        fusion.settle()
    fusion.ingest(Dmp(0, 0, t + 25_000, (1.0, 0.0, 0.0, 0.0)), t + 26_000)  # after the 6th IMU datagram
    assert [w.after for w in tr.work] == [7]  # runs once the 8th is in (k = 4)
    fusion.ingest(Imu(0, 6, t + 30_000, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0)), t + 30_300)
    fusion.settle()
    assert tr.counts["dmp_packets"] == 0 and len(tr.work) == 1
    fusion.ingest(Imu(0, 7, t + 35_000, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0)), t + 35_300)
    fusion.settle()
    assert tr.counts["dmp_packets"] == 1 and tr.work == []


@pytest.mark.parametrize("rewind_dmp", [False, True])
def test_a_fix_at_the_newest_tick_is_applied_there_with_the_poses_of_a_rewind(monkeypatch, rewind_dmp):
    from fusiond.core.timeline import Timeline

    items = _items(simulate(2240, 4.0))
    cfg = dataclasses.replace(FusionConfig(), rewind_dmp=rewind_dmp)
    fusion, direct = _run(items, cfg)
    tl = fusion.tracker(0).engine.tl
    monkeypatch.setattr(Timeline, "extend_newest", False)  # the reference: every fix in the past by a rewind
    ref_fusion, ref = _run(items, cfg)
    assert direct == ref and len(ref) > 700  # every field of every pose
    ref_tl = ref_fusion.tracker(0).engine.tl
    assert ref_tl.counts["at_newest"] == 0
    if rewind_dmp:
        return
    # the DMP fixes, filed at the newest tick (bridged back by the gyro), no longer re-run any tick
    dmp = fusion.tracker(0).counts["dmp_packets"]
    assert tl.counts["at_newest"] > 0.8 * dmp  # the rest: while initializing, or due together with a stereo fix
    assert tl.counts["rewinds"] + tl.counts["at_newest"] == ref_tl.counts["rewinds"]
    assert tl.counts["rewound_ticks"] < 0.5 * ref_tl.counts["rewound_ticks"]
    assert fusion.tracker(0).counts["rewinds_ori"] < 0.2 * dmp
