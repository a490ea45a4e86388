"""Behaviours of the fusion core with the cascade engine, driven with explicit times by analytic sessions and fake
physics cells (the filter engine's own behaviours are in test_filter_engine.py)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from fakes import Motion, fake_cells, merge, synth_session  # noqa: E402

from fusiond.core.fusion import Fusion, FusionConfig, PoseEstimate  # noqa: E402
from fusiond.protocol.messages import M_ORI, M_POS, Dmp, Imu, Pos  # noqa: E402

M = 4  # fake cells: m = n = 4 -> N = 7 samples


def run(fusion, items):
    poses = []
    for msg, arrival in items:
        poses += fusion.ingest(msg, arrival)
    return poses


def errors(sess, poses, dev=0):
    """Position error norm (mm) and absolute orientation error per axis (deg) against the truth."""
    tt = np.array([sess.imu_times[dev][p.imu_seq] for p in poses if p.dev == dev])
    P = np.array([p.p for p in poses if p.dev == dev])
    Y = np.array([p.ypr for p in poses if p.dev == dev])
    ep = np.linalg.norm(P - sess.truth_p(tt), axis=1)
    ey = Y - sess.truth_ypr(tt)
    ey[:, 0] = (ey[:, 0] + 180.0) % 360.0 - 180.0
    return ep, np.abs(ey)


def split_at(items, arrival_us):
    """Items arriving before ``arrival_us`` and the rest."""
    head = [it for it in items if it[1] < arrival_us]
    return head, items[len(head):]


def last_ts(items, kind):
    return [m for m, _ in items if type(m) is kind][-1]


def sender_ts(fusion, dev, source, t_local, ref_ts):
    """A sender-clock instant that the source's aligner maps to ``t_local`` (its offset is near constant)."""
    clk = getattr(fusion.tracker(dev), "clk_" + source)
    return int(t_local - (clk.to_local(ref_ts) - ref_ts))


def tracking_fusion(duration_s=2.0, config=FusionConfig.paper(), **kw):
    sess = synth_session(duration_s, **kw)
    fusion = Fusion(config, fake_cells(M, M))
    poses = run(fusion, sess.items)
    return sess, fusion, poses


# ----------------------------------------------------------------------------


def test_initializes_after_fix_orientation_and_full_window():
    sess = synth_session(1.0)
    fusion = Fusion(FusionConfig.paper(), fake_cells(M, M))
    imu = [it for it in sess.items if type(it[0]) is Imu]
    fixes = [it for it in sess.items if type(it[0]) is not Imu]
    # a full window of IMU alone: nothing published, still initializing
    assert run(fusion, imu[:20]) == []
    assert fusion.status(imu[19][1])["styluses"]["0"]["state"] == "initializing"
    # fixes (two stereo, several DMP) sampled around those IMU samples
    t_last = imu[19][1]
    early = [it for it in fixes if type(it[0]) is Dmp][:10] + [it for it in fixes if type(it[0]) is Pos][:2]
    for msg, arr in early:
        assert fusion.ingest(msg, min(arr, t_last)) == []
    assert fusion.cells.position.init_calls == 0
    poses = run(fusion, imu[20:22])
    assert len(poses) == 2
    first = poses[0]
    assert isinstance(first, PoseEstimate) and first.imu_seq == imu[20][0].seq
    assert first.m == M_POS | M_ORI  # the initial pose is set from the fixes
    assert fusion.cells.position.init_calls == 1
    assert fusion.cells.position.last_gamma.shape == (1, 2 * M - 1, 3)
    st = fusion.status(poses[-1].ts_us)["styluses"]["0"]
    assert st["state"] == "tracking" and st["initializations"] == 1


