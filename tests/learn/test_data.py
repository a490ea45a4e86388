"""Behaviour of the dataset builder: recordings -> cascade-LSTM windows.

Most tests use a small synthetic recording written here through the real
codec and recording writer: smooth known motion, exact sensors, two clocks
with offsets and drifts, IMU drops and a stereo occlusion.  Because the
sensors are exact, the labels must match the truth up to interpolation error.
"""

from __future__ import annotations

import hashlib
from dataclasses import replace

import msgpack
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusiond.learn.data import build_dataset
from fusiond.learn.labels import quat_wxyz_to_ypr_deg, stylus_series
from fusiond.learn.windows import WindowConfig, series_windows
from fusiond.protocol.codec import encode
from fusiond.protocol.messages import Dmp, Imu, Pos
from fusiond.recording import RecordingWriter, load_recording
from fusiond.shared import wrap180_array as wrap_deg

T0 = 1_700_000_000_000_000
IMU_HZ = 200
DROPS = (1234, 1235, 2500)  # IMU samples whose datagrams never arrive
OCCLUDED_S = (6.0, 6.6)  # stereo sees no markers in this interval (true time, s from start)


def truth_motion(t: np.ndarray):
    """Tip position (mm) and orientation (Rotation) at true times t (s)."""
    p = np.stack(
        [
            20.0 * np.sin(2 * np.pi * 0.4 * t) + 3.0 * np.sin(2 * np.pi * 1.3 * t),
            15.0 * np.cos(2 * np.pi * 0.3 * t),
            100.0 + 8.0 * np.sin(2 * np.pi * 0.7 * t + 0.4),
        ],
        axis=1,
    )
    ypr = np.stack(
        [170.0 + 40.0 * np.sin(2 * np.pi * 0.2 * t), 20.0 * np.sin(2 * np.pi * 0.5 * t), 15.0 * np.cos(2 * np.pi * 0.6 * t)],
        axis=1,
    )  # yaw crosses +/-180 deg: the labels must unwrap it
    return p, Rotation.from_euler("ZYX", ypr, degrees=True)


def write_synthetic(path, seconds: float = 20.0, seed: int = 0, pos_noise_mm: float = 0.0) -> None:
    """A recording with exact sensors on two drifting clocks (arrival-ordered)."""
    rng = np.random.default_rng(seed)
    inertial = dict(offset=-3_000_123, drift=40e-6)  # sender = T - offset - drift * (T - T0)
    visual = dict(offset=12_345_678, drift=-70e-6)

    def sender(T, c):
        return (T - c["offset"] - np.round(c["drift"] * (T - T0))).astype(np.int64)

    def arrival(T, extra):
        return (T + extra + 300 + np.round(rng.exponential(300.0, T.size))).astype(np.int64)

    rows = []  # (arrival, order, stream, data, ts)
    k = np.arange(int(seconds * IMU_HZ))
    Ti = T0 + k * 5000
    p, rot = truth_motion((Ti - T0) / 1e6)
    ts_i = sender(Ti, inertial)
    ar_i = arrival(Ti, 200)
    q_i = rot.as_quat()[:, [3, 0, 1, 2]]
    w_i = np.zeros((k.size, 3))
    for j in range(k.size):
        a = (0.1 * np.sin(j / 7.0), 0.2 * np.cos(j / 5.0), 9.81 + 0.05 * np.sin(j / 3.0))
        g = (0.3 * np.sin(j / 11.0), -0.2 * np.cos(j / 13.0), 0.1 * np.sin(j / 17.0))
        if j not in DROPS:
            d = encode(Imu(0, j, int(ts_i[j]), a, g, int(ts_i[j]) + 200))
            rows.append((int(ar_i[j]), 0, "imu", d, int(ts_i[j])))
        tr = {"v": 1, "t": "truth", "dev": 0, "ts": int(Ti[j]), "imu_seq": j, "p": p[j].tolist(),
              "q": q_i[j].tolist(), "vel": [0.0, 0.0, 0.0], "w": w_i[j].tolist()}
        rows.append((int(Ti[j]), 1, "truth", msgpack.packb(tr), int(Ti[j])))
    # DMP at 100 Hz, sampled half an IMU period after the IMU instants
    Td = T0 + 2500 + np.arange(int(seconds * 100)) * 10_000
    _, rd = truth_motion((Td - T0) / 1e6)
    qd = rd.as_quat()[:, [3, 0, 1, 2]]
    ts_d, ar_d = sender(Td, inertial), arrival(Td, 300)
    for j in range(Td.size):
        rows.append((int(ar_d[j]), 0, "dmp", encode(Dmp(0, j, int(ts_d[j]), tuple(qd[j]), int(ts_d[j]) + 300)), int(ts_d[j])))
    # stereo at 20 Hz on the visual clock, 30 ms processing (tx - ts), one occlusion
    Tp = T0 + 17_000 + np.arange(int(seconds * 20)) * 50_000
    pp, _ = truth_motion((Tp - T0) / 1e6)
    pp = pp + rng.normal(0.0, pos_noise_mm, pp.shape) if pos_noise_mm else pp
    ts_p = sender(Tp, visual)
    ar_p = arrival(Tp, 30_000)
    for j in range(Tp.size):
        tj = (Tp[j] - T0) / 1e6
        fix = None if OCCLUDED_S[0] <= tj <= OCCLUDED_S[1] else tuple(pp[j])
        d = encode(Pos(0, j, int(ts_p[j]), fix, int(ts_p[j]) + 30_000, 0.2, 2))
        rows.append((int(ar_p[j]), 0, "pos", d, int(ts_p[j])))
    rows.sort(key=lambda r: (r[0], r[1]))
    with RecordingWriter(path, {"source": "tests/learn/test_data.py"}) as w:
        for arr, _, stream, data, ts in rows:
            w.write(stream, data, arr, ts)


