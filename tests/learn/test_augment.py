"""The mirror augmentation (fusiond.learn.augment) against an independently mirrored motion.

A fast, smooth rigid-body motion (turns up to ~300 deg/s) is built; its mirror image is built from scratch
(orientation ``S R S``, world acceleration ``S acc``, ``S = diag(1, -1, 1)``), and the IMU rows, the gyro found
from the mirrored orientations, the ``ag_up`` features and the ``[yaw, pitch, roll]`` labels of the mirror are
computed the way the original's are.  The augmentation's sign maps applied to the original must give them.
"""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fusiond.core.features import feature_rows
from fusiond.learn.augment import (IMU_SIGNS, QUAT_SIGNS, mirror_features, mirror_labels, mirror_windows)
from fusiond.learn.config import ModelConfig, TrainConfig
from fusiond.learn.labels import quat_wxyz_to_ypr_deg
from fusiond.learn.train import fit
from fusiond.shared import wrap180_array as wrap_deg

G = 9.80665
DT = 0.005
S = np.diag([1.0, -1.0, 1.0])


def _motion(seed=0, samples=600):
    """Orientations (Rotation, body -> ENU) and ENU accelerations of a fast smooth motion."""
    rng = np.random.default_rng(seed)
    t = np.arange(samples) * DT
    ypr = np.zeros((samples, 3))
    for amp in (np.radians([120.0, 35.0, 60.0]), np.radians([40.0, 15.0, 30.0])):
        f, ph = rng.uniform(0.3, 0.9, 3), rng.uniform(0, 2 * np.pi, 3)
        ypr += amp * np.sin(2 * np.pi * f * t[:, None] + ph)
    ypr[:, 0] += np.radians(200.0) * t  # a steady turn on top
    acc = 3.0 * np.sin(2 * np.pi * rng.uniform(0.3, 2.0, 3) * t[:, None] + rng.uniform(0, 6, 3))
    return Rotation.from_euler("ZYX", ypr), acc


def _imu(rot, acc):
    """[a, g] body rows: specific force, and the body rate of each step (R_k^T R_{k+1} = exp([g_k] dt))."""
    a = rot.inv().apply(acc + [0.0, 0.0, G])
    g = (rot[:-1].inv() * rot[1:]).as_rotvec() / DT
    return np.hstack([a[:-1], g])


def _wxyz(rot):
    return np.roll(rot.as_quat(), 1, axis=1)


def _mirrored(rot, acc):
    return Rotation.from_matrix(S @ rot.as_matrix() @ S), acc @ S


def test_the_mirrored_motion_gives_the_sign_mapped_imu_features_and_quaternions():
    rot, acc = _motion()
    rot_m, acc_m = _mirrored(rot, acc)
    imu, imu_m = _imu(rot, acc), _imu(rot_m, acc_m)
    assert np.degrees(np.abs(imu[:, 3:]).max()) > 200  # fast turns: where the fine-tune loses
    assert np.allclose(imu * np.asarray(IMU_SIGNS), imu_m, atol=1e-9)  # a -> S a, g -> -S g
    q, q_m = _wxyz(rot), _wxyz(rot_m)
    q_map = q * np.asarray(QUAT_SIGNS)
    assert np.allclose(np.abs(np.sum(q_map * q_m, axis=1)), 1.0, atol=1e-9)  # (w, -x, y, -z), up to sign
    x = feature_rows("ag_up", imu, q[:-1]).astype(np.float64)
    x_m = feature_rows("ag_up", imu_m, q_m[:-1]).astype(np.float64)
    assert np.allclose(mirror_features("ag_up", x), x_m, atol=1e-5)  # float32 features
    assert np.allclose(mirror_features("ag", x[:, :6]), x_m[:, :6], atol=1e-5)
    xt = torch.from_numpy(x)
    assert torch.allclose(mirror_features("ag_up", xt), torch.from_numpy(x_m), atol=1e-5)


def test_the_mirrored_motion_gives_the_sign_mapped_yaw_pitch_roll_and_increments():
    rot, acc = _motion(seed=1)
    rot_m, _ = _mirrored(rot, acc)
    ypr = np.unwrap(quat_wxyz_to_ypr_deg(_wxyz(rot)), period=360.0, axis=0)
    ypr_m = np.unwrap(quat_wxyz_to_ypr_deg(_wxyz(rot_m)), period=360.0, axis=0)
    assert np.allclose(wrap_deg(mirror_labels(ypr) - ypr_m), 0.0, atol=1e-7)  # (-yaw, pitch, -roll), exactly
    for n in (2, 10):  # the windows' n-step increments, wrapped as windows.py wraps them
        y = wrap_deg(ypr[n:] - ypr[:-n])
        y_m = wrap_deg(ypr_m[n:] - ypr_m[:-n])
        assert np.abs(y).max() > 1.0
        assert np.allclose(mirror_labels(y), y_m, atol=1e-7)