def test_only_imu_predicts_both_increments():
    sess, fusion, _ = tracking_fusion(1.0)
    tr = fusion.tracker(0)
    oc, pc = fusion.cells.orientation, fusion.cells.position
    p0, y0 = tr.engine.p.copy(), tr.engine.ypr.copy()
    o_calls, p_calls = oc.calls, pc.calls
    before = dict(tr.cases)
    last = last_ts(sess.items, Imu)
    a, g = Motion().imu((sess.imu_times[0][last.seq] - sess.t0_us) / 1e6 + 0.005)
    msg = Imu(0, last.seq + 1, last.ts + 5000, a, g, last.ts + 5200)
    # the increments the cells will produce for this tick, computed on copies of the windows
    (pose,) = fusion.ingest(msg, sess.items[-1][1] + 5000)
    assert (oc.calls, pc.calls) == (o_calls + 1, p_calls + 1)
    assert pose.m == 0
    assert tr.cases["imu_only"] == before["imu_only"] + 1
    dp = np.array(pose.p) - p0
    assert np.allclose(dp, tr.engine.aux.last(), atol=1e-5)  # pose = previous pose + position increment
    assert np.allclose(tr.engine.ypr - y0, tr.engine._dypr_last, atol=1e-9)  # and + orientation increment
    assert np.linalg.norm(dp) > 1e-4


def _fix_before_next_tick(sess, kind):
    """A session's items up to just before an IMU datagram, and that datagram."""
    items = sess.items
    k = max(i for i, (m, _) in enumerate(items) if type(m) is Imu and i < len(items) - 5)
    return items[:k], items[k]


@pytest.mark.parametrize("kinds", [("pos",), ("dmp",), ("pos", "dmp")])
def test_fix_for_this_tick_is_taken_and_the_other_increment_predicted(kinds):
    sess = synth_session(1.5)
    fusion = Fusion(FusionConfig.paper(), fake_cells(M, M))
    head, (imu, imu_arr) = _fix_before_next_tick(sess, kinds)
    run(fusion, head)
    tr = fusion.tracker(0)
    t_next = tr.t_last + int(round(tr.period))
    fix_p, fix_ypr = (1.0, 2.0, 30.0), (15.0, 3.0, -2.0)
    if "pos" in kinds:
        ref = last_ts(head, Pos).ts
        ts = sender_ts(fusion, 0, "pos", t_next, ref)
        fusion.ingest(Pos(0, 10_000, ts, fix_p, None), imu_arr - 10)
    if "dmp" in kinds:
        ref = last_ts(head, Dmp).ts
        ts = sender_ts(fusion, 0, "dmp", t_next, ref)
        from fusiond.core.poses import ypr_to_quat

        fusion.ingest(Dmp(0, 10_000, ts, ypr_to_quat(*fix_ypr), None), imu_arr - 5)
    oc, pc = fusion.cells.orientation, fusion.cells.position
    calls = (oc.calls, pc.calls)
    cases = dict(tr.cases)
    (pose,) = fusion.ingest(imu, imu_arr)
    took_p, took_o = "pos" in kinds, "dmp" in kinds
    assert bool(pose.m & M_POS) == took_p and bool(pose.m & M_ORI) == took_o
    assert oc.calls == calls[0] + (not took_o)  # orientation predicted unless its fix is taken
    assert pc.calls == calls[1] + (not took_p)  # position predicted unless its fix is taken
    if took_p:
        assert pose.p == pytest.approx(fix_p)
    if took_o:
        assert pose.ypr == pytest.approx(fix_ypr, abs=1e-9)
    case = {("pos",): "pos_fix", ("dmp",): "ori_fix", ("pos", "dmp"): "both"}[kinds]
    assert tr.cases[case] == cases[case] + 1


def test_late_vision_fix_reanchors_track():
    sess = synth_session(1.5)
    fusion = Fusion(FusionConfig.paper(), fake_cells(M, M))
    head, (imu, imu_arr) = _fix_before_next_tick(sess, ("pos",))
    run(fusion, head)
    tr = fusion.tracker(0)
    h = tr.engine.history
    # a fix for an instant 40 ms before the newest tick, 5 mm east of the track there
    t_f = tr.t_last - 40_000 + 1_234
    j = int(np.searchsorted(h.t[: h.n], t_f))
    alpha = (t_f - h.t[j - 1]) / (h.t[j] - h.t[j - 1])
    track = h.val[0, j - 1] + alpha * h.step[0, j]
    fix = track + np.array([5.0, 0.0, 0.0])
    later_before = h.val[0, j : h.n].copy()
    p_before = tr.engine.p.copy()
    ts = sender_ts(fusion, 0, "pos", t_f, last_ts(head, Pos).ts)
    rewinds = tr.counts["rewinds_pos"]
    assert fusion.ingest(Pos(0, 20_000, ts, tuple(fix), None), imu_arr - 10) == []
    assert tr.counts["rewinds_pos"] == rewinds + 1
    assert np.allclose(h.val[0, j : h.n] - later_before, [5.0, 0.0, 0.0], atol=0.05)  # increments re-applied
    assert np.allclose(tr.engine.p - p_before, [5.0, 0.0, 0.0], atol=0.05)
    (pose,) = fusion.ingest(imu, imu_arr)
    assert pose.m & M_POS  # the first pose after the rewind carries the fix
    (nxt,) = fusion.ingest(Imu(0, imu.seq + 1, imu.ts + 5000, imu.a, imu.g, imu.tx + 5000), imu_arr + 5000)
    assert not nxt.m & M_POS


