"""Motion families: general is today's simulator, each other family stays within its stated bounds."""

from __future__ import annotations

import hashlib
import json
import numpy as np
import pytest

from fusiond.sim import SimConfig, simulate
from fusiond.sim.config import FAMILIES, GRAVITY, ConfigError, DmpConfig, MotionConfig, family_config
from fusiond.sim.session import _Stylus

# sha256 of simulate(...) datagrams (stream, arrival_us, bytes; sensors then truth), computed with
# SimConfig() on the commit before motion families existed (71eeec5).  That simulator read the DMP
# quaternion as i2cdevlib does (high 16 bits / 16384), today's default reads all 32 bits as the
# firmware does, so the comparison sets dmp.reading = "hi16"; nothing else changed.
PRE_FAMILY_SHA256 = {
    (7, 3.0, 2, True): "f7b409cd33889b49c49b6214403dd003ca7316b98254ad7eeccc5747ae795736",
    (1, 3.0, 1, False): "1a8ef21a63b0a653c02c4242b8fbb6987eeb8fb48be9976e813bbe3b8a800239",
}


def _session_sha256(seed: int, duration_s: float, styluses: int, cfg: SimConfig) -> str:
    s = simulate(seed, duration_s, styluses, cfg)
    m = hashlib.sha256()
    for d in s.datagrams + s.truth:
        m.update(d.stream.encode())
        m.update(d.arrival_us.to_bytes(8, "little"))
        m.update(d.data)
    return m.hexdigest()


def _kinematics(name: str, seed: int, duration_s: float = 60.0):
    """Stylus 0 of ``seed`` in family ``name``: the stylus and its exact kinematics on a 1 kHz grid."""
    sty = _Stylus(seed, 0, family_config(name))
    return sty, sty.motion.evaluate(np.arange(0.0, duration_s, 1e-3))


def _tilt_deg(kin) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(kin.R[:, 2, 2], -1.0, 1.0)))


def _rate_dps(kin) -> np.ndarray:
    return np.degrees(np.linalg.norm(kin.w, axis=1))


def test_general_family_is_byte_identical_to_the_pre_family_simulator():
    assert FAMILIES == ("general", "palpation", "reach", "tilt")
    assert family_config("general") == SimConfig()
    for (seed, dur, sty, randomize), want in PRE_FAMILY_SHA256.items():
        base = SimConfig(randomize=randomize, dmp=DmpConfig(reading="hi16"))
        assert _session_sha256(seed, dur, sty, base) == want
        assert _session_sha256(seed, dur, sty, family_config("general", base)) == want


def test_other_families_change_the_motion_but_not_the_sensor_draws():
    base = simulate(3, 1.0, config=SimConfig())
    for name in FAMILIES[1:]:
        s = simulate(3, 1.0, config=family_config(name))
        assert [d.data for d in s.truth] != [d.data for d in base.truth]
        assert s.params[0]["dmp"] == base.params[0]["dmp"] and s.params[0]["stereo"] == base.params[0]["stereo"]


def test_family_config_keeps_the_base_and_general_resets_it():
    cfg = family_config("reach", SimConfig(imu_rate_hz=1000.0, randomize=False))
    assert cfg.imu_rate_hz == 1000.0 and not cfg.randomize and cfg.motion.family == "reach"
    assert cfg.motion.max_reach_mm == 120.0 and cfg.imu.lever_arm_mm.lo == 50.0
    assert family_config("general", family_config("tilt")) == SimConfig()
    assert family_config("palpation", SimConfig().at_rest()).motion.still


def test_unknown_family_is_a_config_error_naming_the_valid_ones():
    with pytest.raises(ConfigError, match="'nope'.*general, palpation, reach, tilt"):
        family_config("nope")
    with pytest.raises(ConfigError, match="motion.family.*general, palpation, reach, tilt"):
        SimConfig(motion=MotionConfig(family="nope"))
    with pytest.raises(ConfigError, match="motion.min_reach_mm"):
        SimConfig(motion=MotionConfig(min_reach_mm=50.0))  # above max_reach_mm 40


def test_recording_metadata_names_the_family(tmp_path):
    from fusiond.recording import read_metadata, write_session

    path = tmp_path / "tilt.mcap"
    write_session(path, simulate(2, 1.0, config=family_config("tilt")))
    meta = read_metadata(path)
    assert json.loads(meta["sim_config"])["motion"]["family"] == "tilt"
    assert json.loads(meta["sim_params"])[0]["motion"]["family"] == "tilt"


def test_reach_family_reaches_far_at_up_to_400_mm_per_s():
    lo, hi = np.array(SimConfig().workspace.lo), np.array(SimConfig().workspace.hi)
    for seed in (0, 1, 2):
        sty, kin = _kinematics("reach", seed)
        speed = np.linalg.norm(kin.v, axis=1)
        assert 300.0 < speed.max() <= 400.0, seed  # brief: peak speed up to 400 mm/s (tremor included)
        t, T, x0, x1 = sty.motion.pos.segments()
        length = np.linalg.norm(x1 - x0, axis=1)
        assert length.max() <= 120.0 + 1e-9 and np.median(length[length > 0]) > 50.0
        # the long reaches are really travelled (tremor < 1 mm), and stay in the workspace
        k = np.flatnonzero((length >= 80.0) & (t + T < 60.0))
        assert len(k) >= 3, seed
        i0, i1 = np.rint(t[k] * 1e3).astype(int), np.rint((t[k] + T[k]) * 1e3).astype(int)
        assert np.all(np.linalg.norm(kin.p[i1] - kin.p[i0], axis=1) > 78.0)
        assert np.all(kin.p >= lo - 1.0) and np.all(kin.p <= hi + 1.0)
        assert np.linalg.norm(kin.a, axis=1).max() < 8000.0  # mm/s^2: T >= 0.3 s bounds 5.77 D / T^2


