"""Unit behaviours of the tracker's pieces: Euler/quaternion helper, rolling window, recent fixes, tick history."""

from __future__ import annotations

import numpy as np
import pytest

from fusiond.core.history import APPLIED, STOPPED, TOO_OLD, TickHistory
from fusiond.core.buffers import RecentFixes, Ring
from fusiond.core.poses import ypr_to_quat
from fusiond.protocol.messages import quat_to_ypr_deg


@pytest.mark.parametrize("ypr", [(0, 0, 0), (30, 10, -5), (-170, -40, 60), (179.5, 5, 0), (90, 0, 90)])
def test_ypr_to_quat_inverts_quat_to_ypr(ypr):
    q = ypr_to_quat(*ypr)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    back = quat_to_ypr_deg(q)
    d = np.array(back) - np.array(ypr)
    d[0] = (d[0] + 180) % 360 - 180
    assert np.max(np.abs(d)) < 1e-9


def test_ring_window_is_contiguous_and_oldest_first():
    r = Ring(3, 2)
    for k in range(7):
        r.push((k, -k))
        w = r.window()
        assert w.flags.c_contiguous
        assert w[-1, 0] == k
    assert r.window()[:, 0].tolist() == [4.0, 5.0, 6.0]
    r.fill(np.array([[10, 0], [11, 0], [12, 0], [13, 0]], dtype=np.float32))
    assert r.window()[:, 0].tolist() == [11.0, 12.0, 13.0]
    r.push((14, 0))
    assert r.window()[:, 0].tolist() == [12.0, 13.0, 14.0]


def test_fixes_interpolate_and_extrapolate_linearly():
    f = RecentFixes()
    f.add(2000, np.array([2.0, 0, 0]))
    f.add(0, np.array([0.0, 0, 0]))  # out of order: kept sorted
    assert f.t == [0, 2000]
    assert f.at(1000)[0] == pytest.approx(1.0)
    assert f.at(3000)[0] == pytest.approx(3.0)
    assert f.at(-1000)[0] == pytest.approx(-1.0)


def _history_line(n=10, dt=5000):
    h = TickHistory(64)
    for k in range(n):
        h.push(k * dt, (k * 1.0, 0, 0), (0, 0, 0), (1.0, 0, 0), (0, 0, 0), anch_p=False, anch_o=False)
    return h


def test_reanchor_interpolates_between_ticks_and_shifts_the_rest():
    h = _history_line()
    # track at t = 22500 (between ticks 4 and 5) is x = 4.5; the fix says 6.5 -> c = +2
    code, c, _ = h.reanchor(0, 22_500, np.array([6.5, 0, 0]), 2500, wrap_yaw=False)
    assert code == APPLIED
    assert c[0] == pytest.approx(2.0)
    x = h.val[0, : h.n, 0]
    assert x[:5].tolist() == [0, 1, 2, 3, 4]  # before the fix: untouched
    assert np.allclose(x[5:], np.arange(5, 10) + 2.0)
    assert h.anch[0, 5] and not h.anch[0, 4]


def test_reanchor_stops_at_a_newer_anchored_tick():
    h = _history_line()
    code, _, _ = h.reanchor(0, 40_000, np.array([8.0, 0, 0]), 2500, wrap_yaw=False)  # newer fix first, at tick 8
    assert code == APPLIED
    code, c, _ = h.reanchor(0, 10_000, np.array([3.0, 0, 0]), 2500, wrap_yaw=False)  # then an older one, at tick 2
    assert code == STOPPED
    x = h.val[0, : h.n, 0]
    assert np.allclose(x[2:8], np.arange(2, 8) + 1.0)  # shifted by c = 1 up to the anchored tick
    assert np.allclose(x[8:], [8.0, 9.0])  # the newer fix still rules from its tick on


def test_reanchor_refuses_fixes_older_than_history():
    h = _history_line()
    code, _, _ = h.reanchor(0, -10_000, np.array([0.0, 0, 0]), 2500, wrap_yaw=False)
    assert code == TOO_OLD


def test_reanchor_wraps_the_yaw_correction():
    h = TickHistory(8)
    for k in range(4):
        h.push(k * 5000, (0, 0, 0), (179.0 + k, 0, 0), (0, 0, 0), (1.0, 0, 0), anch_p=False, anch_o=False)
    # track yaw at tick 2 is 181 (unwrapped); a fix of -178 is 182: correction +1, not -359
    code, c, _ = h.reanchor(1, 10_000, np.array([-178.0, 0, 0]), 2500, wrap_yaw=True)
    assert code == APPLIED and c[0] == pytest.approx(1.0)


def test_history_compacts_and_stays_time_ordered():
    h = TickHistory(4)
    for k in range(30):
        h.push(k, (k, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), anch_p=False, anch_o=False)
    assert 4 <= h.n <= 8
    t = h.t[: h.n]
    assert np.all(np.diff(t) == 1) and t[-1] == 29


def test_smoothed_fixes_follow_a_quadratic_and_measure_the_fix_noise():
    rng = np.random.default_rng(3)
    f = RecentFixes()
    for k in range(12):  # 20 Hz fixes on p(t) = 1 + 2 t + 3 t^2 (mm, t in s), no noise
        t = k * 50_000
        x = t * 1e-6
        f.add(t, np.array([1 + 2 * x + 3 * x * x, 0.0, -x]))
    res = np.zeros(3)
    out = f.smooth_at([400_000, 500_000], 1e6, resid=res)
    assert out[0, 0] == pytest.approx(1 + 0.8 + 0.48, abs=1e-9)
    assert out[1, 2] == pytest.approx(-0.5, abs=1e-9)
    assert np.all(res < 1e-18)
    g = RecentFixes()
    for k in range(12):
        g.add(k * 50_000, rng.normal(0.0, 0.3, 3))
    g.smooth_at([0], 1e6, resid=res)
    assert np.all((res > 0.02) & (res < 0.3))  # sigma^2 = 0.09 mm^2, 9 degrees of freedom
    assert RecentFixes().smooth_at([0], 1e6) is None  # too few fixes: the caller falls back to lines


def test_fusion_config_names_bad_deviation_settings():
    from fusiond.core.fusion import FusionConfig

    for key, bad in (("fix_gain_min", 1.5), ("fix_noise_fixes", 0), ("coast_tau_s", -1.0),
                     ("gamma_smooth_s", -0.1), ("reinit_on_fix", 1), ("gyro_delay_ms", 80.0),
                     ("dmp_lag_prior_ms", 500.0), ("dmp_lag_estimate", "yes"), ("estimator", "kalman"),
                     ("lever_arm_mm", (0.0, 90.0)), ("stereo_sigma_mm", 0.0), ("gate_chi2", -1.0),
                     ("imu_link_latency_ms", -0.1)):
        with pytest.raises(ValueError, match=key):
            FusionConfig(**{key: bad})
    paper = FusionConfig.paper()
    assert not paper.reinit_on_fix and not paper.dmp_lag_estimate and paper.estimator == "cascade"
    assert FusionConfig.paper(seed=3).seed == 3