def test_rewind_beats_applying_fixes_on_arrival():
    err = {}
    for rewind in (True, False):
        sess, fusion, poses = tracking_fusion(4.0, FusionConfig.paper(rewind=rewind), vision_latency_us=50_000)
        ep, _ = errors(sess, poses)
        err[rewind] = float(np.mean(ep[100:]))
    assert err[True] < 0.5 * err[False], err


def test_tracks_analytic_motion_within_tolerance():
    sess, fusion, poses = tracking_fusion(3.0)
    ep, eo = errors(sess, poses)
    assert len(poses) > 0.95 * 3.0 * 200
    assert np.median(ep) < 2.0 and np.max(ep[50:]) < 3.0, (np.median(ep), np.max(ep))
    assert np.max(eo[20:]) < 0.5, eo.max(0)
    st = fusion.status(poses[-1].ts_us)["styluses"]["0"]
    assert st["rewinds"]["pos"] > 40 and st["rewinds"]["ori"] > 200
    assert st["drops"]["fix_too_old"] == 0


def test_yaw_is_unwrapped_internally_and_wrapped_for_output():
    motion = Motion(ang0=(170.0, 5.0, 0.0), ang_amp=(30.0, 0.0, 0.0))  # crosses +-180
    sess, fusion, poses = tracking_fusion(3.0, motion=motion)
    yaw = np.array([p.ypr[0] for p in poses])
    assert yaw.min() >= -180.0 and yaw.max() < 180.0
    assert yaw.min() < -170 and yaw.max() > 170
    _, eo = errors(sess, poses)
    assert np.max(eo[20:, 0]) < 0.5
    q = np.array([p.q for p in poses])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)


def test_duplicate_imu_datagram_is_dropped():
    sess, fusion, poses = tracking_fusion(1.5, duplicate_imu=(150, 151, 200))
    seqs = [p.imu_seq for p in poses]
    assert len(seqs) == len(set(seqs))
    st = fusion.status(poses[-1].ts_us)["styluses"]["0"]
    assert st["drops"]["imu_duplicate"] == 3
    assert st["reinitializations"] == 0


def test_out_of_order_imu_sample_is_dropped_and_counted():
    sess = synth_session(1.0)
    fusion = Fusion(FusionConfig.paper(), fake_cells(M, M))
    poses = run(fusion, sess.items)
    last = last_ts(sess.items, Imu)
    old = Imu(0, last.seq - 3, last.ts - 15_000, last.a, last.g, last.tx - 15_000)
    assert fusion.ingest(old, sess.items[-1][1] + 100) == []
    st = fusion.status(poses[-1].ts_us)["styluses"]["0"]
    assert st["drops"]["imu_out_of_order"] == 1 and st["state"] == "tracking"


def test_out_of_order_fix_is_placed_by_sample_time():
    sess = synth_session(1.5)
    fusion = Fusion(FusionConfig.paper(), fake_cells(M, M))
    head, (imu, imu_arr) = _fix_before_next_tick(sess, ("pos",))
    run(fusion, head)
    tr = fusion.tracker(0)
    h = tr.engine.history
    ref = last_ts(head, Pos).ts
    t_new, t_old = tr.t_last - 20_000, tr.t_last - 70_000

    def track_at(t):
        j = int(np.searchsorted(h.t[: h.n], t))
        return h.val[0, j - 1] + (t - h.t[j - 1]) / (h.t[j] - h.t[j - 1]) * h.step[0, j], j

    new_fix = track_at(t_new)[0] + [2.0, 0, 0]
    fusion.ingest(Pos(0, 30_001, sender_ts(fusion, 0, "pos", t_new, ref), tuple(new_fix), None), imu_arr - 20)
    p_after_new = tr.engine.p.copy()
    old_track, j_old = track_at(t_old)
    j_new = track_at(t_new)[1]
    mid_before = h.val[0, j_old:j_new].copy()
    old_fix = old_track + [0, -3.0, 0]
    fusion.ingest(Pos(0, 30_000, sender_ts(fusion, 0, "pos", t_old, ref), tuple(old_fix), None), imu_arr - 10)
    assert np.allclose(tr.engine.p, p_after_new)  # the newer fix still rules the present
    assert np.allclose(h.val[0, j_old:j_new] - mid_before, [0, -3.0, 0], atol=0.05)  # placed at its own time
    assert tr.counts["rewinds_pos"] >= 2


