"""Acceptance: a stylus held still and level gives gravity, the configured noise, and the nominal rates."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fusiond.sim import SimConfig, simulate
from fusiond.sim.config import GRAVITY, Range, fixed

DURATION = 20.0


@pytest.fixture(scope="module")
def rest():
    base = SimConfig().at_rest()
    cfg = replace(base, imu=replace(base.imu, scale_tol=fixed(0.0), cross_axis=fixed(0.0)),
                  stereo=replace(base.stereo, occlusions_per_min=Range(20.0, 20.0, 20.0)))
    return cfg, simulate(11, DURATION, config=cfg)


def test_accelerometer_mean_at_rest_is_gravity_within_configured_bias(rest, streams):
    cfg, s = rest
    a = streams(s)["imu"]["a"]
    bound = cfg.imu.accel_bias_residual_mg.hi * 1e-3 * GRAVITY  # calibrated residual, m/s^2
    sem = 4 * a.std(axis=0) / np.sqrt(len(a))
    err = a.mean(axis=0) - np.array([0.0, 0.0, GRAVITY])
    assert np.all(np.abs(err) <= bound + sem), (err, bound)
    # and it is the bias this session drew (plus g-free terms: scale and cross-axis are off here)
    np.testing.assert_allclose(err, s.params[0]["imu"]["accel_bias_mps2"], atol=float(sem.max()) + 2e-3)


def test_noise_std_at_rest_matches_configured_densities(rest, streams):
    cfg, s = rest
    imu = streams(s)["imu"]
    p = s.params[0]["imu"]
    lo, hi = cfg.imu.accel_noise_ug_rthz.lo, cfg.imu.accel_noise_ug_rthz.hi
    assert lo <= p["accel_noise_density"] / (1e-6 * GRAVITY) <= hi
    for key, sigma in (("a", p["accel_sigma_d"]), ("g", p["gyro_sigma_d"])):
        x = imu[key] - imu[key].mean(axis=0)
        std = x.std(axis=0)
        assert np.all(np.abs(std / sigma - 1.0) < 0.10), (key, std, sigma)
    # sigma_d = density * sqrt(rate)
    assert p["accel_sigma_d"] == pytest.approx(p["accel_noise_density"] * np.sqrt(cfg.imu_rate_hz))


def test_imu_dmp_and_stereo_run_at_their_nominal_rates(rest, streams):
    cfg, s = rest
    st = streams(s)
    drift = s.params[0]["inertial_clock"]["drift_ppm"] * 1e-6
    for name, rate in (("imu", 200.0), ("dmp", 100.0), ("pos", 20.0)):
        seq, ts = st[name]["seq"], st[name]["ts"]
        assert abs(len(seq) - rate * DURATION) <= max(3, 0.005 * rate * DURATION), name
        # period on the sender clock from consecutive seqs: 1/rate (the controller's own clock)
        dts = np.diff(ts) / np.diff(seq)
        assert np.median(dts) == pytest.approx(1e6 / rate, rel=1e-3), name
    # on the daemon clock the DMP period is 1/100 s stretched by the inertial clock drift
    dmp = st["dmp"]
    assert np.median(np.diff(dmp["ts"])) / (1 + drift) == pytest.approx(1e4, abs=2)


def test_occlusions_are_sent_as_nil(rest, streams):
    _, s = rest
    msgs = streams(s)["pos"]["msgs"]
    nil = [m for m in msgs if m.p is None]
    seen = [m for m in msgs if m.p is not None]
    assert nil and seen
    assert all(m.e is None and m.n == 0 for m in nil)
    assert all(m.e is not None and m.e >= 0 and m.n >= 1 for m in seen)
    # a nil run lasts at least one frame and at most the longest gap (2 s) + one frame
    flags = np.array([m.p is None for m in msgs], dtype=int)
    edges = np.flatnonzero(np.diff(np.r_[0, flags, 0]))
    runs = edges[1::2] - edges[::2]
    assert runs.max() <= 2.0 * 20 + 2


def test_still_stylus_truth_is_constant_and_level(rest, streams):
    _, s = rest
    tr = streams(s)["truth"]
    assert np.ptp(tr["p"], axis=0).max() == 0.0
    np.testing.assert_allclose(tr["q"], np.tile([1.0, 0, 0, 0], (len(tr["q"]), 1)))
    assert np.abs(tr["vel"]).max() == 0.0 and np.abs(tr["w"]).max() == 0.0
