"""``fusiond replay``: bad datagrams change nothing, styluses are independent, the CLI's outputs, errors, pacing.

Sessions come from the simulator (default randomised imperfections: noise, clock
offsets and drift, latency, loss, duplicates) and are replayed through the real
core with small exported cells (``small_model_dir``).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from fusiond.cli import main as cli
from fusiond.protocol.codec import decode
from fusiond.protocol.limits import DEFAULT_LIMITS, REASONS
from fusiond.recording import load_recording, read_datagrams, write_session
from fusiond.replay import check_recording, read_poses_csv, replay

DURATION_S = 3.0


@pytest.fixture(scope="module")
def cells(small_model_dir):
    from fusiond.core.cells import load_cells

    return load_cells(small_model_dir)


@pytest.fixture(scope="module")
def two_stylus(tmp_path_factory, acc):
    """A two-stylus simulated session: (recording path, Items in arrival order)."""
    from fusiond.sim import simulate

    sess = simulate(seed=5, duration_s=DURATION_S, styluses=2)
    path = tmp_path_factory.mktemp("rec") / "two.mcap"
    write_session(path, sess)
    return path, acc.session_items(sess)


@pytest.fixture(scope="module")
def one_stylus_file(tmp_path_factory):
    """``fusiond simulate --out`` of a short single-stylus session (with truth)."""
    path = tmp_path_factory.mktemp("cli") / "short.mcap"
    assert cli(["simulate", "--out", str(path), "--duration", str(DURATION_S), "--seed", "3"]) == 0
    return path


def assert_same_poses(got, want) -> None:
    """Same poses, every field (dev, imu_seq, ts, p, q, ypr, m, arrival), same order."""
    assert len(got) == len(want), (len(got), len(want))
    for i, (a, b) in enumerate(zip(got, want)):
        assert a == b, f"pose {i} differs:\n  {a}\n  {b}"


def test_malformed_datagrams_of_every_reason_change_no_replayed_pose_and_are_counted(tmp_path, two_stylus, cells,
                                                                                       acc):
    path, items = two_stylus
    dirty_items, injected = acc.interleave_malformed(items, fraction=0.1, seed=1)
    n_clean = sum(1 for it in items if it.stream in ("imu", "dmp", "pos"))
    assert sum(injected.values()) == round(0.1 * n_clean)
    assert set(injected) == set(REASONS) and min(injected.values()) > 0
    dirty = acc.write_items(tmp_path / "dirty.mcap", dirty_items)

    clean_res = replay(path, cells=cells)
    dirty_res = replay(dirty, cells=cells)

    assert len(clean_res.poses) > 0.8 * 2 * DURATION_S * 200  # both styluses tracked most of the session
    assert_same_poses(dirty_res.poses, clean_res.poses)
    assert {k: dirty_res.rejected[k] for k in REASONS} == injected
    assert dirty_res.rejected["wrong_port"] == 0
    assert not any(clean_res.rejected.values())
    assert dirty_res.datagrams == clean_res.datagrams + sum(injected.values())
    assert dirty_res.status["styluses"] == clean_res.status["styluses"]  # no counter of the core moved


def test_malformed_datagrams_claiming_another_stylus_create_no_track_and_change_nothing(tmp_path, cells, acc):
    from fusiond.sim import simulate

    sess = simulate(seed=8, duration_s=DURATION_S, styluses=1)
    items = acc.session_items(sess)
    clean = acc.write_items(tmp_path / "clean.mcap", items)
    # corrupted copies of stylus 0's datagrams that say they are stylus 1's next samples
    dirty_items, injected = acc.interleave_malformed(items, fraction=0.1, seed=2, dev=1)
    dirty = acc.write_items(tmp_path / "dirty.mcap", dirty_items)

    a, b = replay(clean, cells=cells), replay(dirty, cells=cells)

    assert_same_poses(b.poses, a.poses)
    assert set(b.status["styluses"]) == {"0"}, "a rejected datagram created a tracker"
    assert {k: b.rejected[k] for k in REASONS} == injected


def test_two_styluses_replay_exactly_as_each_stylus_alone(tmp_path, two_stylus, cells, acc):
    path, items = two_stylus
    both = replay(path, cells=cells)
    for dev in (0, 1):
        mine = [it for it in items if decode(it.data).dev == dev]
        alone = replay(acc.write_items(tmp_path / f"dev{dev}.mcap", mine), cells=cells)
        assert alone.poses, f"stylus {dev} produced no pose alone"
        assert_same_poses([p for p in both.poses if p.dev == dev], alone.poses)
        # every counter equal (ages differ: the status is taken at each replay's last datagram)
        drop_age = lambda st: {k: v for k, v in st.items() if k != "last_fix_age_ms"}  # noqa: E731
        assert drop_age(both.status["styluses"][str(dev)]) == drop_age(alone.status["styluses"][str(dev)])


def test_replaying_a_recording_twice_gives_identical_poses(two_stylus, cells):
    path, _ = two_stylus
    assert_same_poses(replay(path, cells=cells).poses, replay(path, cells=cells).poses)


def test_speed_10_hands_each_datagram_over_at_a_tenth_of_its_recorded_offset(two_stylus, cells):
    path, _ = two_stylus
    now = [0.0]  # a fake clock: sleeping advances it, processing takes no time
    handed: list[float] = []
    res = replay(path, cells=cells, speed=10, clock=lambda: now[0],
                 sleep=lambda s: now.__setitem__(0, now[0] + s), on_pose=lambda p: handed.append(now[0]))
    t_log = [d.log_time_us for d in read_datagrams(path, ("imu", "dmp", "pos"))]
    span_s = (t_log[-1] - t_log[0]) / 1e6
    assert res.span_us == t_log[-1] - t_log[0]
    assert now[0] == pytest.approx(span_s / 10, abs=1e-6)  # t_due = (t_log - t_log0) / speed
    assert res.slept_s == pytest.approx(span_s / 10, abs=1e-6)
    # each pose appears when its IMU datagram is due, not before
    arrival0 = t_log[0]
    for t, p in zip(handed, res.poses):
        assert t == pytest.approx((p.arrival_us - arrival0) / 1e6 / 10, abs=1e-6)


def test_cli_fast_prints_speed_accuracy_vs_truth_and_hold_newest_and_writes_csv(one_stylus_file, small_model_dir,
                                                                              tmp_path, capsys, cells):
    out = tmp_path / "poses.csv"
    rc = cli(["replay", str(one_stylus_file), "--fast", "--model", str(small_model_dir), "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "poses/s" in text and "as fast as possible" in text
    assert "stylus 0 against the truth channel" in text
    assert "fused " in text and "hold newest fix" in text and "position MAE" in text and "orientation MAE" in text
    ref = replay(one_stylus_file, cells=cells).poses
    cols = read_poses_csv(out)
    assert len(cols["imu_seq"]) == len(ref)
    np.testing.assert_array_equal(cols["imu_seq"], [p.imu_seq for p in ref])
    np.testing.assert_array_equal(cols["ts"], [p.ts_us for p in ref])
    np.testing.assert_array_equal(cols["p"], [p.p for p in ref])  # bit-exact: floats written with repr
    np.testing.assert_array_equal(cols["q"], [p.q for p in ref])
    np.testing.assert_array_equal(cols["ypr"], [p.ypr for p in ref])
    np.testing.assert_array_equal(cols["m"], [p.m for p in ref])


def test_cli_writes_mcap_poses_that_read_back_as_protocol_pose_datagrams(one_stylus_file, small_model_dir, tmp_path,
                                                                       capsys, cells):
    out = tmp_path / "poses.mcap"
    rc = cli(["replay", str(one_stylus_file), "--model", str(small_model_dir), "--out", str(out), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0
    ref = replay(one_stylus_file, cells=cells).poses
    assert summary["poses"] == len(ref) and summary["poses_per_stylus"] == {"0": len(ref)}
    assert summary["poses_per_s"] > 0 and summary["out"] == str(out)
    fused, hold = summary["accuracy"]["0"]["fused"], summary["accuracy"]["0"]["hold_newest_fix"]
    assert fused["n"] > 0.9 * len(ref) and hold["n"] > 0.9 * len(ref)
    rec = load_recording(out)
    assert rec.rejected == {} and list(rec.pose) == [0]
    back = rec.pose[0]
    np.testing.assert_array_equal(back["imu_seq"], [p.imu_seq for p in ref])
    np.testing.assert_array_equal(back["ts"], [p.ts_us for p in ref])
    np.testing.assert_array_equal(back["arrival"], [p.arrival_us for p in ref])
    np.testing.assert_array_equal(back["p"], [p.p for p in ref])
    np.testing.assert_array_equal(back["q"], [p.q for p in ref])
    np.testing.assert_array_equal(back["m"], [p.m for p in ref])
    np.testing.assert_array_equal(back["seq"], np.arange(len(ref)))


def test_cli_speed_10_paces_and_still_scores(one_stylus_file, small_model_dir, monkeypatch, capsys):
    import time

    now = [1000.0]
    monkeypatch.setattr(time, "perf_counter", lambda: now[0])
    monkeypatch.setattr(time, "sleep", lambda s: now.__setitem__(0, now[0] + s))
    rc = cli(["replay", str(one_stylus_file), "--speed", "10", "--model", str(small_model_dir), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert summary["speed"] == 10.0
    assert summary["wall_s"] == pytest.approx(summary["session_s"] / 10, abs=2e-3)  # fake clock: only the pace
    assert summary["accuracy"]["0"]["fused"]["n"] > 0


def test_cli_progress_bar_on_request(one_stylus_file, small_model_dir, capsys):
    assert cli(["replay", str(one_stylus_file), "--progress", "--model", str(small_model_dir)]) == 0
    err = capsys.readouterr().err
    total = sum(1 for _ in read_datagrams(one_stylus_file))  # the bar's total: every message of the file
    assert "replay:" in err and "100%" in err and "msg/s" in err
    assert f"{total / 1000:.3g}k/{total / 1000:.3g}k" in err


def test_cli_reports_the_recorded_poses_reproduced(tmp_path, small_model_dir, capsys, cells):
    # a recording that carries the poses of a run (as `fusiond run --record` writes them)
    from fusiond.replay import write_poses
    from fusiond.sim import simulate

    src = tmp_path / "s.mcap"
    write_session(src, simulate(seed=4, duration_s=1.5))
    poses = replay(src, cells=cells).poses
    write_poses(tmp_path / "p.mcap", poses)
    merged = tmp_path / "live.mcap"
    from fusiond.recording import RecordingWriter

    rows = sorted(list(read_datagrams(src)) + list(read_datagrams(tmp_path / "p.mcap")),
                  key=lambda d: d.log_time_us)
    with RecordingWriter(merged) as w:
        for d in rows:
            w.write(d.stream, d.data, d.log_time_us, d.publish_time_us)
    assert cli(["replay", str(merged), "--model", str(small_model_dir)]) == 0
    assert f"{len(poses)} replayed poses identical to the {len(poses)} recorded ones" in capsys.readouterr().out


@pytest.mark.parametrize("case", ["missing", "directory", "text", "empty"])
def test_cli_names_a_file_it_cannot_replay_and_exits_2(case, tmp_path, small_model_dir, capsys):
    path = tmp_path / "x.mcap"
    if case == "directory":
        path.mkdir()
    elif case == "text":
        path.write_text("ts,x,y,z\n1,2,3,4\n")
    elif case == "empty":
        path.write_bytes(b"")
    rc = cli(["replay", str(path), "--model", str(small_model_dir)])
    err = capsys.readouterr().err
    assert rc == 2
    assert str(path) in err
    expected = {"missing": "no such file", "directory": "is a directory", "text": "not an MCAP recording",
                "empty": "not an MCAP recording"}[case]
    assert expected in err


def test_cli_missing_model_says_how_to_train_one(one_stylus_file, tmp_path, capsys):
    empty = tmp_path / "models"
    empty.mkdir()
    rc = cli(["replay", str(one_stylus_file), "--model", str(empty)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "fusiond train" in err and "fusiond export" in err and str(empty) in err


@pytest.mark.parametrize("argv,expected", [
    (["--out", "poses.txt"], "use a .csv or .mcap"),
    (["--out", "/nonexistent-dir/p.csv"], "does not exist"),
    (["--speed", "0"], "--speed must be > 0"),
])
def test_cli_rejects_bad_options_before_replaying(argv, expected, one_stylus_file, small_model_dir, capsys):
    rc = cli(["replay", str(one_stylus_file), "--model", str(small_model_dir), *argv])
    assert rc == 2
    assert expected in capsys.readouterr().err


def test_check_recording_accepts_a_simulated_session(one_stylus_file):
    assert check_recording(one_stylus_file) == one_stylus_file


def test_fusiond_replay_entry_point_runs_as_a_process(one_stylus_file, small_model_dir, tmp_path):
    out = tmp_path / "p.csv"
    r = subprocess.run([sys.executable, "-m", "fusiond", "replay", str(one_stylus_file), "--fast", "--model",
                        str(small_model_dir), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "poses/s" in r.stdout and out.exists()
    print(r.stdout)


def test_replay_decodes_with_the_limits_the_live_run_recorded(tmp_path, cells, acc):
    """A daemon with a narrower workspace rejected fixes outside it; its replay must reject the same ones."""
    import dataclasses

    from fusiond.sim import simulate

    sess = simulate(seed=6, duration_s=DURATION_S)
    items = acc.session_items(sess)
    xs = [decode(it.data).p[0] for it in items if it.stream == "pos" and decode(it.data).p]
    cut = float(np.median(xs))  # half the fixes lie beyond x = cut
    narrow = dataclasses.replace(DEFAULT_LIMITS, workspace_max=(cut, 1000.0, 1000.0))
    meta = {"limits": json.dumps(dataclasses.asdict(narrow))}
    path = acc.write_items(tmp_path / "narrow.mcap", items, meta)
    res = replay(path, cells=cells)
    beyond = sum(1 for x in xs if x > cut)
    assert beyond > 0 and res.rejected["out_of_range"] == beyond
    assert replay(path, cells=cells, limits=DEFAULT_LIMITS).rejected["out_of_range"] == 0


def test_cli_defaults_to_the_shipped_models(one_stylus_file, shipped_model_dir, capsys):
    assert cli(["replay", str(one_stylus_file), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["poses"] > 0.8 * DURATION_S * 200 and summary["accuracy"]["0"]["fused"]["n"] > 0


def test_cli_names_a_model_directory_it_cannot_load(one_stylus_file, tmp_path, capsys):
    bad = tmp_path / "models"
    bad.mkdir()
    (bad / "orientation.json").write_text("{not json")
    rc = cli(["replay", str(one_stylus_file), "--model", str(bad)])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot load the model" in err and "orientation.json" in err


def test_replay_names_the_fusion_keys_an_older_recording_lacks():
    from fusiond.core.fusion import FusionConfig
    from fusiond.replay import missing_config_keys

    full = FusionConfig().to_dict()
    assert missing_config_keys({"fusion_config": json.dumps(full)}) == []
    old = {k: v for k, v in full.items() if k not in ("defer_fix_work", "coast_tau_s")}
    assert missing_config_keys({"fusion_config": json.dumps(old)}) == ["coast_tau_s", "defer_fix_work"]
    assert missing_config_keys({}) == []  # a simulated session records no fusion_config


def _cut(src, tmp_path, keep: float = 0.5, chunk_size: int = 4096):
    """``src`` rewritten in small chunks, then cut at ``keep`` of its bytes (a writer that died)."""
    from fusiond.recording import RecordingWriter

    whole = tmp_path / "whole.mcap"
    with RecordingWriter(whole, chunk_size=chunk_size) as w:
        for d in read_datagrams(src):
            w.write(d.stream, d.data, d.log_time_us, d.publish_time_us)
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    return cut


def test_cli_replays_a_truncated_recording_after_one_line_saying_what_was_recovered(one_stylus_file, small_model_dir,
                                                                                     tmp_path, capsys):
    import warnings

    cut = _cut(one_stylus_file, tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a raw TruncatedRecordingWarning would fail the test
        rc = cli(["replay", str(cut), "--model", str(small_model_dir), "--json"])
    captured = capsys.readouterr()
    assert rc == 0
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"fusiond replay: {cut}: truncated; recovered "), err
    summary = json.loads(captured.out)
    assert 0 < summary["datagrams"] < 3 * DURATION_S * 200
    assert f"recovered {summary['datagrams']} datagrams ({summary['session_s']:.1f} s)" in err[0]


def test_cli_refuses_a_100_byte_recording_with_exit_2(one_stylus_file, small_model_dir, tmp_path, capsys):
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(one_stylus_file.read_bytes()[:100])
    rc = cli(["replay", str(tiny), "--model", str(small_model_dir)])
    captured = capsys.readouterr()
    assert rc == 2 and captured.out == ""
    assert f"fusiond replay: {tiny}: truncated at byte" in captured.err and "nothing to read" in captured.err


def test_cli_refuses_a_recording_without_sensor_datagrams(tmp_path, small_model_dir, capsys):
    from fusiond.recording import RecordingWriter

    path = tmp_path / "truth-only.mcap"
    with RecordingWriter(path) as w:
        w.write("truth", b"\x80", 1, 1)
    assert cli(["replay", str(path), "--model", str(small_model_dir)]) == 2
    assert "no sensor datagram" in capsys.readouterr().err


@pytest.mark.parametrize("case", ["text", "tiny", "missing"])
def test_summarize_and_replay_give_the_same_message_and_exit_status_for_a_bad_file(case, one_stylus_file,
                                                                                   small_model_dir, tmp_path, capsys):
    path = tmp_path / "bad.mcap"
    if case == "text":
        path.write_text("ts,x,y,z\n1,2,3,4\n")
    elif case == "tiny":
        path.write_bytes(one_stylus_file.read_bytes()[:100])
    rc_r = cli(["replay", str(path), "--model", str(small_model_dir)])
    err_r = capsys.readouterr().err
    rc_s = cli(["summarize", str(path)])
    err_s = capsys.readouterr().err
    assert rc_r == rc_s == 2
    assert err_r.startswith("fusiond replay: ") and err_s.startswith("fusiond summarize: ")
    assert err_r.removeprefix("fusiond replay: ") == err_s.removeprefix("fusiond summarize: ")
    assert str(path) in err_r


@pytest.mark.parametrize("kind", ["missing", "file"])
def test_cli_model_path_that_does_not_exist_or_is_a_file_is_named_as_such(kind, one_stylus_file, tmp_path, capsys):
    model = tmp_path / "models"
    if kind == "file":
        model.write_text("")
    assert cli(["replay", str(one_stylus_file), "--model", str(model)]) == 2
    err = capsys.readouterr().err
    want = "does not exist" if kind == "missing" else "is a file, not a directory"
    assert f"model directory {model} {want}" in err and "no orientation model" not in err

def test_cli_prints_the_sessions_conditions_and_the_metric_beside_its_figures(one_stylus_file, small_model_dir,
                                                                             capsys):
    rc = cli(["replay", str(one_stylus_file), "--model", str(small_model_dir)])
    text = capsys.readouterr().out
    assert rc == 0, text
    # fusiond simulate's default: the README's lab timing
    assert "conditions: simulated seed 3, general motion, stereo 35 ms late, occlusion rate 3/min" in text
    assert re.search(r"\d+ stereo gaps? \(\d+\.\d s without a fix\)", text) and "mean |e| over x, y, z" in text
    assert cli(["replay", str(one_stylus_file), "--model", str(small_model_dir), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    cond = summary["conditions"]["0"]
    assert cond["stereo_latency_ms"] == 35.0 and cond["occlusions_per_min"] == 3.0 and cond["seed"] == 3
    assert cond["stereo_gaps"] >= 0 and "mean |e|" in summary["metric"]
    fused = summary["accuracy"]["0"]["fused"]
    # the README's orientation metric, heading and mounting fitted out: a few hundredths of a degree, not a
    # one-offset figure that keeps the DMP's mounting tilt (~1 deg on some seeds)
    assert 0 <= fused["ori_mae_both_deg"] < 0.5


def test_stereo_gaps_counts_runs_of_fixless_frames_and_their_length():
    from fusiond.replay import stereo_gaps

    nan = [np.nan] * 3
    p = np.array([[0, 0, 0], nan, nan, [1, 1, 1], nan, [2, 2, 2], nan], dtype=float)
    ts = np.arange(len(p)) * 50_000  # 20 Hz
    n, total = stereo_gaps({"ts": ts, "p": p})
    assert n == 3
    assert total == pytest.approx(0.10 + 0.05 + 0.0)  # the last gap is still open at the last frame


def test_a_recording_without_a_clock_config_replays_with_the_default_clock_alignment():
    from fusiond.core.clock import ClockConfig
    from fusiond.replay import clock_config_from_metadata

    assert clock_config_from_metadata({}) == ClockConfig()
    assert clock_config_from_metadata({"fusion_config": "{}"}) == ClockConfig()
    assert clock_config_from_metadata({"clock_config": '{"jump_count": 9, "newer_key": 1}'}) == ClockConfig(jump_count=9)
    with pytest.raises(ValueError, match="ClockConfig.jump_count"):
        clock_config_from_metadata({"clock_config": '{"jump_count": 0}'})
