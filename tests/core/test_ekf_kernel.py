"""The compiled covariance step and Kalman update (fusiond/core/_ekf.c) compute what the pure-Python
reference computes, and a whole session gives the same poses on either path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusiond.core import estimator as E
from fusiond.core import poses as Q
from fusiond.core.noise import NoiseModel

_ekf = E._ekf
pytestmark = pytest.mark.skipif(_ekf is None, reason="the compiled kernel is not built (setup.py); test_estimator checks it is where it can be")


def _state(seed: int) -> E.Estimator:
    """An estimator with a non-zero calibration, a turning and accelerating step, and a full covariance."""
    rng = np.random.default_rng(seed)
    est = E.Estimator(NoiseModel(), (1.0, -2.0, -90.0), 0.3, 16.27)
    est.start(Q.qexp(*rng.normal(size=3)), tuple(rng.normal(size=3) * 10), tuple(rng.normal(size=3) * 50),
              (0.5, -1.0, 9.6), (0.3, -0.2, 0.5))
    for k in range(E.N_ERR - 3):
        est.m[4 + k] += float(rng.normal()) * 0.01
    est.propagate(0.005, tuple(rng.normal(size=3) + (0, 0, 9.8)), tuple(rng.normal(size=3) * 2))
    A = rng.normal(size=(E.N_ERR, E.N_ERR)) * 0.1
    est.P[:] = A @ A.T + np.eye(E.N_ERR) * 0.01
    return est


def _sensor_messages(sess) -> list:
    """A simulated session's sensor datagrams, decoded, with their arrivals, in arrival order."""
    from fusiond.protocol.codec import decode

    items = sorted((d for d in sess.datagrams if d.stream in ("imu", "dmp", "pos")), key=lambda d: d.arrival_us)
    return [(decode(d.data), d.arrival_us) for d in items]


def _filter_poses(msgs) -> list:
    """The default filter's poses, one datagram at a time, settled after each (as the daemon and replay do)."""
    from fusiond.core.fusion import Fusion, FusionConfig

    fusion = Fusion(FusionConfig(), None)
    out = []
    for msg, t in msgs:
        out += fusion.ingest(msg, t)
        fusion.settle()
    return out


def _twin(est: E.Estimator) -> E.Estimator:
    e2 = E.Estimator(NoiseModel(), (0.0, 0.0, -90.0), 0.3, est.gate)
    e2.restore(est.snapshot())
    return e2


_SNAP_NAMES = ("R", "w", "u", "fc", "fb", "a_prev", "g_prev", "w_end", "alpha", "f")


@pytest.mark.parametrize("seed", range(3))
def test_compiled_snapshot_and_restore_give_the_reference_bytes_and_state(seed, monkeypatch):
    a = _state(seed)
    snap = a.snapshot()
    monkeypatch.setattr(E, "_ekf", None)
    ref = a.snapshot()  # the reference: array and bytes
    assert snap[0] == ref[0] and snap[1] is ref[1] is a.f and snap[2] is ref[2] is a.Rpos
    m, P, parts = list(a.m), a.P.copy(), [getattr(a, k) for k in _SNAP_NAMES]
    for compiled in (False, True):
        if compiled:
            monkeypatch.undo()
        b = _state(seed + 10)  # another state, then returned to a's
        b.restore(snap)
        assert b.m == m and all(type(x) is float for x in b.m)
        assert b.P.tobytes() == P.tobytes() and b.Rpos is a.Rpos
        assert [getattr(b, k) for k in _SNAP_NAMES] == parts
        assert all(type(getattr(b, k)) is tuple for k in _SNAP_NAMES[:-1])
        assert b.snapshot()[0] == snap[0]  # and a snapshot of the restored state is the same buffer
        b.propagate_cov(0.01)
        b.restore(snap)  # the snapshot is a copy: still a's state after b moved on
        assert b.P.tobytes() == P.tobytes()
    with pytest.raises(TypeError, match="snapshot"):
        b.restore((snap[0][:-8], a.f, a.Rpos))