def test_fix_older_than_history_is_dropped_and_counted():
    sess, fusion, poses = tracking_fusion(1.5)
    tr = fusion.tracker(0)
    ref = last_ts(sess.items, Pos).ts
    ts = sender_ts(fusion, 0, "pos", tr.t_last - 2_000_000, ref)
    p0 = tr.engine.p.copy()
    fusion.ingest(Pos(0, 40_000, ts, (0.0, 0.0, 0.0), None), sess.items[-1][1] + 1)
    assert tr.counts["fix_too_old"] == 1 and np.allclose(tr.engine.p, p0)


def test_vision_loss_turns_degraded_and_keeps_predicting():
    sess = synth_session(4.0, occlude=((1.5, 3.0),))
    fusion = Fusion(FusionConfig.paper(degraded_after_s=0.5), fake_cells(M, M))
    states = {}
    poses = []
    for msg, arr in sess.items:
        out = fusion.ingest(msg, arr)
        poses += out
        for p in out:
            states[p.imu_seq] = fusion.tracker(0).state
    seqs = sorted(states)
    t = {s: (sess.imu_times[0][s] - sess.t0_us) / 1e6 for s in seqs}
    assert all(states[s] == "tracking" for s in seqs if 0.5 < t[s] < 1.9)
    assert all(states[s] == "degraded" for s in seqs if 2.1 < t[s] < 3.0)
    assert all(states[s] == "tracking" for s in seqs if t[s] > 3.3)
    # a pose for every IMU sample after initialisation, degraded or not
    assert seqs == list(range(seqs[0], seqs[-1] + 1))
    st_mid = [s for s in seqs if 2.5 < t[s] < 2.6]
    assert st_mid
    assert fusion.tracker(0).counts["pos_nil"] >= 25


def test_vision_loss_is_reported_in_status():
    sess = synth_session(3.0, occlude=((1.5, 3.0),))
    fusion = Fusion(FusionConfig.paper(), fake_cells(M, M))
    poses = run(fusion, sess.items)
    st = fusion.status(poses[-1].ts_us)
    assert st["state"] == "degraded"
    s0 = st["styluses"]["0"]
    assert s0["degraded"] == ["vision"]
    assert s0["last_fix_age_ms"]["pos"] > 1000
    assert s0["last_fix_age_ms"]["dmp"] < 50


def test_a_stylus_whose_data_stopped_is_not_reported_tracking():
    sess, fusion, poses = tracking_fusion(2.0)
    end = poses[-1].ts_us
    st = fusion.status(end + 100_000)
    assert st["state"] == "tracking" and st["styluses"]["0"]["state"] == "tracking"
    st = fusion.status(end + 700_000)  # past imu_timeout_s (0.5 s) and degraded_after_s (0.5 s): every stream quiet
    s0 = st["styluses"]["0"]
    assert st["state"] == "degraded" and s0["state"] == "degraded"
    assert set(s0["degraded"]) == {"imu", "vision", "dmp"}
    assert s0["last_fix_age_ms"]["imu"] > 600
    assert fusion.tracker(0).state == "tracking"  # the track itself is untouched (its next datagram decides)


def test_two_styluses_do_not_affect_each_other():
    a = synth_session(2.0, dev=0)
    b = synth_session(2.0, dev=1, seed=5, motion=Motion(c=(10.0, -20.0, 30.0), freq=(0.9, 0.3, 0.6)),
                      duplicate_imu=(100,), drop_imu=tuple(range(200, 230)))
    alone = run(Fusion(FusionConfig.paper(), fake_cells(M, M)), a.items)
    fusion = Fusion(FusionConfig.paper(), fake_cells(M, M))
    both = run(fusion, merge(a, b))
    mine = [p for p in both if p.dev == 0]
    assert mine == alone
    assert fusion.status(0)["styluses"]["1"]["reinitializations"] == 1
    assert fusion.status(0)["styluses"]["0"]["reinitializations"] == 0


