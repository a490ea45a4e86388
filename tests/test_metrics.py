import numpy as np
from scipy.spatial.transform import Rotation

from fusiond.metrics import hold_newest, orientation_error_deg, pose_errors, xyzw_to_wxyz


def _track(k=200, seed=0):
    rng = np.random.default_rng(seed)
    ts = np.arange(k, dtype=np.int64) * 5000
    p = np.cumsum(rng.normal(0, 0.1, (k, 3)), axis=0)
    rv = np.cumsum(rng.normal(0, 0.01, (k, 3)), axis=0)
    q = xyzw_to_wxyz(Rotation.from_rotvec(rv).as_quat())
    return ts, p, q


def test_identical_trajectories_score_zero():
    ts, p, q = _track()
    e = pose_errors(ts, p, q, ts, p, q)
    assert e["n"] == len(ts)
    assert e["pos_mae_mm"] < 1e-12 and e["ori_mae_deg"] < 1e-6


def test_position_offset_shows_as_mae_per_axis():
    ts, p, q = _track()
    e = pose_errors(ts, p + [0.3, 0.0, -0.6], q, ts, p, q)
    np.testing.assert_allclose(e["pos_mae_axis_mm"], [0.3, 0.0, 0.6], atol=1e-9)
    np.testing.assert_allclose(e["pos_mae_mm"], 0.3, atol=1e-9)


def test_constant_rotation_offset_is_removed_only_when_aligning():
    ts, p, q = _track()
    c = Rotation.from_euler("ZYX", [5.0, 1.0, -2.0], degrees=True)
    q_off = xyzw_to_wxyz((c * Rotation.from_quat(q[:, [1, 2, 3, 0]])).as_quat())
    assert np.mean(orientation_error_deg(q_off, q, align=True)) < 1e-6
    assert np.mean(orientation_error_deg(q_off, q, align=False)) > 4.0


def test_world_and_body_offsets_are_both_removed_when_aligning_both():
    ts, p, q = _track(k=400)
    rv = np.cumsum(np.random.default_rng(3).normal(0, 0.05, (400, 3)), axis=0)  # turns of several degrees
    q = xyzw_to_wxyz(Rotation.from_rotvec(rv).as_quat())
    cw = Rotation.from_euler("ZYX", [30.0, 0.0, 0.0], degrees=True)
    cb = Rotation.from_euler("ZYX", [0.5, 2.0, -1.5], degrees=True)
    q_off = xyzw_to_wxyz((cw * Rotation.from_quat(q[:, [1, 2, 3, 0]]) * cb).as_quat())
    assert np.mean(orientation_error_deg(q_off, q, align="both")) < 1e-5
    assert np.mean(orientation_error_deg(q_off, q, align=True)) > 0.5  # a body-side offset is not world-side


def test_reference_outside_its_span_is_not_scored():
    ts, p, q = _track()
    e = pose_errors(ts + 500_000, p, q, ts, p, q)
    assert e["n"] == int(np.sum(ts + 500_000 <= ts[-1]))


def test_hold_newest_takes_latest_available_and_skips_nan():
    avail = np.array([10, 20, 30])
    vals = np.array([[1.0], [np.nan], [3.0]])
    held, ok = hold_newest(np.array([5, 10, 25, 35]), avail, vals)
    assert ok.tolist() == [False, True, True, True]
    assert held[1:, 0].tolist() == [1.0, 1.0, 3.0]