@pytest.fixture(scope="module")
def rec_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "synthetic.mcap"
    write_synthetic(path)
    return str(path)


@pytest.fixture(scope="module")
def rec(rec_path):
    return load_recording(rec_path)


@pytest.mark.parametrize("target,m,n", [("orientation", 10, 2), ("orientation", 5, 3), ("position", 10, 10), ("position", 4, 1)])
def test_windows_have_the_documented_shapes_and_dtypes(rec_path, target, m, n):
    ds = build_dataset([rec_path], WindowConfig(target, m=m, n=n, samples=None))
    N = m + n - 1
    for w in (ds.train, ds.val, ds.test):
        W = len(w)
        assert W > 0
        assert w.imu.shape == (W, N, 6) and w.imu.dtype == np.float32
        assert w.q.shape == (W, N, 4) and w.q.dtype == np.float32
        assert w.y.shape == (W, 3) and w.y.dtype == np.float32
        assert w.y_prev.shape == (W, 2, 3) and w.y_prev.dtype == np.float32
        assert w.y0.shape == (W, 3) and w.y0.dtype == np.float32
        assert w.y_truth.shape == (W, 3) and w.y_truth.dtype == np.float32
        assert w.t_end.dtype == np.int64 and w.recording.dtype == np.int32
        assert np.all(np.isfinite(w.imu)) and np.all(np.isfinite(w.y)) and np.all(np.isfinite(w.q))
        assert np.all(np.diff(w.t_end) > 0)  # time order
        np.testing.assert_allclose(np.linalg.norm(w.q, axis=2), 1.0, atol=1e-5)
    for key, shape in (("imu_mean", (6,)), ("imu_std", (6,)), ("y_mean", (3,)), ("y_std", (3,))):
        assert ds.stats[key].shape == shape


def test_orientation_labels_match_truth_increments_on_exact_sensors(rec_path):
    ds = build_dataset([rec_path], WindowConfig("orientation", n=2, samples=None))
    w = ds.train
    err = np.abs(w.y - w.y_truth)
    # exact DMP at 100 Hz, yaw through +/-180: only spline and clock-fit error remain
    assert np.all(err.mean(axis=0) < 2e-3), err.mean(axis=0)
    assert np.max(err) < 0.02
    assert np.max(np.abs(w.y)) < 3.0  # no 360-degree jumps leak into increments