def test_ingest_many_batches_cells_and_matches_ingest():
    a = synth_session(1.5, dev=0)
    b = synth_session(1.5, dev=1, seed=3, motion=Motion(c=(5.0, 5.0, 20.0)))
    items = merge(a, b)
    ref = run(Fusion(FusionConfig.paper(), fake_cells(M, M)), items)
    cells = fake_cells(M, M)
    fusion = Fusion(FusionConfig.paper(), cells)
    got = []
    for k in range(0, len(items), 16):
        got += fusion.ingest_many(items[k:k + 16])
    for dev in (0, 1):
        mine = [p for p in got if p.dev == dev]
        theirs = [p for p in ref if p.dev == dev]
        assert [p.imu_seq for p in mine] == [p.imu_seq for p in theirs]
        assert np.allclose([p.p for p in mine], [p.p for p in theirs], atol=1e-4)
        assert np.allclose([p.ypr for p in mine], [p.ypr for p in theirs], atol=1e-6)
    assert max(cells.orientation.batch_sizes) == 2 and max(cells.position.batch_sizes) == 2


def test_short_imu_gap_is_bridged():
    sess, fusion, poses = tracking_fusion(2.0, drop_imu=(200, 201, 202))
    st = fusion.status(poses[-1].ts_us)["styluses"]["0"]
    assert st["reinitializations"] == 0
    assert st["drops"]["imu_missing"] == 3 and st["drops"]["imu_bridged"] == 3
    seqs = [p.imu_seq for p in poses]
    assert 201 not in seqs and 203 in seqs
    ep, _ = errors(sess, poses)
    assert np.max(ep[50:]) < 3.0


def test_long_imu_gap_reinitializes():
    sess, fusion, poses = tracking_fusion(3.0, drop_imu=tuple(range(250, 290)))
    st = fusion.status(poses[-1].ts_us)["styluses"]["0"]
    assert st["reinitializations"] == 1 and st["initializations"] == 2
    assert st["state"] == "tracking"
    seqs = [p.imu_seq for p in poses]
    after = [s for s in seqs if s >= 290]
    assert after and after[0] >= 290 + 2 * M - 2  # a new full window before the first pose
    ep, _ = errors(sess, poses)
    assert np.max(ep[-100:]) < 3.0


def test_imu_silence_reinitializes():
    sess = synth_session(2.0)
    fusion = Fusion(FusionConfig.paper(imu_timeout_s=0.3), fake_cells(M, M))
    poses = run(fusion, sess.items)
    last = last_ts(sess.items, Imu)
    fusion.ingest(Imu(0, last.seq + 1, last.ts + 5000, last.a, last.g, None), sess.items[-1][1] + 600_000)
    assert fusion.tracker(0).counts["reinitializations"] == 1
    assert fusion.tracker(0).state == "initializing"


@pytest.mark.parametrize("source", ["vision", "imu"])
def test_sender_clock_jump_keeps_tracking(source):
    jump = (1.5, 2_000_000)
    kw = {"vision_clock_jump": jump} if source == "vision" else {"imu_clock_jump": jump}
    sess, fusion, poses = tracking_fusion(4.0, **kw)
    st = fusion.status(poses[-1].ts_us)["styluses"]["0"]
    assert st["reinitializations"] == 0 and st["state"] == "tracking"
    clock = st["clock"]["pos" if source == "vision" else "imu"]
    assert clock["resets"] == 1
    seqs = [p.imu_seq for p in poses]
    assert seqs == list(range(seqs[0], seqs[-1] + 1))  # a pose for every IMU sample throughout
    ep, eo = errors(sess, poses)
    t = np.array([(sess.imu_times[0][s] - sess.t0_us) / 1e6 for s in seqs])
    assert np.max(ep[t > 2.5]) < 3.0  # within a second of the jump it tracks as well as before
    assert np.max(eo[t > 2.5]) < 0.5
    ts = np.array([p.ts_us for p in poses])
    assert np.all(np.diff(ts) > 0)


