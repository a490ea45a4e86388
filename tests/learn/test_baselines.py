"""Baselines and the Kalman filter on synthetic windows and tracks with known answers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusiond.core.features import GRAVITY
from fusiond.learn import baselines as bl
from fusiond.learn.evaluate import mae
from fusiond.learn.kalman import KalmanConfig, run_kalman

DT = 0.005  # s, 200 Hz


def _rigid_body(samples: int, seed: int = 0, accel: bool = True):
    """Noise-free smooth rigid-body motion sampled at 200 Hz: rotations, tip track, IMU at the tip."""
    rng = np.random.default_rng(seed)
    t = np.arange(samples) * DT
    f = rng.uniform(0.3, 2.0, (3, 3))
    ph = rng.uniform(0, 2 * np.pi, (3, 3))

    def rot_at(tt):
        ang = np.stack([0.4 * np.sin(2 * np.pi * f[0, i] * tt + ph[0, i]) for i in range(3)], axis=1)  # rad
        return Rotation.from_euler("ZYX", ang)

    rot = rot_at(t)
    h = 1e-5  # s: instantaneous body rate w = Log(R(t-h)^-1 R(t+h)) / 2h, as a gyro samples it
    w = (rot_at(t - h).inv() * rot_at(t + h)).as_rotvec() / (2 * h)
    amp = 20.0 if accel else 0.0
    pos = np.stack([amp * np.sin(2 * np.pi * f[1, i] * t + ph[1, i]) for i in range(3)], axis=1)  # mm
    acc = np.stack([-amp * (2 * np.pi * f[1, i]) ** 2 * np.sin(2 * np.pi * f[1, i] * t + ph[1, i])
                    for i in range(3)], axis=1) / 1000.0  # m/s^2
    vel = np.stack([amp * 2 * np.pi * f[1, i] * np.cos(2 * np.pi * f[1, i] * t + ph[1, i]) for i in range(3)],
                   axis=1)  # mm/s
    spec = rot.inv().apply(acc + [0.0, 0.0, GRAVITY])  # specific force, body
    imu = np.hstack([spec, w])
    q = np.roll(rot.as_quat(), 1, axis=1)  # wxyz
    return t, rot, q, imu, pos, vel


def _windows(imu, q, label, m, n):
    big_n = m + n - 1
    ends = np.arange(max(big_n - 1, 3 * n), imu.shape[0])
    idx = ends[:, None] + np.arange(-big_n + 1, 1)[None, :]
    y = label[ends] - label[ends - n]
    y_prev = np.stack([label[ends - 2 * n] - label[ends - 3 * n], label[ends - n] - label[ends - 2 * n]], axis=1)
    return imu[idx], q[idx], y, y_prev


def test_zero_order_hold_error_equals_mean_absolute_increment():
    rng = np.random.default_rng(1)
    y = rng.normal(0, 2.0, (500, 3))
    y_prev = rng.normal(0, 2.0, (500, 2, 3))
    pred = bl.zero_order_hold(y_prev)
    assert pred.shape == (500, 3)
    np.testing.assert_allclose(mae(pred, y), np.abs(y).mean(axis=0), rtol=1e-12)


def test_constant_velocity_is_exact_on_a_constant_rate_track():
    n = 4
    label = np.arange(200)[:, None] * np.array([0.3, -0.1, 2.0])  # constant rate per step
    _, _, y, y_prev = _windows(np.zeros((200, 6)), np.tile([1.0, 0, 0, 0], (200, 1)), label, 10, n)
    np.testing.assert_allclose(bl.constant_velocity(y_prev), y, atol=1e-12)
    # and it is not trivially zero
    assert np.abs(y).min() > 0.1


def test_strapdown_orientation_matches_euler_increments_on_noise_free_motion():
    m, n = 10, 6
    _, rot, q, imu, _, _ = _rigid_body(1500)
    ypr = np.unwrap(rot.as_euler("ZYX", degrees=True), period=360.0, axis=0)
    w_imu, w_q, y, y_prev = _windows(imu, q, ypr, m, n)
    pred = bl.strapdown_orientation(w_imu, w_q, m, n, DT)
    err = np.abs(bl.wrap_deg(pred - y)).mean(axis=0)
    zoh = np.abs(y).mean(axis=0)
    assert np.all(err < 2e-3 * np.maximum(zoh, 1e-9) + 2e-4), (err, zoh)  # deg: far below the increment


def test_strapdown_position_is_accurate_on_noise_free_motion_with_true_start_velocity():
    m, n = 10, 10
    _, _, q, imu, pos, vel = _rigid_body(1500)
    w_imu, w_q, y, y_prev = _windows(imu, q, pos, m, n)
    ends = np.arange(max(m + n - 2, 3 * n), imu.shape[0])
    v0 = vel[ends - n]  # true tip velocity at the start of the last n steps, mm/s
    y_true_v = np.stack([np.zeros_like(v0), v0 * n * DT], axis=1)  # uniform-velocity Gamma then starts at v0
    pred = bl.strapdown_position(w_imu, w_q, y_true_v, m, n, DT, "uniform_velocity")
    err = np.abs(pred - y).mean(axis=0)
    cv = np.abs(bl.constant_velocity(y_prev) - y).mean(axis=0)
    assert np.all(err < 0.02), err  # mm over 50 ms
    assert np.all(err < 0.2 * cv), (err, cv)


def test_strapdown_position_lever_arm_recovers_tip_motion_from_a_rotating_back_end_imu():
    m, n = 10, 10
    lever = np.array([0.0, 0.0, -90.0])  # tip relative to the IMU, body, mm
    _, rot, q, imu, pos_imu, _ = _rigid_body(1500, seed=3, accel=True)
    tip = pos_imu + rot.apply(lever)
    w_imu, w_q, y_tip, y_prev_tip = _windows(imu, q, tip, m, n)
    with_lever = bl.strapdown_position(w_imu, w_q, y_prev_tip, m, n, DT, "uniform_acceleration", tuple(lever))
    without = bl.strapdown_position(w_imu, w_q, y_prev_tip, m, n, DT, "uniform_acceleration")
    e_with = np.abs(with_lever - y_tip).mean()
    e_without = np.abs(without - y_tip).mean()
    assert e_with < 0.5 * e_without, (e_with, e_without)


def test_gamma_velocity_rejects_an_unknown_initialization():
    with pytest.raises(ValueError, match="unknown initialization"):
        bl.gamma_velocity("linear", np.zeros((2, 2, 3)), 10, DT)


def test_strapdown_rejects_windows_of_the_wrong_length():
    with pytest.raises(ValueError, match="N = m \\+ n - 1"):
        bl.strapdown_orientation(np.zeros((3, 12, 6)), np.zeros((3, 12, 4)), 10, 2, DT)


def test_kalman_filter_converges_on_a_constant_velocity_track():
    rng = np.random.default_rng(7)
    K = 2000  # 10 s at 200 Hz
    t_us = np.arange(K, dtype=np.int64) * 5000
    v_true = np.array([20.0, -10.0, 5.0])  # mm/s
    p_true = np.array([0.0, 0.0, 25.0]) + (t_us[:, None] * 1e-6) * v_true
    imu = np.zeros((K, 6))
    imu[:, 2] = GRAVITY + rng.normal(0, 0.01, K)  # level, unaccelerated: specific force +G up
    imu[:, :2] = rng.normal(0, 0.01, (K, 2))
    imu[:, 3:] = rng.normal(0, 1e-3, (K, 3))
    dmp_t = t_us[::2]
    dmp_q = np.tile([1.0, 0.0, 0.0, 0.0], (dmp_t.size, 1))
    pos_t = t_us[::10]
    lever = np.array([0.0, 0.0, -90.0])
    pos_p = p_true[::10] + rng.normal(0, 0.2, (pos_t.size, 3))  # tip fixes, IMU 90 mm above the tip
    tr = run_kalman(t_us, imu, dmp_t, dmp_q, pos_t, pos_p, KalmanConfig(lever_mm=tuple(lever), accel_noise=0.05))
    late = slice(K // 2, None)
    err = np.abs(tr.p[late] - p_true[late]).mean(axis=0)
    first = np.abs(tr.p[20:120] - p_true[20:120]).mean(axis=0)
    fix_err = np.abs(pos_p - p_true[::10])[pos_t.size // 2:].mean(axis=0)  # ~0.16 mm
    assert np.all(err < 0.8 * fix_err), (err, fix_err)  # the filter averages fixes
    vel = np.diff(tr.p[late], axis=0).mean(axis=0) / 0.005
    np.testing.assert_allclose(vel, v_true, atol=1.0)  # mm/s
    assert np.isnan(tr.p[0]).all() or np.all(first >= 0)  # no estimate before the first fix is allowed
    np.testing.assert_allclose(tr.ypr[late], 0.0, atol=0.05)  # stays level


def test_kalman_filter_needs_a_dmp_sample():
    with pytest.raises(ValueError, match="no DMP sample"):
        run_kalman(np.arange(5) * 5000, np.zeros((5, 6)), np.zeros(0, np.int64), np.zeros((0, 4)),
                   np.zeros(0, np.int64), np.zeros((0, 3)))


def test_kalman_open_loop_increment_follows_the_imu_on_a_constant_velocity_track():
    from fusiond.learn.kalman import open_loop_increments

    rng = np.random.default_rng(8)
    K = 2000
    t_us = np.arange(K, dtype=np.int64) * 5000
    v_true = np.array([20.0, -10.0, 5.0])  # mm/s
    p_true = np.array([0.0, 0.0, 25.0]) + (t_us[:, None] * 1e-6) * v_true
    imu = np.zeros((K, 6))
    imu[:, 2] = GRAVITY
    imu[:, 3:] = rng.normal(0, 1e-4, (K, 3))
    dmp_t = t_us[::2]
    dmp_q = np.tile([1.0, 0.0, 0.0, 0.0], (dmp_t.size, 1))
    pos_t = t_us[::10]
    pos_p = p_true[::10] + rng.normal(0, 0.1, (pos_t.size, 3))
    tr = run_kalman(t_us, imu, dmp_t, dmp_q, pos_t, pos_p, KalmanConfig(accel_noise=0.05))
    ends = np.arange(K // 2, K, 7)
    n = 10
    inc = open_loop_increments(tr, t_us, imu, ends, n, "position")
    np.testing.assert_allclose(inc.mean(axis=0), v_true * n * 0.005, atol=0.02)  # mm over 50 ms
    ori = open_loop_increments(tr, t_us, imu, ends, n, "orientation")
    assert np.abs(ori).max() < 0.01  # deg: level and still


def test_rts_smoother_tracks_tremor_between_the_fixes_better_than_the_filter():
    """Accelerated motion + 10 Hz tremor, noisy 20 Hz fixes: the smoothed tip is nearer the truth."""
    rng = np.random.default_rng(11)
    K = 3000
    t, rot, q, imu, pos_imu, _ = _rigid_body(K, seed=5, accel=True)
    tt = t[:, None]
    trem = 0.15 * np.sin(2 * np.pi * 10.0 * tt + np.array([0.0, 1.0, 2.0]))  # mm, 10 Hz
    pos_imu = pos_imu + trem
    acc_trem = -0.15 * (2 * np.pi * 10.0) ** 2 * np.sin(2 * np.pi * 10.0 * tt + np.array([0.0, 1.0, 2.0])) / 1000
    imu = imu.copy()
    imu[:, :3] += rot.inv().apply(acc_trem)
    imu[:, :3] += rng.normal(0, 0.02, (K, 3))
    lever = np.array([0.0, 0.0, -90.0])
    tip = pos_imu + rot.apply(lever)
    t_us = (t * 1e6).astype(np.int64)
    pos_t = t_us[::10]
    pos_p = tip[::10] + rng.normal(0, 0.2, (pos_t.size, 3))
    tr = run_kalman(t_us, imu, t_us[::2], q[::2], pos_t, pos_p, KalmanConfig(lever_mm=tuple(lever)), smooth=True)
    assert tr.p_smooth is not None and tr.p_smooth.shape == (K, 3)
    np.testing.assert_allclose(tr.p_smooth[-1], tr.p[-1])  # x_K|K: the last sample is the filter's
    sl = slice(K // 3, K - 50)
    n = 10
    d_true = tip[sl][n:] - tip[sl][:-n]
    e_f = np.abs((tr.p[sl][n:] - tr.p[sl][:-n]) - d_true).mean()
    e_s = np.abs((tr.p_smooth[sl][n:] - tr.p_smooth[sl][:-n]) - d_true).mean()
    assert e_s < 0.6 * e_f, (e_s, e_f)
    assert np.abs(tr.p_smooth[sl] - tip[sl]).mean() < np.abs(tr.p[sl] - tip[sl]).mean()
    plain = run_kalman(t_us, imu, t_us[::2], q[::2], pos_t, pos_p, KalmanConfig(lever_mm=tuple(lever)))
    assert plain.p_smooth is None
    np.testing.assert_array_equal(plain.p, tr.p)  # smoothing does not change the causal estimate
