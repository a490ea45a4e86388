"""The physics-first estimator's math: Jacobians against finite differences, the covariance it starts from,
the gate, and the timeline's rewind (a late fix equals the same fix on time)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusiond.core import estimator as E
from fusiond.core import poses as Q
from fusiond.core.noise import NoiseModel
from fusiond.core.timeline import _TRIM_CHUNK, APPLIED, ORI, PENDING, POS, REJECTED, TOO_OLD, Timeline

F_B = (0.8, -1.2, 9.5)  # m/s^2, body
G_B = (1.0, -2.0, 3.0)  # rad/s, body


def _estimator(gate: float = 0.0) -> E.Estimator:
    rng = np.random.default_rng(1)
    est = E.Estimator(NoiseModel(), (1.0, -2.0, -90.0), 0.3, gate)
    est.start(Q.qexp(0.2, -0.3, 0.5), (1.0, 2.0, 20.0), (50.0, -30.0, 10.0), (0.5, -1.0, 9.6), (0.3, -0.2, 0.5))
    for k in range(E.N_ERR - 3):  # a calibration that is not zero, so every Jacobian block is exercised
        est.m[4 + k] += rng.normal() * 0.01
    est.m[E.M_LEVER] = [1.0, -2.0, -90.0]
    est.m[E.M_DTS] = 1.5
    est.propagate(0.005, F_B, G_B)
    return est


def _copy(est: E.Estimator, dx=None) -> E.Estimator:
    e2 = E.Estimator(NoiseModel(), (0.0, 0.0, -90.0), 0.3, est.gate)
    e2.restore(est.snapshot())
    if dx is not None:
        e2._inject(np.asarray(dx, dtype=float))
    return e2


def _eps(i: int) -> float:
    return 1e-3 if 3 <= i < 9 else 1e-7  # mm, mm/s states; radians and the rest


def _err_between(e1: E.Estimator, e0: E.Estimator) -> np.ndarray:
    """The error state that takes ``e0``'s mean to ``e1``'s."""
    d = np.zeros(E.N_ERR)
    q0, q1 = tuple(e0.m[0:4]), tuple(e1.m[0:4])
    d[0:3] = Q.qlog(Q.qmul((q0[0], -q0[1], -q0[2], -q0[3]), q1))
    d[3:] = np.array(e1.m[4:]) - np.array(e0.m[4:])
    return d


def test_stereo_jacobian_matches_finite_differences():
    est = _estimator()
    dt = 0.002
    h0 = np.array(est.tip(dt + est.m[E.M_DTS] * 1e-3))
    dtp = dt + est.m[E.M_DTS] * 1e-3
    R = np.array(est.R).reshape(3, 3)
    w = est.w
    Rp = np.array(Q.qrot_matrix(Q.qmul(tuple(est.m[0:4]), Q.qexp(w[0] * dtp, w[1] * dtp, w[2] * dtp)))).reshape(3, 3)
    rw = Rp @ np.array(est.m[E.M_LEVER])
    vt = est.tip_velocity()
    H = np.zeros((3, E.N_ERR))
    H[:, E.XP] = np.eye(3)
    H[:, E.XV] = np.eye(3) * dtp
    H[:, E.XTH] = -(E._skew(rw) @ R)
    H[:, E.XLR] = Rp
    H[:, E.XDTS] = np.array(vt) * 1e-3
    num = np.zeros_like(H)
    for i in range(E.N_ERR):
        d = np.zeros(E.N_ERR)
        d[i] = _eps(i)
        e2 = _copy(est, d)
        num[:, i] = (np.array(e2.tip(dt + e2.m[E.M_DTS] * 1e-3)) - h0) / _eps(i)
    np.testing.assert_allclose(num, H, rtol=0.01, atol=2e-3)


def test_dmp_jacobian_matches_finite_differences():
    est = _estimator()
    est.m[9 + 1] = 0.01  # psi, rad
    q_m = Q.qmul(Q.qexp(0.001, 0.002, -0.003), tuple(est.m[0:4]))
    dt = 0.002

    def resid(e):
        w = e.w
        q = Q.qmul(tuple(e.m[0:4]), Q.qexp(w[0] * dt, w[1] * dt, w[2] * dt))
        half = -0.5 * e.m[10]
        h = Q.qmul((math.cos(half), 0.0, 0.0, math.sin(half)), q)
        return np.array(Q.qlog(Q.qmul((h[0], -h[1], -h[2], -h[3]), q_m))), h

    y0, h = resid(est)
    Rh = Q.qrot_matrix(h)
    want = np.zeros((3, E.N_ERR))  # y = z - h(x): dy/dx = -H
    want[:, E.XTH] = -np.eye(3)
    want[:, E.XPSI] = (Rh[6], Rh[7], Rh[8])
    for i in list(range(3)) + [E.XPSI]:
        d = np.zeros(E.N_ERR)
        d[i] = 1e-6
        num = (resid(_copy(est, d))[0] - y0) / 1e-6
        np.testing.assert_allclose(num, want[:, i], atol=6e-3)


def test_covariance_step_matches_the_mean_propagated_from_perturbed_states():
    est = _estimator()
    T, steps = 0.001, 1  # short enough that the second-order terms (A T)^2 / 2 the step leaves out are negligible

    def run(e):
        for _ in range(steps):
            e.propagate(T / steps, F_B, G_B)
        return e

    base = run(_copy(est))
    Fn = np.zeros((E.N_ERR, E.N_ERR))
    for i in range(E.N_ERR):
        d = np.zeros(E.N_ERR)
        d[i] = _eps(i)
        Fn[:, i] = _err_between(run(_copy(est, d)), base) / _eps(i)
    # the covariance step's F = I + A T with A at the interval's end, recovered from P -> F P F^T
    e3 = run(_copy(est))
    e3.qc = np.zeros(E.N_ERR)
    F = np.zeros_like(Fn)
    for i in range(E.N_ERR):
        e3.P = np.zeros((E.N_ERR, E.N_ERR))
        e3.P[i, i] = 1.0
        e3.propagate_cov(T)
        F[:, i] = e3.P[:, i] / max(e3.P[i, i], 1e-300) ** 0.5 if e3.P[i, i] > 0 else 0.0
    # first order: the rotation over the interval (w T ~ 0.04 rad) bounds the difference
    big = np.abs(Fn) > 1e-3
    np.testing.assert_allclose(F[big], Fn[big], rtol=0.06, atol=0.02)
    assert np.all(np.abs(F[~big]) < 0.02)


def test_start_ties_the_accelerometer_position_to_the_lever_arm():
    est = E.Estimator(NoiseModel(), (0.0, 0.0, -90.0), 0.3, 0.0)
    est.start((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 20.0), (0.0, 0.0, 0.0), (0.0, 0.0, 9.8), (0.0, 0.0, 0.0))
    P = est.P
    # tip = p + R r is known to pos0; p alone is as uncertain as the lever arm (40 mm along the stylus)
    J = np.zeros((3, E.N_ERR))
    J[:, E.XP] = np.eye(3)
    J[:, E.XLR] = np.eye(3)
    tip_sd = np.sqrt(np.diag(J @ P @ J.T))
    assert np.all(tip_sd < 1.5 * NoiseModel().pos0_mm)
    assert math.sqrt(P[5, 5]) > 30.0  # z of the accelerometer


def test_inv3_inverts():
    S = np.array([[2.0, 0.3, -0.1], [0.3, 1.5, 0.2], [-0.1, 0.2, 0.9]])
    np.testing.assert_allclose(E._inv3(S) @ S, np.eye(3), atol=1e-12)


def test_outlier_outside_the_gate_is_rejected_and_changes_nothing():
    est = _estimator(gate=16.27)
    for _ in range(4):
        est.propagate_cov(0.01)
    before = est.snapshot()
    tip = est.tip(est.m[E.M_DTS] * 1e-3)
    d2, y = est.update_position((tip[0] + 30.0, tip[1], tip[2]), 0.0)
    assert d2 is None and y[0] == pytest.approx(30.0)
    assert est.snapshot()[0] == before[0]  # the mean, its derived terms and P, bit for bit
    d2, _ = est.update_position((tip[0] + 0.2, tip[1], tip[2]), 0.0)
    assert d2 is not None and d2 < 16.27


# ----------------------------------------------------------------------------
# the timeline


def _timeline(ori_at_newest=False):
    est = E.Estimator(NoiseModel(), (0.0, 0.0, -90.0), 0.3, 16.27)
    est.start((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 20.0), (0.0, 0.0, 0.0), (0.0, 0.0, 9.80665), (0.0, 0.0, 0.0))
    tl = Timeline(est, 200, 10_000, ori_at_newest=ori_at_newest)
    tl.start(0)
    return est, tl


def _imu(k: int):
    """A gentle motion: specific force and rate varying smoothly with the tick (body axes)."""
    s, c = math.sin(0.05 * k), math.cos(0.03 * k)
    return (0.3 * s, -0.2 * c, 9.80665 + 0.1 * s * c), (0.2 * c, -0.1 * s, 0.3 * s)


def _tick(tl, k):
    f, g = _imu(k)
    tl.tick(5000 * k, 0.005, f, g, 2500)


def test_late_fix_placed_by_rewind_equals_the_same_fix_on_time():
    fix = (1.0, -0.5, 20.3)
    on_time = _timeline()
    for k in range(1, 40):
        _tick(on_time[1], k)
    assert on_time[1].file(POS, 40 * 5000 + 700, 7, fix, 2500) == PENDING  # before its tick: waits for it
    for k in range(40, 60):
        _tick(on_time[1], k)
    late = _timeline()
    for k in range(1, 52):
        _tick(late[1], k)
    assert late[1].file(POS, 40 * 5000 + 700, 7, fix, 2500) == APPLIED  # 11 ticks after its instant: rewind
    for k in range(52, 60):
        _tick(late[1], k)
    assert late[1].counts["rewinds"] == 1 and late[1].counts["rewound_ticks"] >= 11
    assert late[0].m == on_time[0].m  # bit for bit
    assert np.array_equal(late[0].P, on_time[0].P)


def test_late_dmp_fix_bridged_back_by_the_gyro_matches_the_rewound_one_with_less_rework():
    # the motion turns ~0.3 rad/s: the fix describes the attitude 4 ticks (20 ms) before the newest
    fix_t = 45 * 5000 + 300
    ends = {}
    for newest in (False, True):
        est, tl = _timeline(newest)
        for k in range(1, 50):
            _tick(tl, k)
        truth = Q.qmul(tuple(est.m[0:4]), Q.qexp(0.002, -0.001, 0.0015))  # the tracked attitude, off by ~0.15 deg
        for k in range(50, 60):
            _tick(tl, k)
        before = tl.counts["rewound_ticks"]
        assert tl.file(ORI, fix_t, 1, (truth, 3e-4), 2500) == APPLIED
        ends[newest] = (np.array(est.m[0:4]), tl.counts["rewound_ticks"] - before)
    (q_rw, n_rw), (q_nw, n_nw) = ends[False], ends[True]
    angle = 2 * np.degrees(np.arccos(min(1.0, abs(float(q_rw @ q_nw)))))
    assert angle < 0.005  # the two placements agree to 0.005 deg (measured: below 0.001)
    assert n_nw < n_rw  # and the bridged one re-ran fewer ticks (measured 1-2 against 14)


def test_out_of_order_fixes_end_in_the_same_state_whatever_their_arrival_order():
    fixes = [(POS, 30 * 5000 + 100, 1, (0.5, 0.0, 20.1)), (POS, 40 * 5000 - 200, 2, (0.9, 0.1, 20.2)),
             (ORI, 35 * 5000, 3, (Q.qexp(0.0, 0.001, 0.0), 3e-4))]
    ends = []
    for order in ((0, 1, 2), (2, 1, 0), (1, 2, 0)):
        est, tl = _timeline()
        for k in range(1, 50):
            _tick(tl, k)
        for i in order:
            assert tl.file(*fixes[i], 2500) in (APPLIED, REJECTED)
        for k in range(50, 55):
            _tick(tl, k)
        ends.append((list(est.m), est.P.copy()))
    for m, P in ends[1:]:
        assert m == ends[0][0] and np.array_equal(P, ends[0][1])


def test_fix_older_than_the_history_is_dropped_and_the_same_fix_twice_is_ignored():
    est, tl = _timeline()
    for k in range(1, 400):  # more than the 200 ticks kept
        _tick(tl, k)
    assert tl.file(POS, 5000 * 10, 1, (0.0, 0.0, 20.0), 2500) == TOO_OLD
    assert tl.counts["too_old"] == 1
    assert tl.file(POS, 5000 * 395, 2, (0.0, 0.0, 20.0), 2500) in (APPLIED, REJECTED)
    m = list(est.m)
    assert tl.file(POS, 5000 * 395, 2, (0.0, 0.0, 20.0), 2500) != APPLIED  # a duplicate: filed once
    assert est.m == m


def test_fixes_filed_while_held_share_one_rewind_and_end_in_the_same_state():
    fixes = [(POS, 40 * 5000 - 200, 2, (0.9, 0.1, 20.2)), (ORI, 46 * 5000, 3, (Q.qexp(0.0, 0.001, 0.0), 3e-4)),
             (ORI, 48 * 5000, 4, (Q.qexp(0.001, 0.0, 0.0), 3e-4))]
    ends = {}
    for held in (False, True):
        est, tl = _timeline()
        for k in range(1, 50):
            _tick(tl, k)
        if held:
            tl.hold()
        for f in fixes:
            assert tl.file(*f, 2500) in (APPLIED, REJECTED)
        if held:
            assert tl.counts["rewinds"] == 0  # nothing re-run yet
            tl.release()
        for k in range(50, 55):
            _tick(tl, k)
        ends[held] = (list(est.m), est.P.copy(), dict(tl.counts))
    (m0, P0, c0), (m1, P1, c1) = ends[False], ends[True]
    assert m1 == m0 and np.array_equal(P1, P0)  # bit for bit
    assert c1["rewinds"] == 1 and c0["rewinds"] == 3
    assert c1["rewound_ticks"] < c0["rewound_ticks"]
    assert all(c1[k] == c0[k] for k in ("applied_pos", "applied_ori", "gated_pos", "gated_ori"))
    assert c1["applied_pos"] + c1["applied_ori"] + c1["gated_pos"] + c1["gated_ori"] == 3


def test_the_history_drops_one_tick_at_a_time_with_its_snapshots_and_fixes():
    # no batch of snapshots and fixes freed together on one tick (it was 64 ticks at once, ~300 us, the tick's p99
    # at 200 Hz); only the per-tick lists lose their heads in chunks (one slice deletion per _TRIM_CHUNK ticks)
    est, tl = _timeline()
    for k in range(1, 200):
        _tick(tl, k)
        if k % 3 == 0:
            tl.file(POS, 5000 * k - 1000, k, (0.0, 0.0, 20.0), 2500)
    history, bases = set(), set()
    for k in range(200, 600):
        _tick(tl, k)
        if k % 3 == 0:
            tl.file(POS, 5000 * k - 1000, k, (0.0, 0.0, 20.0), 2500)
        history.add(tl.newest - tl.first + 1)
        bases.add(tl.base)
        assert min(tl.fixes) >= tl.first and tl.snap_k[0] >= tl.first
        assert tl._fix_lo == min(tl.fixes)  # the trim looks for fixes only when this tick leaves
        assert 200 <= len(tl.t) < 200 + _TRIM_CHUNK
    assert history == {200}  # exactly the capacity, every tick once full
    assert tl.first == 600 - 200
    assert sorted(bases) == [b for b in range(0, tl.first + 1, _TRIM_CHUNK)]  # the heads went in chunks
    assert len(tl._state) == sum(len(v) for v in tl.fixes.values())  # forgotten with their ticks


def test_a_fix_before_the_history_is_too_old_while_its_tick_still_waits_to_be_freed():
    # the lists keep up to _TRIM_CHUNK - 1 ticks before the history; a fix there is as old as one past the lists
    for ori_at_newest in (False, True):
        est, tl = _timeline(ori_at_newest)
        for k in range(1, 300):
            _tick(tl, k)
        assert tl.base < tl.first  # the ticks before the history are still in the lists
        t_old = tl.t[tl.first - tl.base - 1]  # the newest tick that left the history
        kind, value = (ORI, (Q.qexp(0.0, 0.001, 0.0), 3e-4)) if ori_at_newest else (POS, (0.0, 0.0, 20.0))
        m = list(est.m)
        assert tl.file(kind, t_old - 2500 - 1, 7, value, 2500) == TOO_OLD
        assert tl.counts["too_old"] == 1 and est.m == m and tl.counts["rewinds"] == 0
        # just after the history's oldest snapshot (a fix needs one before its tick): filed
        assert tl.file(kind, tl.t[tl.snap_k[0] + 1 - tl.base] + 100, 8, value, 2500) in (APPLIED, REJECTED)


def test_the_kernel_is_built_where_a_c_compiler_is():
    import importlib.util
    import os
    import shutil

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler on this host: the pure-Python path is what runs")
    assert importlib.util.find_spec("fusiond.core._ekf") is not None, (
        "a C compiler is here but fusiond.core._ekf was not built: `pip install -e .` (setup.py)")
    assert E.KERNEL == "c" or os.environ.get("FUSIOND_PURE_PYTHON")