def test_pose_time_is_the_imu_sample_instant_on_the_daemon_clock():
    sess, fusion, poses = tracking_fusion(2.0)
    lag = np.array([p.ts_us - sess.imu_times[0][p.imu_seq] for p in poses])
    # the aligner maps to the sample instant plus the minimum tx -> arrival delay (~100 us here)
    assert np.all(np.abs(lag) < 1000)
    assert all(p.arrival_us >= p.ts_us - 1000 for p in poses)


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match="max_bridge_samples"):
        FusionConfig(max_bridge_samples=-1)
    with pytest.raises(ValueError, match="degraded_after_s"):
        FusionConfig(degraded_after_s=0)
    cfg = FusionConfig()
    assert FusionConfig(**cfg.to_dict()) == cfg
    assert dataclasses.is_dataclass(cfg)


def test_ingest_rejects_non_sensor_messages():
    from fusiond.protocol.messages import Sub

    with pytest.raises(TypeError, match="Imu, Dmp or Pos"):
        Fusion(FusionConfig.paper(), fake_cells(M, M)).ingest(Sub(None), 0)


def test_simulated_session_is_tracked_with_a_pose_per_imu_sample():
    import msgpack

    from fusiond.protocol.codec import decode
    from fusiond.protocol.messages import quat_to_ypr_deg
    from fusiond.sim import simulate

    sim = simulate(3, 6.0)
    truth = {}
    for d in sim.truth:
        r = msgpack.unpackb(d.data)
        truth[r["imu_seq"]] = r
    fusion = Fusion(FusionConfig.paper(), fake_cells(M, M))
    poses, imu_seqs = [], []
    for d in sim.datagrams:
        msg = decode(d.data)
        if type(msg) is Imu:
            imu_seqs.append(msg.seq)
        poses += fusion.ingest(msg, d.arrival_us)
    st = fusion.status(poses[-1].ts_us)["styluses"]["0"]
    assert st["state"] == "tracking" and st["reinitializations"] == 0
    got = [p.imu_seq for p in poses]
    first = imu_seqs.index(got[0])
    assert got == sorted(set(imu_seqs[first:]), key=imu_seqs[first:].index)  # one pose per distinct IMU sample
    assert st["rewinds"]["pos"] > 50 and st["rewinds"]["ori"] > 300
    # orientation follows the DMP (which sits within its mounting misalignment of the truth)
    ey = np.array([np.subtract(p.ypr, quat_to_ypr_deg(truth[p.imu_seq]["q"])) for p in poses])
    ey[:, 0] = (ey[:, 0] + 180.0) % 360.0 - 180.0
    assert np.percentile(np.abs(ey), 95) < 6.0
    # pose times are the true sampling instants up to the clock estimate
    dt = np.array([p.ts_us - truth[p.imu_seq]["ts"] for p in poses])
    assert np.percentile(np.abs(dt), 95) < 3000


# ----------------------------------------------------------------------------
# deferred fix work (FusionConfig.defer_fix_work, the default)


def run_settled(fusion, items):
    """One by one, settling after each datagram as the daemon (after publishing) and replay do."""
    poses = []
    for msg, arrival in items:
        poses += fusion.ingest(msg, arrival)
        fusion.settle()
    return poses


