"""Truth and motion: exact derivatives, strapdown consistency, lever-arm terms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusiond.sim import SimConfig, simulate
from fusiond.sim.config import GRAVITY, MotionConfig, Workspace
from fusiond.sim.imu import specific_force
from fusiond.sim.motion import Kinematics, StylusMotion
from fusiond.sim.session import _Stylus


def _motion(seed=0):
    return StylusMotion(np.random.default_rng(seed), MotionConfig(), Workspace(), True)


def test_motion_derivatives_are_exact():
    m = _motion(3)
    t = np.arange(0.0, 6.0, 1e-3)
    h = 1e-6
    k0, kp, km = m.evaluate(t), m.evaluate(t + h), m.evaluate(t - h)
    np.testing.assert_allclose((kp.p - km.p) / (2 * h), k0.v, atol=1e-3)  # mm/s
    np.testing.assert_allclose((kp.v - km.v) / (2 * h), k0.a, atol=2e-2)  # mm/s^2
    np.testing.assert_allclose((kp.w - km.w) / (2 * h), k0.alpha, atol=1e-4)  # rad/s^2
    # w from the rotation: R^T dR/dt = [w]x
    dR = (kp.R - km.R) / (2 * h)
    W = np.einsum("kji,kjl->kil", k0.R, dR)
    np.testing.assert_allclose(np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], 1), k0.w, atol=1e-6)


def test_motion_stays_in_the_workspace_and_moves_like_a_hand():
    m = _motion(4)
    k = m.evaluate(np.arange(0.0, 60.0, 1e-3))
    lo, hi = np.array(Workspace().lo), np.array(Workspace().hi)
    assert np.all(k.p >= lo - 1.0) and np.all(k.p <= hi + 1.0)  # tremor may poke ~0.5 mm out
    assert 20.0 < np.ptp(k.p, axis=0).min()  # it does travel
    tilt = np.degrees(np.arccos(np.clip(k.R[:, 2, 2], -1, 1)))
    assert 2.0 < tilt.max() < 25.0
    speed = np.linalg.norm(k.v, axis=1)
    assert 50.0 < speed.max() < 1000.0  # mm/s
    # palpation: downward strokes of a few mm at 1-3 Hz show up as energy in that band of z
    f = np.fft.rfftfreq(len(k.p), 1e-3)
    spec = np.abs(np.fft.rfft(k.p[:, 2] - k.p[:, 2].mean())) ** 2
    assert spec[(f > 0.8) & (f < 3.5)].sum() > 0.2 * spec[f > 0.8].sum()


def test_tremor_has_the_configured_rms_and_band():
    m = _motion(5)
    t = np.arange(0.0, 30.0, 1e-3)
    x = m.tremor_p.evaluate(t)[0]
    rms = m.params["tremor_rms_um"] * 1e-3
    np.testing.assert_allclose(x.std(axis=0), rms, rtol=0.15)
    assert np.all((m.tremor_p.f >= 6.0) & (m.tremor_p.f <= 12.0))


def test_truth_velocity_is_the_derivative_of_truth_position(streams):
    s = simulate(2, 5.0, config=SimConfig(imu_rate_hz=1000.0))
    tr = streams(s)["truth"]
    t = (tr["ts"] - tr["ts"][0]) * 1e-6
    dpdt = (tr["p"][2:] - tr["p"][:-2]) / (t[2:] - t[:-2])[:, None]
    err = np.abs(dpdt - tr["vel"][1:-1])
    assert err.max() < 0.5  # mm/s (ts rounded to 1 us, central differences)
    assert np.abs(tr["vel"]).max() > 20.0
    # and w is the body rate of q: q_{k+1} = q_{k-1} * exp(w dt)
    R = Rotation.from_quat(tr["q"][:, [1, 2, 3, 0]])
    rv = (R[:-2].inv() * R[2:]).as_rotvec() / (t[2:] - t[:-2])[:, None]
    assert np.abs(rv - tr["w"][1:-1]).max() < 2e-3  # rad/s


def test_strapdown_of_noise_free_gyro_reproduces_truth_orientation_change(streams):
    cfg = SimConfig(imu_rate_hz=1000.0).noise_free()
    s = simulate(6, 3.0, config=cfg)
    st = streams(s)
    imu, tr = st["imu"], st["truth"]
    idx = np.searchsorted(tr["imu_seq"], imu["seq"])
    q_tr = Rotation.from_quat(tr["q"][idx][:, [1, 2, 3, 0]])
    t = tr["ts"][idx] * 1e-6
    turns = []
    for start in range(0, 2500, 250):
        stop = start + 500  # 0.5 s
        R = q_tr[start]
        for k in range(start, stop):
            w = 0.5 * (imu["g"][k] + imu["g"][k + 1])  # trapezoid
            R = R * Rotation.from_rotvec(w * (t[k + 1] - t[k]))
        err = np.degrees((R.inv() * q_tr[stop]).magnitude())
        turned = np.degrees((q_tr[start].inv() * q_tr[stop]).magnitude())
        turns.append(turned)
        assert err < 0.02, (err, turned)
    assert max(turns) > 3.0  # some windows do turn


def test_specific_force_includes_centripetal_and_tangential_terms():
    L = 0.1  # m
    n = 4
    w = np.array([[2.0, 0, 0]] * n)
    kin = Kinematics(p=np.zeros((n, 3)), v=np.zeros((n, 3)), a=np.zeros((n, 3)), ypr=np.zeros((n, 3)),
                     q=np.tile([1.0, 0, 0, 0], (n, 1)), R=np.tile(np.eye(3), (n, 1, 1)), w=w,
                     alpha=np.array([[0.0, 3.0, 0]] * n))
    f = specific_force(kin, np.array([0.0, 0.0, L]))
    # w x (w x r) = -|w|^2 L z ; alpha x r = (3 y) x (L z) = 3 L x
    np.testing.assert_allclose(f[0], [3.0 * L, 0.0, GRAVITY - 4.0 * L], atol=1e-12)


def test_accelerometer_at_the_lever_arm_sees_rotation_terms():
    cfg = SimConfig(imu_rate_hz=1000.0).noise_free()
    seed = 12
    s = simulate(seed, 4.0, config=cfg)
    from fusiond.protocol.codec import decode

    a = np.array([decode(d.data).a for d in s.datagrams if d.stream == "imu"])
    seqs = [decode(d.data).seq for d in s.datagrams if d.stream == "imu"]
    sty = _Stylus(seed, 0, cfg)  # same draws: the motion plan is a pure function of the seed
    k = np.array(seqs) - sty.seq0[0]
    kin = sty.motion.evaluate(sty.instants(0, k))
    r = np.array(s.params[0]["imu"]["lever_arm_mm"]) * 1e-3
    full = specific_force(kin, r)
    tip_only = specific_force(kin, np.zeros(3))
    np.testing.assert_allclose(a, full, atol=1e-9)
    assert np.abs(a - tip_only).max() > 0.05  # m/s^2: the lever arm is not negligible
    assert 0.06 <= np.linalg.norm(r) <= 0.121
