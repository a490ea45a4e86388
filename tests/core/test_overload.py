"""Graceful overload in the core: stale IMU samples merged into one tick, and batching that changes nothing.

Seeds 2300+ (never trained on, not used by the benches).
"""

from __future__ import annotations

import numpy as np
import pytest

from fusiond.core.fusion import Fusion, FusionConfig
from fusiond.core.overload import merge_stale
from fusiond.protocol.codec import decode, encode
from fusiond.protocol.messages import Dmp, Imu
from fusiond.sim import SimConfig, simulate


class _NoCells:
    orientation = None
    position = None


def _items(sess):
    return [(decode(d.data), d.arrival_us) for d in sess.datagrams]


def _imu(dev, seq, period_us=1000):
    return Imu(dev, seq, 10_000_000 + period_us * seq, (0.1 * seq, 0.0, 9.8), (0.0, 0.01 * seq, 0.0), 7 + seq)


def test_a_burst_that_has_not_waited_is_left_alone_however_long_it_spans():
    items = [(_imu(0, k), 100_000 + k) for k in range(20)]  # 20 ms of samples, delivered at once by the link
    out, merged, dropped = merge_stale(items, 5_000, 101_000)  # taken 1 ms after they arrived; 5 ms allowed
    assert out is items and merged == dropped == 0


def test_one_stylus_behind_merges_every_stylus_samples_into_their_newest():
    old_dmp = (Dmp(0, 2, 10_002_000, (1.0, 0.0, 0.0, 0.0)), 50)
    dmp = (Dmp(0, 3, 10_004_000, (1.0, 0.0, 0.0, 0.0)), 100)
    items = [(_imu(0, k), k) for k in range(2)] + [old_dmp] + [(_imu(0, k), k) for k in range(2, 4)] + [dmp]
    items += [(_imu(0, k), k) for k in range(4, 12)]
    items += [(_imu(1, k), 9_000 + k) for k in range(3)]  # stylus 1 arrived 1 ms ago ...
    out, merged, dropped = merge_stale(items, 5_000, 10_000)  # ... but stylus 0's oldest waited 10 ms: the loop is behind
    assert merged == 11 + 2 and dropped == 1  # and only stylus 0's newest DMP orientation is kept
    assert out[0] == dmp  # fixes keep their place before the merged tick
    m, arrival = out[1]
    assert (m.dev, m.seq, m.ts, m.tx, m.n, arrival) == (0, 11, 10_011_000, 18, 12, 11)
    assert m.a == pytest.approx((0.1 * 5.5, 0.0, 9.8))  # the means over the span
    assert m.g == pytest.approx((0.0, 0.01 * 5.5, 0.0))
    (m1, arrival1), = out[2:]  # stylus 1's three samples as one too: the wakeup costs one tick per stylus
    assert (m1.dev, m1.seq, m1.n, arrival1) == (1, 2, 3, 9_002)
    # the merged sample goes on the wire (recordings) and comes back the same
    assert decode(encode(m)) == m


def test_merging_stops_at_a_seq_gap_and_counts_merged_samples_at_their_weight():
    first, merged, _ = merge_stale([(_imu(0, k), k) for k in range(8)], 2_000, 5_000)
    items = first + [(_imu(0, k), k) for k in (10, 11, 12)]  # 8, 9 lost
    out, merged, _ = merge_stale(items, 2_000, 5_000)
    assert [(m.seq, m.n) for m, _ in out] == [(7, 8), (12, 3)]
    assert merged == 2


def _truth(sess):
    import msgpack

    rows = [msgpack.unpackb(d.data) for d in sess.truth]
    return {r["imu_seq"]: np.array(r["p"]) for r in rows}


def test_merged_samples_run_as_one_tick_whose_pose_is_flagged_and_stays_on_the_track():
    sess = simulate(2300, 6.0, config=SimConfig(imu_rate_hz=1000))
    items = _items(sess)
    truth = _truth(sess)
    # from 3 s on, every 10th wakeup the daemon found 10 ms of the stylus's samples waiting
    t_over = items[0][1] + 3_000_000
    fed, pending, wakeups = [], [], 0
    for it in items:
        if it[1] < t_over:
            fed.append([it])
            continue
        pending.append(it)
        if type(it[0]) is Imu and sum(type(m) is Imu for m, _ in pending) == 10:
            fed.append(merge_stale(pending, 5_000, it[1] + 1_000)[0])  # taken 1 ms after the newest arrived
            pending, wakeups = [], wakeups + 1
    fusion = Fusion(FusionConfig(max_imu_rate_hz=1000.0, nominal_imu_rate_hz=1000.0), _NoCells())
    poses = []
    for group in fed:
        poses += fusion.ingest_many(group)
        fusion.settle()
    merged = [p for p in poses if p.merged]
    assert len(merged) >= wakeups - 5 and all(2 <= p.merged <= 14 for p in merged)  # a lost sample is absorbed
    st = fusion.status(0)["styluses"]["0"]
    assert st["merged"]["ticks"] == len(merged)
    assert 0 < st["merged"]["imu"] <= sum(p.merged - 1 for p in merged)  # ov also counts lost samples it absorbed
    assert st["reinitializations"] == 0
    err = np.array([np.linalg.norm(np.array(p.p) - truth[p.imu_seq]) for p in merged])
    before = np.array([np.linalg.norm(np.array(p.p) - truth[p.imu_seq]) for p in poses
                       if p.ts_us < t_over - 500_000 and p.ts_us > t_over - 2_500_000])
    # merged poses stay within a few tenths of a mm of the unmerged ones before (internal ticks of the means)
    assert np.mean(err) < 2.0 * np.mean(before)