def test_stereo_refresh_runs_after_the_next_pose_not_inside_the_fix():
    sess = synth_session(2.0)
    cells = fake_cells(M, M)
    fusion = Fusion(FusionConfig(estimator="cascade"), cells)
    head, tail = split_at(sess.items, sess.items[len(sess.items) // 2][1])
    run_settled(fusion, head)
    tr = fusion.tracker(0)
    assert tr.state == "tracking"
    i = next(k for k, (m, _) in enumerate(tail) if type(m) is Pos and m.p is not None)
    run_settled(fusion, tail[:i])
    calls = cells.position.init_calls
    refreshes = tr.counts["refreshes"]
    assert fusion.ingest(*tail[i]) == []
    fusion.settle()
    assert tr.counts["rewinds_pos"] > 0 and tr.work  # the fix re-anchored the track; its refresh waits
    assert cells.position.init_calls == calls  # no cascade run inside the fix's ingest
    j = next(k for k in range(i + 1, len(tail)) if type(tail[k][0]) is Imu)
    for msg, arr in tail[i + 1:j]:
        fusion.ingest(msg, arr)
    (pose,) = fusion.ingest(*tail[j])  # the next tick's pose comes before the refresh
    assert cells.position.init_calls == calls
    fusion.settle()
    assert cells.position.init_calls == calls + 1 and tr.counts["refreshes"] == refreshes + 1
    assert not any(it.kind == "refresh" for it in tr.work)


def test_dmp_fix_is_applied_after_the_next_pose():
    sess, fusion, _ = tracking_fusion(1.0, config=FusionConfig(estimator="cascade"))
    tr = fusion.tracker(0)
    fusion.settle()
    last_dmp = last_ts(sess.items, Dmp)
    before = tr.counts["dmp_packets"]
    fusion.ingest(Dmp(0, last_dmp.seq + 1, last_dmp.ts + 10_000, last_dmp.q, None), sess.items[-1][1] + 100)
    assert tr.counts["dmp_packets"] == before  # held
    fusion.settle()
    assert tr.counts["dmp_packets"] == before  # still held: no IMU datagram since
    last = last_ts(sess.items, Imu)
    fusion.ingest(Imu(0, last.seq + 1, last.ts + 5000, last.a, last.g, None), sess.items[-1][1] + 5000)
    assert tr.counts["dmp_packets"] == before
    fusion.settle()
    assert tr.counts["dmp_packets"] == before + 1


@pytest.mark.parametrize("chunk", [3, 16])
def test_deferred_fix_work_gives_the_same_poses_batched_and_one_by_one(chunk):
    a = synth_session(1.5, dev=0)
    b = synth_session(1.5, dev=1, seed=3, motion=Motion(c=(5.0, 5.0, 20.0)))
    items = merge(a, b)
    ref = run_settled(Fusion(FusionConfig(estimator="cascade"), fake_cells(M, M)), items)
    fusion = Fusion(FusionConfig(estimator="cascade"), fake_cells(M, M))
    got = []
    for k in range(0, len(items), chunk):
        got += fusion.ingest_many(items[k:k + chunk])
        fusion.settle()
    assert sum(fusion.tracker(d).counts["refreshes"] for d in (0, 1)) > 10
    for dev in (0, 1):
        mine = [p for p in got if p.dev == dev]
        theirs = [p for p in ref if p.dev == dev]
        assert [p.imu_seq for p in mine] == [p.imu_seq for p in theirs]
        assert [p.m for p in mine] == [p.m for p in theirs]
        assert np.allclose([p.p for p in mine], [p.p for p in theirs], atol=1e-4)
        assert np.allclose([p.ypr for p in mine], [p.ypr for p in theirs], atol=1e-6)


def test_recordings_without_the_defer_key_replay_with_fix_work_on_arrival():
    import json

    from fusiond.replay import fusion_config_from_metadata

    old = {k: v for k, v in FusionConfig().to_dict().items() if k != "defer_fix_work"}
    assert fusion_config_from_metadata({"fusion_config": json.dumps(old)}).defer_fix_work is False
    assert fusion_config_from_metadata({"fusion_config": json.dumps(FusionConfig().to_dict())}).defer_fix_work is True


def test_imu_period_is_measured_on_the_sender_clock_while_the_clock_aligner_converges():
    """A 1 kHz stream whose first 15 datagrams waited in the socket while the daemon started
    and were read in one burst (seen live: the estimate said 250-700 us for ~1000 samples):
    the aligner's offset moves during the burst, the sender's sample clock does not, and
    the period must come from the latter."""
    fusion = Fusion(FusionConfig.paper(), fake_cells(M, M))
    t0, ts0 = 1_700_000_000_000_000, 5_000_000
    for k in range(60):
        arrival = t0 + 15_000 + 50 * k if k < 15 else t0 + 1000 * k + 200
        ts = ts0 + 1000 * k
        fusion.ingest(Imu(0, k, ts, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0), ts + 50), arrival)
    period = fusion.tracker(0).imu_period_us
    assert period == pytest.approx(1000.0, rel=0.01)


def test_cascade_with_shipped_cells_gives_the_same_poses_batched_and_one_by_one():
    """Batches of 2-40 datagrams holding e.g. [pos, imu, ..., pos, dmp], as a loaded daemon takes them: the work the first stereo fix
    deferred (the cascade's refresh) is due once the IMU tick is in, and must run before the second fix
    re-anchors, as it does one by one (live under overload, seen 1.46 mm apart before that was so)."""
    from fusiond.protocol.codec import decode
    from fusiond.core.cells import load_cells
    from fusiond.sim import simulate

    sess = simulate(seed=31, duration_s=4.0, styluses=1)
    items = [(decode(d.data), d.arrival_us)
             for d in sorted((d for d in sess.datagrams if d.stream in ("imu", "dmp", "pos")),
                             key=lambda d: d.arrival_us)]
    cells = load_cells(None)
    cfg = FusionConfig(estimator="cascade")
    from fusiond.core.overload import merge_stale

    # the batches an overloaded daemon forms: everything that waited 20-60 ms, its stale IMU samples merged
    rng = np.random.default_rng(4)
    batches, k = [], 0
    while k < len(items):
        end = items[k][1] + int(rng.integers(20_000, 60_000))
        j = k
        while j < len(items) and items[j][1] < end:
            j += 1
        batches.append(merge_stale(items[k:max(j, k + 1)], 5000, end)[0])
        k = max(j, k + 1)
    flat = [it for b in batches for it in b]
    def pos_after_imu(b) -> bool:
        kinds = [type(m).__name__ for m, _ in b]
        return "Imu" in kinds and "Pos" in kinds[kinds.index("Imu"):]

    assert any((m.n or 1) > 1 for m, _ in flat) and sum(map(pos_after_imu, batches)) > 5
    one_by_one = run_settled(Fusion(cfg, cells), flat)
    fusion = Fusion(cfg, cells)
    batched = []
    for b in batches:
        batched += fusion.ingest_many(b)
        fusion.settle()
    assert fusion.tracker(0).counts["refreshes"] > 20
    assert len(batched) == len(one_by_one) > 50 and batched == one_by_one  # every field of every pose


def _window_batches(items, window_us, one_round=True):
    """Batches of the items arriving within ``window_us`` of the batch's first; with ``one_round`` a batch also
    ends before a stylus's message that would follow its IMU datagram (so ingest_many takes its one-round path)."""
    batches, batch = [], []
    for item in items:
        if batch and (item[1] - batch[0][1] > window_us
                      or one_round and any(m.dev == item[0].dev and type(m) is Imu for m, _ in batch)):
            batches.append(batch)
            batch = []
        batch.append(item)
    return batches + [batch]


@pytest.mark.parametrize("window_us, one_round", [(2_000, True), (12_000, True), (12_000, False)])
def test_batches_give_the_filter_poses_of_one_by_one(window_us, one_round):
    # the usual live wakeups (one IMU datagram per stylus, last, after that stylus's fixes) take ingest_many's
    # one-round path, the others its rounds: the same poses as one by one, bit for bit
    a = synth_session(1.5, dev=0)
    b = synth_session(1.5, dev=1, seed=3, motion=Motion(c=(5.0, 5.0, 20.0)))
    items = merge(a, b)
    one = Fusion(FusionConfig(), None)
    ref = run_settled(one, items)
    fusion = Fusion(FusionConfig(), None)
    got, batches = [], _window_batches(items, window_us, one_round)
    for batch in batches:
        got += fusion.ingest_many(batch)
        fusion.settle()
    shapes = {(len({m.dev for m, _ in bt}) > 1, any(type(m) is not Imu for m, _ in bt[:-1])) for bt in batches}
    assert (True, False) in shapes or (True, True) in shapes  # two styluses in one batch
    if window_us > 2_000:
        assert (True, True) in shapes  # fixes before an IMU datagram in the same batch
    after = any(type(m) is Imu and any(n.dev == m.dev for n, _ in bt[k + 1:]) for bt in batches
                for k, (m, _) in enumerate(bt))
    assert after == (not one_round)  # a stylus's message after its IMU datagram: more than one round
    for dev in (0, 1):
        mine = [(p.imu_seq, p.ts_us, p.p, p.q, p.m) for p in got if p.dev == dev]
        assert mine == [(p.imu_seq, p.ts_us, p.p, p.q, p.m) for p in ref if p.dev == dev]
        assert fusion.tracker(dev).counts == one.tracker(dev).counts
