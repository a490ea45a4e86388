"""Offline DMP lag estimate and the lag-corrected orientation labels (``WindowConfig(dmp_lag="estimate")``)."""

import numpy as np
import pytest

from fusiond.learn.data import build_dataset
from fusiond.learn.windows import WindowConfig
from fusiond.learn.lag import DEFAULT_GYRO_DELAY_MS, dmp_shift_us, estimate_dmp_lag_us, shift_dmp_stamps


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A default (every parameter drawn) simulated session, two styluses, 24 s: (path, drawn parameters)."""
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    sess = simulate(seed=11, duration_s=24.0, styluses=2)
    path = tmp_path_factory.mktemp("lag") / "s11.mcap"
    write_session(path, sess)
    return str(path), sess.params


def test_estimated_shift_is_within_a_millisecond_of_each_drawn_dmp_latency(session):
    from fusiond.recording import load_recording

    path, params = session
    rec = load_recording(path)
    drawn = [params[dev]["dmp"]["latency_ms"] for dev in (0, 1)]
    assert abs(drawn[0] - drawn[1]) > 1.0  # two devices, two different lags: the estimate is per device
    for dev in (0, 1):
        est_ms = dmp_shift_us(rec, dev) / 1e3
        assert est_ms == pytest.approx(drawn[dev], abs=1.0), (dev, est_ms, drawn[dev])
        # the part measured against the raw gyro excludes the gyro's own filter delay
        raw_ms = estimate_dmp_lag_us(rec.imu[dev], rec.dmp[dev]) / 1e3
        assert raw_ms == pytest.approx(est_ms - DEFAULT_GYRO_DELAY_MS)


def test_shift_moves_only_the_dmp_stamps_back_by_the_estimate(session):
    from fusiond.recording import load_recording

    path, _ = session
    before, rec = load_recording(path), load_recording(path)
    shifts = shift_dmp_stamps(rec, gyro_delay_ms=0.0)
    assert sorted(shifts) == [0, 1]
    for dev, ms in shifts.items():
        d = before.dmp[dev]["ts"] - rec.dmp[dev]["ts"]
        assert np.all(d == d[0]) and d[0] == pytest.approx(ms * 1e3, abs=6)  # rounded to 0.01 ms in the report
        np.testing.assert_array_equal(rec.dmp[dev]["tx"], before.dmp[dev]["tx"])
        np.testing.assert_array_equal(rec.imu[dev]["ts"], before.imu[dev]["ts"])


def test_lag_corrected_orientation_labels_are_closer_to_the_truth(session):
    path, params = session
    plain = build_dataset([path], WindowConfig("orientation", n=10, samples=None))
    fixed = build_dataset([path], WindowConfig("orientation", n=10, samples=None, dmp_lag="estimate"))
    e_plain = np.abs(plain.train.y - plain.train.y_truth).mean(axis=0)
    e_fixed = np.abs(fixed.train.y - fixed.train.y_truth).mean(axis=0)
    assert np.all(e_fixed < 0.6 * e_plain), (e_plain, e_fixed)
    assert "dmp_shift_ms" not in plain.sources[0]
    shifts = fixed.sources[0]["dmp_shift_ms"]
    for dev in (0, 1):
        assert shifts[dev] == pytest.approx(params[dev]["dmp"]["latency_ms"], abs=1.0)


def test_position_windows_with_the_lag_option_keep_the_stereo_labels(session):
    path, _ = session
    plain = build_dataset([path], WindowConfig("position", n=10, samples=None)).train
    fixed = build_dataset([path], WindowConfig("position", n=10, samples=None, dmp_lag="estimate")).train
    common, i, j = np.intersect1d(plain.t_end, fixed.t_end, return_indices=True)
    assert common.size > 0.9 * len(plain)
    np.testing.assert_array_equal(plain.y[i], fixed.y[j])  # only the DMP moves
    assert not np.array_equal(plain.q[i], fixed.q[j])


def test_bad_lag_option_and_missing_stream_fail_clearly(session):
    from fusiond.recording import load_recording

    with pytest.raises(ValueError, match="WindowConfig.dmp_lag"):
        WindowConfig("orientation", dmp_lag="auto")
    rec = load_recording(session[0])
    with pytest.raises(KeyError, match="stylus 7"):
        dmp_shift_us(rec, 7)