@pytest.mark.parametrize("seed", range(5))
def test_compiled_covariance_step_equals_the_reference(seed):
    a = _state(seed)
    b = _twin(a)
    a.propagate_cov(0.01)  # compiled (this module is built)
    b._propagate_cov_py(0.01)
    np.testing.assert_allclose(a.P, b.P, rtol=1e-12, atol=1e-15)
    assert np.array_equal(a.P, a.P.T) or np.allclose(a.P, a.P.T, rtol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_compiled_update_equals_the_reference_and_gates_alike(seed):
    a = _state(seed)
    b = _twin(a)
    rng = np.random.default_rng(100 + seed)
    for k in (10, 14, 17):  # the widths of H the measurements use
        H = rng.normal(size=(3, k))
        y = rng.normal(size=3) * 0.1
        Rm = np.eye(3) * 0.05
        ra = _ekf.update(a.P, H, y, Rm, a.gate)
        rb = b._update_py(H, y, Rm)
        assert ra[0] == pytest.approx(rb[0], rel=1e-12)
        np.testing.assert_allclose(ra[1], rb[1], rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose(a.P, b.P, rtol=1e-10, atol=1e-15)
    big = np.ones(3) * 1e3  # far outside the gate: nothing changes on either path
    P0 = a.P.copy()
    assert _ekf.update(a.P, np.eye(3, 10), big, np.eye(3) * 0.05, a.gate) is None
    assert b._update_py(np.eye(3, 10), big, np.eye(3) * 0.05) is None
    assert np.array_equal(a.P, P0)


def test_compiled_kernel_rejects_wrong_arrays_by_name():
    P = np.zeros((E.N_ERR, E.N_ERR), dtype=np.float32)
    with pytest.raises(TypeError, match="P"):
        _ekf.update(P, np.zeros((3, 10)), np.zeros(3), np.eye(3), 0.0)
    with pytest.raises(TypeError, match="H"):
        _ekf.update(np.eye(E.N_ERR), np.zeros((4, 10)), np.zeros(3), np.eye(3), 0.0)
    with pytest.raises(TypeError, match="P"):
        _ekf.propagate_cov(np.eye(E.N_ERR)[:, :10].copy(), [0.0] * 39, (0.0,) * 9, (0.0,) * 3, (0.0,) * 3,
                           (0.0,) * 3, (0.0,) * 3, 0.01, np.zeros(44), np.zeros(44), np.zeros(44))


def test_a_session_gives_the_same_poses_compiled_and_pure_python(monkeypatch):
    from fusiond.sim import simulate

    msgs = _sensor_messages(simulate(seed=3, duration_s=4.0))

    def run():
        return np.array([list(p.p) + list(p.q) for p in _filter_poses(msgs)])

    compiled = run()
    monkeypatch.setattr(E, "_ekf", None)
    pure = run()
    assert compiled.shape == pure.shape and len(compiled) > 500
    np.testing.assert_allclose(compiled, pure, rtol=0, atol=1e-6)  # mm and quaternion units


@pytest.mark.parametrize("seed", range(5))
def test_compiled_strapdown_step_equals_the_reference(seed):
    a = _state(seed)
    b = _twin(a)
    rng = np.random.default_rng(200 + seed)
    for _ in range(20):
        f = tuple(float(x) for x in rng.normal(size=3) + (0.0, 0.0, 9.8))
        g = tuple(float(x) for x in rng.normal(size=3) * 3.0)
        a.propagate(0.005, f, g)
        b._propagate_py(0.005, f, g)
    assert a.m == pytest.approx(b.m, rel=1e-12, abs=1e-12)
    for name in ("R", "u", "w", "w_end", "alpha", "fb", "fc", "a_prev", "step_rot", "step_dp", "g_prev", "f"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-12, abs=1e-12), name
    assert all(type(x) is float for x in a.m)


def test_compiled_tip_sigma_equals_the_reference(monkeypatch):
    from fusiond.core.filter_engine import _SIG_IDX
    est = _state(7)
    d = 0.004
    R = np.array(est.R).reshape(3, 3)
    r = est.m[E.M_LEVER]
    J = np.zeros((3, 12))
    J[:, 0:3] = -(R @ E._skew(r))
    J[:, 3:6] = np.eye(3)
    J[:, 6:9] = np.eye(3) * d
    J[:, 9:12] = R
    ref = float(np.sqrt(np.trace(J @ est.P[_SIG_IDX] @ J.T) / 3.0))
    ps, att = _ekf.tip_sigma(est.P, est.R, r, d)
    assert ps == pytest.approx(ref, rel=1e-12)
    assert att == est.P[0, 0] + est.P[1, 1] + est.P[2, 2]  # the numpy scalars' sum, bit for bit


def test_compiled_injection_equals_the_reference():
    a = _state(11)
    b = _twin(a)
    dx = [float(x) for x in np.random.default_rng(5).normal(size=E.N_ERR) * 1e-3]
    a._inject(dx)
    b._inject_py(dx)
    assert a.m == pytest.approx(b.m, rel=1e-12, abs=1e-12)
    for name in ("R", "fb", "fc", "a_prev"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-12, abs=1e-12), name


@pytest.mark.parametrize("bridged", [False, True])
def test_compiled_dmp_update_equals_the_reference(bridged):
    a = _state(13)
    a.m[10] = 0.02  # a heading offset, so the dpsi column is exercised
    b = _twin(a)
    rng = np.random.default_rng(21)
    q_m = Q.qmul(tuple(a.m[0:4]), Q.qexp(*(rng.normal(size=3) * 0.01)))
    D = Q.qexp(*(rng.normal(size=3) * 0.05)) if bridged else None
    back = 0.012 if bridged else 0.0
    var = 1e-5
    ra = _ekf.dmp_update(a.P, a.m, a.w, q_m, 0.002, D, back, var, a.gate)
    H, y = b._orientation_model_py(q_m, 0.002, D, back)
    rb = b._update_py(H, y, np.eye(3) * var)
    assert ra[0] == pytest.approx(rb[0], rel=1e-10)
    np.testing.assert_allclose(ra[1], rb[1], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(a.P, b.P, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("dt", [0.0, 0.002])
def test_compiled_stereo_update_and_noise_adaptation_equal_the_reference(dt):
    a = _state(19)
    a.m[14] = 3.0  # a stereo time offset (ms), so dt' differs from dt and the offset column is exercised
    a.Rpos = np.array([[0.09, 0.01, 0.0], [0.01, 0.12, 0.02], [0.0, 0.02, 0.4]])
    b = _twin(a)
    b.Rpos = a.Rpos.copy()
    R0 = a.Rpos.copy()
    assert a.r_alpha > 0.0  # the adaptation runs
    tip = a.tip(dt + a.m[14] * 1e-3)
    z = (tip[0] + 0.3, tip[1] - 0.2, tip[2] + 0.5)
    da, ya = a.update_position(z, dt)
    db, yb = b._update_position_py(z, dt)
    assert da == pytest.approx(db, rel=1e-10) and np.allclose(ya, yb, rtol=0, atol=1e-12)
    assert a.m == pytest.approx(b.m, rel=1e-10, abs=1e-12)
    np.testing.assert_allclose(a.P, b.P, rtol=1e-9, atol=1e-12)  # cancellation in the smallest entries: ~1e-14
    # the adapted noise: against the reference within the updates' rounding (P's ~1e-14 times H P H^T's lever
    # arm of ~90 mm, squared: ~1e-11 mm^2), and exactly the formula on the compiled path's own state and Jacobian
    np.testing.assert_allclose(a.Rpos, b.Rpos, rtol=1e-9, atol=1e-10)
    H = a._Hpos
    h = a.tip(dt + a.m[14] * 1e-3)
    e = np.subtract(z, h)
    Rn = (1.0 - a.r_alpha) * R0 + a.r_alpha * (np.outer(e, e) + H @ a.P[:14, :14] @ H.T)
    np.testing.assert_allclose(a.Rpos, 0.5 * (Rn + Rn.T) + a._r_floor, rtol=1e-13)
    for name in ("R", "fb", "fc", "a_prev"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-12, abs=1e-12), name


def test_compiled_stereo_update_gates_an_outlier_like_the_reference():
    a = _state(23)
    b = _twin(a)
    b.Rpos = a.Rpos.copy()
    tip = a.tip(a.m[14] * 1e-3)
    z = (tip[0] + 500.0, tip[1], tip[2])
    before_m, before_P, before_R = list(a.m), a.P.copy(), a.Rpos
    da, ya = a.update_position(z, 0.0)
    db, yb = b._update_position_py(z, 0.0)
    assert da is None and db is None and np.allclose(ya, yb, rtol=0, atol=1e-12)
    assert a.m == before_m and np.array_equal(a.P, before_P) and a.Rpos is before_R


def test_compiled_look_ahead_equals_the_reference():
    est = _state(17)
    for d in (0.0, 0.004, -0.003):
        tip, q = est.ahead(d)
        tip_py, q_py = est._ahead_py(d)
        assert tip == pytest.approx(tip_py, rel=1e-12, abs=1e-12)
        assert q == pytest.approx(q_py, rel=1e-12, abs=1e-12) and q[0] >= 0.0


def test_the_compiled_pose_gives_the_angles_of_the_python_to_the_bit():
    # pose_ahead: ahead() and quat_to_ypr_deg + wrap180 of its q, as FilterEngine.pose has them in Python
    from fusiond.protocol.messages import quat_to_ypr_deg
    from fusiond.shared import wrap180

    rng = np.random.default_rng(23)
    est = _state(5)
    qs = [tuple(float(x) for x in v / np.linalg.norm(v)) for v in rng.normal(size=(3000, 4))]
    qs += [(1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), (0.0, 1.0, 0.0, 0.0), (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0),
           (math.sqrt(0.5), 0.0, -math.sqrt(0.5), 0.0), (0.5, 0.5, 0.5, 0.5), (0.0, 0.0, 1e-300, 1.0)]
    n_clamped = 0
    for k, q in enumerate(qs):
        est.m[0:4] = list(q)
        w = tuple(float(x) for x in rng.normal(size=3) * (0.0 if k % 7 == 0 else 3.0))
        d = (0.0, 0.0058, -0.002)[k % 3]
        tip, qa, ypr = _ekf.pose_ahead(est.m, w, est.alpha, est.a_prev, d)
        tip_py, qa_py = _with(est, w)._ahead_py(d)
        y, p, r = quat_to_ypr_deg(qa)
        assert [x.hex() for x in ypr] == [wrap180(y).hex(), p.hex(), r.hex()], (q, w, d)
        assert tip == pytest.approx(tip_py, rel=1e-12, abs=1e-12) and qa == pytest.approx(qa_py, rel=1e-12, abs=1e-12)
        assert -180.0 <= ypr[0] < 180.0
        n_clamped += abs(2.0 * (qa[0] * qa[2] - qa[3] * qa[1])) >= 1.0
    assert n_clamped >= 1  # the pitch clamp (gimbal lock) was reached


def _with(est, w):
    """A copy of ``est`` whose end-of-step rate is ``w`` (for the reference look-ahead)."""
    e = _twin(est)
    e.w_end = w
    return e


@pytest.mark.parametrize("seed", range(3))
def test_compiled_span_equals_the_reference_steps_covariance_and_snapshots(seed, monkeypatch):
    a = _state(seed)
    b = _twin(a)
    rng = np.random.default_rng(300 + seed)
    n = 12
    dts = [0.005 * (1.0 + 0.01 * k) for k in range(n)]
    ts = [1_000_000 + 5_000 * k + (k * 37) % 11 for k in range(n)]
    fs = [tuple(float(x) for x in rng.normal(size=3) + (0.0, 0.0, 9.8)) for _ in range(n)]
    gs = [tuple(float(x) for x in rng.normal(size=3) * 3.0) for _ in range(n)]
    rots_a, rots_b = [None] * n, [None] * n
    ka, va, kb, vb = [], [], [], []
    t_a = a.run_span(dts, fs, gs, rots_a, ts, 2, 9, ts[1], 10_000, (1, 0), 40, ka, va)  # ticks 2..8 in one call
    monkeypatch.setattr(E, "_ekf", None)
    t_b = b.run_span(dts, fs, gs, rots_b, ts, 2, 9, ts[1], 10_000, (1, 0), 40, kb, vb)  # the reference, tick by tick
    monkeypatch.undo()
    assert t_a == t_b and ka == kb and len(ka) >= 2  # a covariance step every 10 ms: two or three of seven ticks
    assert a.m == pytest.approx(b.m, rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(a.P, b.P, rtol=1e-9, atol=1e-12)
    assert np.allclose(rots_a[2:9], rots_b[2:9], rtol=1e-12, atol=1e-15)
    assert rots_a[:2] == [None, None] and rots_a[9:] == [None] * 3
    for (sa, ta, ra), (sb, tb, rb) in zip(va, vb):
        assert ta == tb and ra == rb == (1, 0)
        assert len(sa) == len(sb) == 3 and sa[1] is sb[1] and sa[2] is a.Rpos  # f and Rpos by reference
        assert type(sa[0]) is type(sb[0]) is bytes  # the state's floats and P's, in one buffer
        np.testing.assert_allclose(np.frombuffer(sa[0]), np.frombuffer(sb[0]), rtol=1e-9, atol=1e-12)
    for name in ("R", "u", "w", "w_end", "alpha", "fb", "fc", "a_prev", "step_rot", "step_dp", "g_prev", "f"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-12, abs=1e-12), name
    assert a.run_span(dts, fs, gs, rots_a, ts, 5, 5, t_a, 10_000, (0, 0), 40, ka, va) == t_a  # empty: nothing
    with pytest.raises(IndexError):
        a.run_span(dts, fs, gs, rots_a, ts, 0, n + 1, t_a, 10_000, (0, 0), 40, ka, va)


def test_compiled_span_with_a_fix_tick_last_steps_its_covariance_and_leaves_its_snapshot(monkeypatch):
    a = _state(4)
    b = _twin(a)
    rng = np.random.default_rng(44)
    n = 6
    dts = [0.005] * n
    ts = [2_000_000 + 5_000 * k for k in range(n)]
    fs = [tuple(float(x) for x in rng.normal(size=3) + (0.0, 0.0, 9.8)) for _ in range(n)]
    gs = [tuple(float(x) for x in rng.normal(size=3)) for _ in range(n)]
    out = []
    for e, ref in ((a, False), (b, True)):
        if ref:
            monkeypatch.setattr(E, "_ekf", None)
        k, v = [], []
        # ticks 1..3, a covariance step due at tick 2 (10 ms), the fix tick 3 only 5 ms after it
        t = e.run_span(dts, fs, gs, [None] * n, ts, 1, 4, ts[0], 10_000, (0, 0), 0, k, v, fix_last=True)
        out.append((t, k, e))
    monkeypatch.undo()
    (ta, ka, _), (tb, kb, _) = out
    assert ta == tb == ts[3] and ka == kb == [2]  # the fix tick's step made, its snapshot left to the caller
    assert a.m == pytest.approx(b.m, rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(a.P, b.P, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("rate", [200, 1000])
def test_span_rewinds_give_the_same_poses_as_tick_by_tick_rewinds(monkeypatch, rate):
    from fusiond.core.timeline import Timeline
    from fusiond.sim import SimConfig, simulate

    msgs = _sensor_messages(simulate(seed=5, duration_s=3.0, config=SimConfig(imu_rate_hz=rate)))
    spans = _filter_poses(msgs)
    monkeypatch.setattr(Timeline, "span_rewinds", False)
    one_by_one = _filter_poses(msgs)
    assert len(spans) > rate * 2 and spans == one_by_one  # every field of every pose (PoseEstimate equality)


def _timeline_states(msgs) -> list:
    """After every datagram of a filter run: its timeline's t_cov, the estimator's snapshot and the history's."""
    from fusiond.core.fusion import Fusion, FusionConfig

    fusion = Fusion(FusionConfig(), None)
    out = []
    for msg, t in msgs:
        fusion.ingest(msg, t)
        fusion.settle()
        tl = getattr(fusion.tracker(msg.dev).engine, "tl", None)
        if tl is not None and tl.snap_k:
            est = tl.est
            out.append((tl.t_cov, est.snapshot()[0], est.step_rot, est.step_dp, est.g_prev, list(tl.snap_k),
                        [(v[0][0], v[1], v[2]) for v in tl.snap_v], list(tl.rot)))
    return out


def test_compiled_timeline_span_leaves_the_state_the_python_call_leaves(monkeypatch):
    """_ekf.span (arguments and results in the slots) against Timeline._span's Python call of run_span."""
    from fusiond.core import timeline
    from fusiond.sim import simulate

    assert timeline._BOUND  # the kernel is built (this module's skip): the timeline uses it
    msgs = _sensor_messages(simulate(seed=6, duration_s=2.0))
    compiled = _timeline_states(msgs)
    monkeypatch.setattr(timeline, "_BOUND", False)
    python = _timeline_states(msgs)
    assert len(compiled) > 300 and compiled == python  # every state after every datagram, bit for bit


def test_span_binding_takes_only_writable_slots():
    from fusiond.core.estimator import Estimator
    from fusiond.core.timeline import Timeline

    class NoSlots:
        pass

    class SomeSlots:  # the first two of the timeline's, then not its "dt"
        __slots__ = ("est", "t")

    for cls in (NoSlots, SomeSlots):
        with pytest.raises(TypeError, match="not a writable slot"):
            _ekf.bind(cls, Estimator)
    with pytest.raises(TypeError, match="a Timeline"):
        _ekf.span(object(), 0, 1, False)
    # a refused binding leaves the one before it whole: the compiled spans still give the Python's states
    from fusiond.core import timeline
    from fusiond.sim import simulate

    msgs = _sensor_messages(simulate(seed=8, duration_s=0.8))
    compiled = _timeline_states(msgs)
    timeline._BOUND = False
    try:
        assert compiled == _timeline_states(msgs) and len(compiled) > 50
    finally:
        timeline._BOUND = True
    _ekf.bind(Timeline, Estimator)  # as the timeline module left it