def test_position_labels_match_truth_increments_on_exact_sensors(rec_path):
    ds = build_dataset([rec_path], WindowConfig("position", n=10, samples=None))
    w = ds.train
    err = np.abs(w.y - w.y_truth)
    assert np.all(err.mean(axis=0) < 0.02), err.mean(axis=0)  # mm
    assert np.max(err) < 0.2
    # the label at the start of the interval is the position there (after clock alignment)
    assert np.all(np.isfinite(w.y0))
    t = (w.t_end.astype(np.int64) - 10 * 5000 - T0 - 300) / 1e6
    p, _ = truth_motion(t)
    assert np.max(np.abs(w.y0 - p)) < 0.2


def test_y_prev_holds_the_two_previous_increments(rec, rec_path):
    cfg = WindowConfig("position", m=6, n=4, samples=None)
    series = stylus_series(rec, 0, cfg)
    w = series_windows(series, cfg)["train"]
    e = np.searchsorted(series.t, w.t_end)
    lab = series.label
    np.testing.assert_allclose(w.y_prev[:, 0], lab[e - 8] - lab[e - 12], atol=1e-4)
    np.testing.assert_allclose(w.y_prev[:, 1], lab[e - 4] - lab[e - 8], atol=1e-4)
    np.testing.assert_allclose(w.y, lab[e] - lab[e - 4], atol=1e-4)
    np.testing.assert_allclose(w.imu, series.imu[e[:, None] + np.arange(-8, 1)], atol=0)


def test_windows_never_cross_split_boundaries_or_imu_drops(rec):
    cfg = WindowConfig("orientation", m=10, n=2, samples=None)
    series = stylus_series(rec, 0, cfg)
    K = len(series)
    parts = series_windows(series, cfg)
    bounds = [(0, round(0.8 * K)), (round(0.8 * K), round(0.9 * K)), (round(0.9 * K), K)]
    dropped = set(DROPS)
    for (lo, hi), name in zip(bounds, ("train", "val", "test")):
        e = np.searchsorted(series.t, parts[name].t_end)
        assert np.all(series.t[e] == parts[name].t_end)
        assert np.all(e - cfg.extent >= lo) and np.all(e < hi), name
        for ee in e:
            seqs = series.imu_seq[ee - cfg.extent: ee + 1]
            assert np.all(np.diff(seqs) == 1)
            assert not dropped.intersection(range(int(seqs[0]), int(seqs[-1]) + 1))
    # windows whose extent reaches over the drop of 1234-1235 are missing, their neighbours present
    ends = set(series.imu_seq[np.searchsorted(series.t, parts["train"].t_end)].tolist())
    assert 1233 in ends and 1236 + cfg.extent in ends
    assert not ends.intersection(range(1236, 1236 + cfg.extent))


def test_position_windows_skip_the_occlusion(rec_path):
    ds = build_dataset([rec_path], WindowConfig("position", n=10, samples=None))
    t = np.concatenate([ds.train.t_end, ds.val.t_end, ds.test.t_end])
    ts = (t - T0) / 1e6
    reach = 3 * 10 * 0.005  # a window's labels reach 3n IMU steps back
    fixes = 0.017 + 0.05 * np.arange(400)  # true instants of the stereo frames, s
    last_before = fixes[fixes < OCCLUDED_S[0]].max()
    first_after = fixes[fixes > OCCLUDED_S[1]].min()
    # no label span [end - reach, end] overlaps the interval without fixes
    assert not np.any((ts > last_before + 0.001) & (ts - reach < first_after - 0.001))
    assert np.any((ts > last_before - 0.01) & (ts <= last_before))  # right up to the last fix
    assert np.any((ts - reach >= first_after) & (ts - reach < first_after + 0.01))  # and from the next one


def test_split_proportions_are_eight_one_one(rec_path):
    cfg = WindowConfig("orientation", samples=None)
    ds = build_dataset([rec_path], cfg)
    counts = np.array([len(ds.train), len(ds.val), len(ds.test)], dtype=float)
    frac = counts / counts.sum()
    # each part loses its first `extent` windows and a few around the drops
    np.testing.assert_allclose(frac, [0.8, 0.1, 0.1], atol=0.01)
    assert ds.sources[0]["windows"] == {"train": len(ds.train), "val": len(ds.val), "test": len(ds.test)}


