"""Sensor models: DLPF, DMP (latency, wander, Q30), stereo noise and latency, controller clocks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import signal
from scipy.spatial.transform import Rotation

from fusiond.sim import SimConfig, simulate
from fusiond.sim.config import DLPF_ACCEL, DLPF_GYRO, ConfigError, ControllerClockConfig, Range, fixed
from fusiond.sim.dmp import hi16_read, q30_read, q30_words
from fusiond.sim.imu import dlpf_design
from fusiond.sim.session import _Stylus


@pytest.mark.parametrize("table", [DLPF_ACCEL, DLPF_GYRO], ids=["accel", "gyro"])
def test_dlpf_matches_datasheet_bandwidth_and_delay(table):
    for bw, delay_ms in table[1:]:
        b, a, pure = dlpf_design(bw, delay_ms * 1e-3)
        _, h = signal.freqz(b, a, worN=np.array([bw]), fs=1000.0)
        assert 20 * np.log10(abs(h[0])) == pytest.approx(-3.01, abs=0.05)
        gd = signal.group_delay((b, a), w=[1e-4])[1][0] * 1e-3 + pure
        assert gd == pytest.approx(delay_ms * 1e-3, abs=2e-5)


def test_gyro_output_lags_by_the_dlpf_delay():
    base = SimConfig(imu_rate_hz=1000.0).noise_free()
    cfg = replace(base, imu=replace(base.imu, dlpf_cfg=3))
    s = simulate(21, 4.0, config=cfg)
    from fusiond.protocol.codec import decode

    g = np.array([decode(d.data).g for d in s.datagrams if d.stream == "imu"])
    import msgpack

    w = np.array([msgpack.unpackb(d.data)["w"] for d in s.truth])
    lags = np.arange(0, 12)
    err = [np.abs(g[20 + L:] - w[20:len(w) - L]).mean() for L in lags]
    assert int(np.argmin(err)) == 5  # 4.8 ms at 1 kHz


def test_dmp_quaternion_is_the_firmwares_full_q30_reading(streams):
    s = simulate(3, 2.0)
    q = streams(s)["dmp"]["q"]
    assert np.all(np.abs(np.linalg.norm(q, axis=1) - 1.0) < 1e-6)  # renormalised, as the firmware does
    # the high 16 bits over 16384 would put every component on a 1/16384 grid; the full words do not
    assert (np.abs(q * 16384.0 - np.round(q * 16384.0)) > 1e-3).mean() > 0.9
    rng = np.random.default_rng(0)
    qs = rng.normal(size=(2000, 4))
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    np.testing.assert_allclose(q30_read(qs), qs, rtol=0, atol=2e-9)  # a Q30 step is 2^-30 = 9.3e-10
    assert np.abs(hi16_read(qs) - qs).max() > 3e-5  # what the 16-bit reading throws away (up to 6.1e-5)
    np.testing.assert_array_equal(q30_words(np.array([1.0, -0.5, 0.25, -1e-9, 2.0])),
                                  [2**30, -(2**29), 2**28, -1, 2**31 - 1])  # round, saturate at int32


def test_dmp_hi16_reading_is_i2cdevlibs_high_word_over_16384(streams):
    base = SimConfig()
    s = simulate(3, 2.0, config=replace(base, dmp=replace(base.dmp, reading="hi16")))
    q = streams(s)["dmp"]["q"]
    np.testing.assert_array_equal(q * 16384.0, np.round(q * 16384.0))
    assert np.all(np.abs(np.linalg.norm(q, axis=1) - 1.0) < 1e-3)
    np.testing.assert_array_equal(hi16_read(np.array([[1.0, -0.5, 0.25, -1e-9]])),
                                  [[1.0, -0.5, 0.25, -1.0 / 16384]])  # int32 >> 16 floors
    with pytest.raises(ConfigError, match="dmp.reading"):
        replace(base, dmp=replace(base.dmp, reading="q16"))


def test_dmp_reports_truth_from_latency_ago_with_its_misalignment(streams):
    base = SimConfig().noise_free()
    cfg = replace(base, dmp=replace(base.dmp, latency_ms=fixed(15.0), misalignment_deg=fixed(2.0)))
    seed = 4
    s = simulate(seed, 3.0, config=cfg)
    dmp = streams(s)["dmp"]
    sty = _Stylus(seed, 0, cfg)
    t = sty.instants(1, dmp["seq"] - sty.seq0[1])
    q_true = Rotation.from_quat(sty.motion.orientation(t - 0.015)[:, [1, 2, 3, 0]])
    q_now = Rotation.from_quat(sty.motion.orientation(t)[:, [1, 2, 3, 0]])
    q_dmp = Rotation.from_quat(dmp["q"][:, [1, 2, 3, 0]])
    mis = np.degrees((q_true.inv() * q_dmp).magnitude())
    np.testing.assert_allclose(mis, 2.0, atol=1e-6)
    assert np.degrees((q_now.inv() * q_dmp).magnitude()).max() > 2.5  # the latency shows while moving


def _yaw_error(seed: int, warmup: float, duration: float) -> tuple[np.ndarray, dict]:
    base = SimConfig().noise_free()
    cfg = replace(base, dmp=replace(SimConfig().dmp, warmup_s=warmup, noise=False, latency_ms=fixed(0.0),
                                    misalignment_deg=fixed(0.0), quantize=False))
    sty = _Stylus(seed, 0, cfg)
    t = np.arange(0.0, duration, 0.5)
    return sty.dmp.yaw_error_deg(t), sty.dmp.params


def test_cold_start_dmp_yaw_wanders_tens_of_degrees_then_drifts_slowly():
    e, p = _yaw_error(7, 0.0, 60.0)
    assert e[0] == 0.0
    assert 10.0 * 0.9 <= abs(e[30]) <= 40.0 + 1  # after 15 s most of the wander is there
    slope = (e[-1] - e[-41]) / 20.0 * 60.0  # deg/min over the last 20 s
    assert 0.1 * 0.9 <= abs(slope) <= 0.5 * 1.3


def test_warm_dmp_yaw_only_drifts_during_the_session():
    e, p = _yaw_error(7, 20.0, 60.0)
    assert abs(e).max() < 0.2 * abs(p["yaw_wander_deg"]) + 0.5


def test_stereo_noise_follows_the_depth_and_lateral_formulas(streams):
    base = SimConfig().at_rest()
    cfg = replace(base, randomize=False, stereo=replace(base.stereo, occlusions_per_min=fixed(0.0)))
    seed = 2
    s = simulate(seed, 60.0, config=cfg)
    p = streams(s)["pos"]["p"]
    sty = _Stylus(seed, 0, cfg)
    rig = sty.stereo
    pc = rig.to_camera(p)
    Z = rig.to_camera(np.array([cfg.workspace.center]))[0, 2]
    std = pc.std(axis=0)
    assert std[2] == pytest.approx(rig.depth_sigma_mm(Z), rel=0.12)
    # laterally the two images' errors average (at the rig's midline): Z / f sigma_u / sqrt(2)
    assert std[0] == pytest.approx(rig.lateral_sigma_mm(Z) / np.sqrt(2), rel=0.12)
    assert std[1] == pytest.approx(rig.lateral_sigma_mm(Z) / np.sqrt(2), rel=0.12)
    assert rig.f == pytest.approx(554.3, abs=0.5)
    # SENSORS example: 640x480, B 0.15 m, Z 0.4 m, 0.1 px -> 0.27 mm depth, 0.07 mm lateral
    assert rig.depth_sigma_mm(400.0) == pytest.approx(0.27, abs=0.01)
    assert rig.lateral_sigma_mm(400.0) == pytest.approx(0.072, abs=0.002)


def test_stereo_latency_is_tx_minus_ts(streams):
    s = simulate(3, 10.0)
    pos = streams(s)["pos"]
    lat = s.params[0]["stereo"]["latency_ms"] * 1e3
    assert np.median(pos["tx"] - pos["ts"]) == pytest.approx(lat, rel=0.05)
    assert 20e3 <= lat <= 60e3


def test_controllers_have_different_clocks(streams):
    s = simulate(13, 10.0)
    st = streams(s)
    p = s.params[0]
    off_imu = np.median(st["imu"]["arrival"] - st["imu"]["ts"])
    off_pos = np.median(st["pos"]["arrival"] - st["pos"]["ts"])
    assert abs(off_imu - off_pos) > 1e6  # seconds apart: different boots
    assert p["inertial_clock"]["boot_us"] != p["visual_clock"]["boot_us"]
    assert p["inertial_clock"]["drift_ppm"] != p["visual_clock"]["drift_ppm"]
    # the drift is visible: sender ts against true instants has slope 1 + drift
    tr = st["truth"]
    idx = np.searchsorted(tr["imu_seq"], st["imu"]["seq"])
    slope = np.polyfit((tr["ts"][idx] - tr["ts"][0]) * 1.0, st["imu"]["ts"] * 1.0 - st["imu"]["ts"][0], 1)[0]
    assert (slope - 1.0) * 1e6 == pytest.approx(p["inertial_clock"]["drift_ppm"], abs=3.0)  # ts jitter <= 100 us
    # arrival after transmission after sampling
    for k in ("imu", "dmp", "pos"):
        assert np.all(st[k]["tx"] >= st[k]["ts"])


def test_clock_restart_steps_ts_back_and_keeps_seq(streams):
    cfg = replace(SimConfig(), inertial_clock=ControllerClockConfig(restart_at_s=2.0, restart_to_s=1.0))
    s = simulate(1, 4.0, config=cfg)
    imu = streams(s)["imu"]
    jumps = np.flatnonzero(np.diff(imu["ts"]) < 0)
    assert len(jumps) == 1
    k = jumps[0] + 1
    assert abs(imu["ts"][k] - 1_000_000) < 10_000
    assert np.all(np.diff(imu["seq"]) >= 1)
    vis = streams(s)["pos"]["ts"]
    assert np.all(np.diff(vis) > 0)  # the visual controller is unaffected


@pytest.mark.parametrize("which", ["inertial", "visual"])
def test_controller_reboot_goes_silent_then_restarts_its_clock_and_seq(which):
    from fusiond.protocol.codec import decode

    ck = ControllerClockConfig(restart_at_s=2.0, restart_to_s=0.1, restart_silent_s=0.5, restart_seq=0)
    cfg = replace(SimConfig(), **{f"{which}_clock": ck})
    s = simulate(1, 4.0, config=cfg)
    mine = ("imu", "dmp") if which == "inertial" else ("pos",)
    for stream in ("imu", "dmp", "pos"):
        ms = [(d.arrival_us, decode(d.data)) for d in s.datagrams if d.stream == stream]
        t = np.array([(m.ts if stream in mine else 0) for _, m in ms])
        seq = np.array([m.seq for _, m in ms])
        arr = (np.array([a for a, _ in ms]) - s.t0_us) / 1e6
        if stream not in mine:
            assert np.all(np.diff(seq) > -100) and np.max(np.diff(arr)) < 0.3  # the other controller is unaffected
            continue
        back = np.flatnonzero(np.diff(seq) < -100)  # late duplicates step back by a few at most
        assert len(back) == 1
        k = int(back[0]) + 1  # the first datagram after the reboot
        assert seq[k] == 0 or seq[k] == 1  # counting again from 0 (sample 0 may be lost)
        assert abs(t[k] - 100_000) < 60_000  # the clock starts again at 0.1 s
        assert arr[k] - arr[k - 1] > 0.45  # 0.5 s of silence before it
        assert np.all(np.diff(seq[k:]) > -100)