def test_palpation_family_is_gentle_and_mostly_strokes():
    for seed in (0, 1):
        sty, kin = _kinematics("palpation", seed)
        _, kin_reach = _kinematics("reach", seed)
        speed = np.linalg.norm(kin.v, axis=1)
        p95 = np.percentile(speed, 95)
        assert p95 < 60.0 and p95 < 0.25 * np.percentile(np.linalg.norm(kin_reach.v, axis=1), 95)
        assert _tilt_deg(kin).max() <= 10.5 and _rate_dps(kin).max() < 45.0
        _, T, x0, x1 = sty.motion.pos.segments()
        d = x1 - x0
        lateral = np.linalg.norm(d[:, :2], axis=1) > 1e-9
        assert np.linalg.norm(d[lateral], axis=1).max() <= 15.0 + 1e-9  # reaches: a few mm to 15 mm
        stroke = ~lateral & (np.abs(d[:, 2]) > 0)
        assert T[stroke].sum() > 2.0 * T[lateral].sum()  # mostly pressing strokes
        f = np.fft.rfftfreq(len(kin.p), 1e-3)
        spec = np.abs(np.fft.rfft(kin.p[:, 2] - kin.p[:, 2].mean())) ** 2
        assert spec[(f > 0.8) & (f < 3.5)].sum() > 0.5 * spec[f > 0.8].sum()  # 1-3 Hz strokes dominate z


def test_tilt_family_tilts_up_to_45_deg_and_turns_up_to_300_deg_per_s():
    for seed in (0, 1, 2):
        _, kin = _kinematics("tilt", seed)
        _, kin_general = _kinematics("general", seed)
        tilt, rate = _tilt_deg(kin), _rate_dps(kin)
        assert 35.0 < tilt.max() <= 45.0, seed
        assert 200.0 < rate.max() <= 300.0, seed
        # turns above 150 deg/s are common (general: under 1 % of the time), not a single spike
        assert (rate > 150.0).mean() > max(0.05, 5.0 * (_rate_dps(kin_general) > 150.0).mean()), seed


def test_non_general_families_draw_lever_arms_in_50_to_150_mm():
    for name in FAMILIES:
        arms = np.array([_Stylus(seed, 0, family_config(name)).imu.r_body_m[2] * 1e3 for seed in range(40)])
        lo, hi = (60.0, 120.0) if name == "general" else (50.0, 150.0)
        assert np.all((arms >= lo) & (arms <= hi)), name
        assert arms.min() < lo + 0.15 * (hi - lo) and arms.max() > hi - 0.15 * (hi - lo), name  # the whole range


@pytest.mark.parametrize("name", ["tilt", "reach"])
def test_imu_never_saturates_in_fast_families(name, streams):
    # motion level: 60 s of three styluses through the raw MPU-6050 model, register values vs int16
    for seed in (0, 1, 2):
        sty, kin = _kinematics(name, seed)
        a, g = sty.imu.read(kin, kin)
        assert np.abs(a).max() * sty.imu.accel_lsb < 0.6 * 32767  # +-4 g
        assert np.abs(g).max() * sty.imu.gyro_lsb < 0.75 * 32767  # +-500 deg/s
    # end to end: the datagrams of a session never carry a clipped value
    cfg = family_config(name)
    s = simulate(1, 20.0, config=cfg)
    imu = streams(s)["imu"]
    a_counts = np.abs(imu["a"]) * 32768.0 / (cfg.imu.accel_fs_g * GRAVITY)
    g_counts = np.abs(np.degrees(imu["g"])) * {500: 65.5}[cfg.imu.gyro_fs_dps]
    assert a_counts.max() < 32767 - 1 and g_counts.max() < 32767 - 1
    if name == "tilt":
        assert np.degrees(np.abs(imu["g"])).max() > 150.0  # the fast turns do reach the gyro


def test_families_keep_the_motion_smooth_and_derivatives_exact():
    h = 1e-6
    t = np.arange(0.0, 8.0, 1e-3)
    for name in FAMILIES[1:]:
        m = _Stylus(4, 0, family_config(name)).motion
        k0, kp, km = m.evaluate(t), m.evaluate(t + h), m.evaluate(t - h)
        np.testing.assert_allclose((kp.p - km.p) / (2 * h), k0.v, atol=1e-3)
        np.testing.assert_allclose((kp.w - km.w) / (2 * h), k0.alpha, atol=1e-3)
        # C2 chain: no acceleration step between consecutive 1 ms samples larger than a smooth move allows
        assert np.abs(np.diff(k0.a, axis=0)).max() < 2000.0  # mm/s^2 per ms


def test_family_sessions_are_deterministic_and_a_shorter_one_is_a_prefix():
    cfg = family_config("reach")
    short, long = simulate(5, 2.0, config=cfg), simulate(5, 4.0, config=cfg)
    assert [d.data for d in short.truth] == [d.data for d in simulate(5, 2.0, config=cfg).truth]
    assert {d.data for d in short.datagrams} <= {d.data for d in long.datagrams}
    assert {d.data for d in short.truth} <= {d.data for d in long.truth}