def test_stats_come_from_the_training_split_only(rec_path):
    ds = build_dataset([rec_path], WindowConfig("orientation", samples=None))
    x = ds.train.imu.reshape(-1, 6).astype(np.float64)
    np.testing.assert_allclose(ds.stats["imu_mean"], x.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(ds.stats["imu_std"], x.std(axis=0), rtol=1e-5)
    np.testing.assert_allclose(ds.stats["y_mean"], ds.train.y.astype(np.float64).mean(axis=0), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(ds.stats["y_std"], ds.train.y.astype(np.float64).std(axis=0), rtol=1e-4)
    everything = np.concatenate([ds.train.y, ds.val.y, ds.test.y]).astype(np.float64)
    assert not np.allclose(ds.stats["y_mean"], everything.mean(axis=0), rtol=1e-3, atol=0)


def test_samples_limit_takes_the_first_imu_samples(rec, rec_path):
    cfg = WindowConfig("orientation", samples=1500)
    series = stylus_series(rec, 0, cfg)
    assert len(series) == 1500
    assert series.imu_seq[0] == 0 and series.imu_seq[-1] == 1500 + sum(d < 1500 for d in DROPS) - 1
    ds = build_dataset([rec_path], cfg)
    assert ds.sources[0]["samples"] == 1500
    assert ds.test.t_end.max() <= series.t[-1]


def test_build_is_deterministic_and_records_sources(rec_path):
    cfg = WindowConfig("position", n=10, samples=None)
    a = build_dataset([rec_path], cfg)
    b = build_dataset([rec_path], cfg)
    for name in ("train", "val", "test"):
        for key in ("imu", "q", "y", "y_prev", "y0", "y_truth", "t_end", "recording"):
            np.testing.assert_array_equal(getattr(getattr(a, name), key), getattr(getattr(b, name), key))
    with open(rec_path, "rb") as fh:
        assert a.sources[0]["sha256"] == hashlib.sha256(fh.read()).hexdigest()
    assert a.sources[0]["path"] == rec_path


def test_two_recordings_are_indexed_and_split_separately(rec_path, tmp_path):
    other = tmp_path / "other.mcap"
    write_synthetic(other, seconds=10.0, seed=5)
    ds = build_dataset([rec_path, str(other)], WindowConfig("orientation", samples=None))
    for w in (ds.train, ds.val, ds.test):
        assert set(np.unique(w.recording).tolist()) == {0, 1}
    assert [s["path"] for s in ds.sources] == [rec_path, str(other)]


def test_any_ratio_works_for_orientation_labels(rec_path):
    # ratios of the paper's Table 1 plus odd n (not a multiple of the 2:1 IMU/DMP rate ratio)
    for n in (2, 3, 4, 6, 8, 10):
        ds = build_dataset([rec_path], WindowConfig("orientation", n=n, samples=4000))
        err = np.abs(ds.train.y - ds.train.y_truth).mean(axis=0)
        assert np.all(err < 5e-3 * n), (n, err)


def test_bad_config_and_missing_files_fail_clearly(tmp_path):
    with pytest.raises(ValueError, match="target"):
        WindowConfig("velocity")
    with pytest.raises(ValueError, match="WindowConfig.n"):
        WindowConfig("orientation", n=0)
    with pytest.raises(ValueError, match="split"):
        WindowConfig("orientation", split=(8, 1))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        build_dataset([str(tmp_path / "nope.mcap")], WindowConfig("orientation"))
    with pytest.raises(ValueError, match="no recordings"):
        build_dataset([], WindowConfig("orientation"))


def test_wrap_and_euler_helpers():
    # [-180, 180), the published poses' wrap (fusiond.shared.wrap180_array)
    np.testing.assert_allclose(wrap_deg(np.array([190.0, -190.0, 180.0, 540.0])), [-170.0, 170.0, -180.0, -180.0])
    q = Rotation.from_euler("ZYX", [[30.0, 10.0, -5.0]], degrees=True).as_quat()[:, [3, 0, 1, 2]]
    np.testing.assert_allclose(quat_wxyz_to_ypr_deg(q), [[30.0, 10.0, -5.0]], atol=1e-9)


# ----------------------------------------------------------------------------
# on simulated sessions (fusiond.sim)


def _sim_recording(tmp_path, name, seconds, config, seed=11):
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    path = tmp_path / f"{name}.mcap"
    write_session(path, simulate(seed, seconds, config=config))
    return str(path)


def test_labels_match_truth_on_a_noise_free_simulated_session(tmp_path):
    from fusiond.sim import SimConfig
    from fusiond.sim.config import fixed

    base = SimConfig().noise_free()
    # without tremor: 6-12 Hz tremor is above what 20 Hz stereo can resolve (see the report)
    cfg = replace(base, motion=replace(base.motion, tremor_rms_um=fixed(0.0), tremor_rms_deg=fixed(0.0)))
    path = _sim_recording(tmp_path, "nf", 30.0, cfg)
    o = build_dataset([path], WindowConfig("orientation", n=2, samples=None)).train
    assert len(o) > 4000
    assert np.all(np.abs(o.y - o.y_truth).mean(axis=0) < 1e-3)
    p = build_dataset([path], WindowConfig("position", n=10, samples=None)).train
    assert len(p) > 4000
    assert np.all(np.abs(p.y - p.y_truth).mean(axis=0) < 0.01)  # mm
    assert np.abs(p.y).mean() > 0.1  # the stylus did move


def test_default_simulated_session_gives_labels_within_sensor_error(tmp_path):
    from fusiond.sim import SimConfig

    path = _sim_recording(tmp_path, "default", 30.0, SimConfig())
    o = build_dataset([path], WindowConfig("orientation", n=2, samples=None))
    e = np.abs(o.train.y - o.train.y_truth).mean(axis=0)
    assert np.all(e < 0.1), e  # DMP latency, noise and quantisation: a few hundredths of a degree
    p = build_dataset([path], WindowConfig("position", n=10, samples=None))
    e = np.abs(p.train.y - p.train.y_truth).mean(axis=0)
    assert np.all(e < 1.0), e  # stereo noise dominates: tenths of a mm


def test_inertial_clock_restart_mid_session_keeps_labels_aligned(tmp_path):
    from fusiond.sim import SimConfig

    base = SimConfig().noise_free()
    cfg = replace(base, inertial_clock=replace(base.inertial_clock, restart_at_s=12.0))
    path = _sim_recording(tmp_path, "restart", 24.0, cfg, seed=12)
    o = build_dataset([path], WindowConfig("orientation", n=2, samples=None, split=(1, 0, 0))).train
    # windows on both sides of the restart, all matching the truth
    t = (o.t_end - o.t_end[0]) / 1e6
    assert t.max() > 20.0 and np.any((t > 5) & (t < 10))
    assert np.all(np.abs(o.y - o.y_truth).mean(axis=0) < 5e-3)


def test_smoothing_spline_position_labels_are_closer_to_truth_on_noisy_fixes(tmp_path):
    path = tmp_path / "noisy.mcap"
    write_synthetic(path, seconds=12.0, seed=3, pos_noise_mm=0.3)
    raw = build_dataset([str(path)], WindowConfig("position", n=10, samples=None)).train
    smooth = build_dataset([str(path)], WindowConfig("position", n=10, samples=None, pos_spline="smoothing")).train
    np.testing.assert_array_equal(raw.t_end, smooth.t_end)
    e_raw = np.abs(raw.y - raw.y_truth).mean(axis=0)
    e_smooth = np.abs(smooth.y - smooth.y_truth).mean(axis=0)
    assert np.all(e_smooth < 0.6 * e_raw), (e_raw, e_smooth)
    with pytest.raises(ValueError, match="pos_spline"):
        WindowConfig("position", pos_spline="linear")


def test_sources_record_the_recordings_imu_rate(rec_path):
    ds = build_dataset([rec_path], WindowConfig(target="orientation", m=4, n=2), progress=False)
    assert ds.sources[0]["imu_rate_hz"] == pytest.approx(IMU_HZ, rel=1e-3)