def test_filter_gives_identical_poses_batched_and_one_by_one():
    sess = simulate(2301, 4.0, styluses=2)
    items = _items(sess)
    ref = Fusion(FusionConfig(), _NoCells())
    one = []
    for msg, arr in items:
        one += ref.ingest(msg, arr)
        ref.settle()
    for chunk in (3, 16):
        fusion = Fusion(FusionConfig(), _NoCells())
        got = []
        for k in range(0, len(items), chunk):
            got += fusion.ingest_many(items[k:k + chunk])
            fusion.settle()
        assert len(got) == len(one) > 500
        for dev in (0, 1):
            mine = [p for p in got if p.dev == dev]
            theirs = [p for p in one if p.dev == dev]
            assert mine == theirs  # every field, bit for bit


def test_a_merged_sample_cannot_stand_for_more_than_its_step_or_span_past_the_imu_timeout():
    sess = simulate(2302, 3.0)
    items = _items(sess)
    fusion = Fusion(FusionConfig(), _NoCells())
    for msg, arr in items:
        fusion.ingest(msg, arr)
        fusion.settle()
    last = max((m for m, _ in items if type(m) is Imu), key=lambda m: m.seq)
    t_arr = items[-1][1]
    tr = fusion.tracker(0)
    assert tr.state != "initializing"
    # claims 65535 samples but follows the previous one directly: a plain tick, counted as nothing merged
    nxt = Imu(0, last.seq + 1, last.ts + 5000, last.a, last.g, None, 65535)
    assert [p.merged for p in fusion.ingest(nxt, t_arr + 5000)] == [None]
    assert tr.counts["imu_merged"] == 0
    # a step past the IMU timeout (0.5 s at up to 1 kHz) re-initialises, whatever n says
    far = Imu(0, nxt.seq + 2000, nxt.ts + 2000 * 5000, last.a, last.g, None, 65535)
    before = tr.counts["reinitializations"]
    fusion.ingest(far, t_arr + 10_000)
    assert tr.counts["reinitializations"] == before + 1


def test_a_merged_sample_on_the_cascade_is_bridged_but_counted_as_merged_and_flagged(shipped_model_dir):
    # the cascade's cells step one period: it bridges the merged samples, and the pose still says what it stands for
    from fusiond.core.cells import load_cells

    sess = simulate(2302, 4.0)
    items = _items(sess)
    t_over = items[0][1] + 3_000_000
    fed, pending = [], []
    for it in items:
        if it[1] < t_over:
            fed.append([it])
            continue
        pending.append(it)
        if type(it[0]) is Imu and sum(type(m) is Imu for m, _ in pending) == 4:
            fed.append(merge_stale(pending, 5_000, it[1] + 10_000)[0])
            pending = []
    fusion = Fusion(FusionConfig(estimator="cascade"), load_cells(shipped_model_dir))
    poses = []
    for group in fed:
        poses += fusion.ingest_many(group)
        fusion.settle()
    merged = [p for p in poses if p.merged]
    assert merged and all(p.merged == 4 for p in merged)
    st = fusion.status(0)["styluses"]["0"]
    assert st["merged"]["ticks"] == len(merged)
    assert st["merged"]["imu"] == 3 * len(merged)
    # every IMU sample after the first pose is a pose or is covered by a merged one
    covered = {p.imu_seq - k for p in poses for k in range(p.merged or 1)}
    sent = [m.seq for m, _ in items if type(m) is Imu and m.seq >= poses[0].imu_seq]
    assert all(q in covered for q in sent)


def test_once_behind_the_loop_keeps_merging_while_samples_pile_up_whatever_their_age():
    fresh = [(_imu(0, k), 9_000 + k) for k in range(3)] + [(_imu(1, k), 9_500 + k) for k in range(1)]
    out, merged, _ = merge_stale(fresh, 5_000, 10_000)  # nothing waited 5 ms: left alone
    assert out is fresh and merged == 0
    out, merged, _ = merge_stale(fresh, 5_000, 10_000, behind=True)  # the last wakeup merged: stylus 0 piles up
    assert merged == 2 and [(m.dev, m.seq, m.n) for m, _ in out] == [(0, 2, 3), (1, 0, None)]
    one_each = [(_imu(0, 3), 9_900), (_imu(1, 1), 9_950)]
    out, merged, _ = merge_stale(one_each, 5_000, 10_000, behind=True)  # one sample each: caught up
    assert out is one_each and merged == 0