def test_the_strapdown_of_the_mirrored_gyro_from_the_mirrored_start_gives_the_mirrored_labels():
    rot, acc = _motion(seed=2)
    imu = _imu(rot, acc)
    g_m = (imu * np.asarray(IMU_SIGNS))[:, 3:]  # the augmentation's gyro, integrated
    r = Rotation.from_quat(np.roll(_wxyz(rot)[0] * np.asarray(QUAT_SIGNS), -1))  # the augmentation's start
    out = [r]
    for w in g_m:
        out.append(out[-1] * Rotation.from_rotvec(w * DT))
    integ = Rotation.concatenate(out)
    ypr = np.unwrap(quat_wxyz_to_ypr_deg(_wxyz(rot)), period=360.0, axis=0)
    ypr_i = np.unwrap(quat_wxyz_to_ypr_deg(_wxyz(integ)), period=360.0, axis=0)
    n = 2
    assert np.allclose(mirror_labels(wrap_deg(ypr[n:] - ypr[:-n])), wrap_deg(ypr_i[n:] - ypr_i[:-n]), atol=1e-6)


def test_mirror_windows_maps_every_field_and_twice_is_the_identity():
    rng = np.random.default_rng(0)
    w = SimpleNamespace(imu=rng.normal(size=(5, 11, 6)).astype(np.float32), q=rng.normal(size=(5, 11, 4)).astype(np.float32),
                        y=rng.normal(size=(5, 3)).astype(np.float32), y_prev=rng.normal(size=(5, 2, 3)).astype(np.float32),
                        y0=rng.normal(size=(5, 3)).astype(np.float32), y_truth=rng.normal(size=(5, 3)).astype(np.float32),
                        t_end=np.arange(5), recording=np.zeros(5, np.int32), dev=None)

    @dataclasses.dataclass
    class W:
        imu: np.ndarray; q: np.ndarray; y: np.ndarray; y_prev: np.ndarray; y0: np.ndarray; y_truth: np.ndarray
        t_end: np.ndarray; recording: np.ndarray; dev: object = None

    win = W(**vars(w))
    m = mirror_windows(win)
    assert np.array_equal(m.y[:, 1], win.y[:, 1]) and np.array_equal(m.y[:, 0], -win.y[:, 0])
    x, x_m = feature_rows("ag_up", win.imu, win.q), feature_rows("ag_up", m.imu, m.q)
    assert np.allclose(mirror_features("ag_up", x), x_m, atol=1e-6)
    mm = mirror_windows(m)
    for f in ("imu", "q", "y", "y_prev", "y0", "y_truth"):
        assert np.array_equal(getattr(mm, f), getattr(win, f)), f


def test_the_mirror_option_is_off_by_default_seeded_and_orientation_only():
    from tests.learn.test_train import _toy_init, toy_splits

    assert TrainConfig().augment == "none"
    with pytest.raises(ValueError):
        TrainConfig(augment="flip")
    cfg = ModelConfig("orientation", m=4, n=2, hidden=8, features="ag_up")
    splits = toy_splits("orientation", cfg.m, cfg.n, samples=800)
    tcfg = TrainConfig(epochs=2, batch=64, threads=1, seed=5, augment="mirror")
    lines = []
    a = fit(splits, cfg, tcfg, progress=False, log=lines.append)[1]
    b = fit(splits, cfg, tcfg, progress=False, log=lambda *_: None)[1]
    none = fit(splits, cfg, dataclasses.replace(tcfg, augment="none"), progress=False, log=lambda *_: None)[1]
    assert any(line.startswith("augment: mirror") for line in lines), lines
    assert [h["val_loss"] for h in a] == [h["val_loss"] for h in b]
    assert [h["val_loss"] for h in a] != [h["val_loss"] for h in none]
    old = toy_splits("orientation", cfg.m, cfg.n, samples=1600, seed=3).train  # with rehearsal: still mirrored
    init = _toy_init(cfg, toy_splits("orientation", cfg.m, cfg.n, samples=800, seed=3))
    rt = dataclasses.replace(tcfg, rehearsal=0.5, init_stats="refit")
    r_aug = fit(splits, cfg, rt, progress=False, log=lambda *_: None, init=init, rehearsal=old)[1]
    r_none = fit(splits, cfg, dataclasses.replace(rt, augment="none"), progress=False, log=lambda *_: None, init=init,
                 rehearsal=old)[1]
    assert [h["val_loss"] for h in r_aug] != [h["val_loss"] for h in r_none]
    assert TrainConfig.from_dict(tcfg.to_dict()).augment == "mirror"  # recorded with the recipe's train values
    pcfg = ModelConfig("position", m=4, n=2, k=2, hidden=8, features="enu")
    with pytest.raises(ValueError, match="orientation cells only"):
        fit(toy_splits("position", pcfg.m, pcfg.n, samples=800), pcfg, tcfg, progress=False, log=lambda *_: None)
