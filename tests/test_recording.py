"""Recordings: MCAP write/read round trips, load_recording arrays, summarize, and the sample session."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fusiond import recording_cli
from fusiond.protocol.codec import encode
from fusiond.protocol.messages import Dmp, Imu, Pos, Pose
from fusiond.recording import (
    STREAMS,
    RecordedDatagram,
    RecordingError,
    RecordingWriter,
    TruncatedRecordingWarning,
    load_recording,
    read_datagrams,
    read_metadata,
    write_session,
)

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "tools" / "replay" / "sample.mcap"
SAMPLE_SEED = 1
SAMPLE_DURATION_S = 5.0
T0 = 1_700_000_000_000_000
MAX_US = (2**64 - 1) // 1000


def _truth(dev: int, ts: int, imu_seq: int) -> bytes:
    return msgpack.packb(
        {"v": 1, "t": "truth", "dev": dev, "ts": ts, "imu_seq": imu_seq, "p": [1.0, 2.0, 3.0],
         "q": [1.0, 0.0, 0.0, 0.0], "vel": [0.0, 0.5, 0.0], "w": [0.0, 0.0, 0.1]}
    )


# ----------------------------------------------------------------------------
# write / read round trips


datagram_rows = st.lists(
    st.tuples(st.sampled_from(STREAMS), st.binary(max_size=1500), st.integers(0, MAX_US), st.integers(0, MAX_US)),
    max_size=40,
)


@settings(max_examples=40, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(rows=datagram_rows)
def test_arbitrary_bytes_and_times_survive_write_and_read_in_order(tmp_path, rows):
    path = tmp_path / "rt.mcap"
    with RecordingWriter(path) as w:
        for stream, data, lt, pt in rows:
            w.write(stream, data, lt, pt)
    got = list(read_datagrams(path))
    assert got == [RecordedDatagram(s, lt, pt, d) for s, d, lt, pt in rows]


def test_file_order_is_kept_even_when_log_times_go_backwards(tmp_path):
    path = tmp_path / "order.mcap"
    times = [50, 10, 40, 10, 30]
    with RecordingWriter(path, chunk_size=64) as w:  # several chunks
        for i, t in enumerate(times):
            w.write("imu", bytes([i]) * 100, t, t)
    assert [d.data[0] for d in read_datagrams(path)] == [0, 1, 2, 3, 4]
    assert [d.log_time_us for d in read_datagrams(path)] == times


def test_streams_filter_keeps_only_the_asked_topics(tmp_path):
    path = tmp_path / "f.mcap"
    with RecordingWriter(path) as w:
        w.write("imu", b"a", 1, 1)
        w.write("pos", b"b", 2, 2)
        w.write("truth", b"c", 3, 3)
    assert [d.data for d in read_datagrams(path, streams=["pos", "truth"])] == [b"b", b"c"]


def test_metadata_is_stored_with_the_version_and_non_strings_as_json(tmp_path):
    path = tmp_path / "m.mcap"
    with RecordingWriter(path, {"seed": "7", "params": {"bias": [0.1, 0.2]}}):
        pass
    meta = read_metadata(path)
    assert meta["seed"] == "7"
    assert json.loads(meta["params"]) == {"bias": [0.1, 0.2]}
    assert meta["fusiond_version"] and meta["protocol_version"] == "1"
    assert load_recording(path).metadata == meta


def test_writer_refuses_unknown_streams_bad_times_and_writes_after_close(tmp_path):
    w = RecordingWriter(tmp_path / "e.mcap")
    with pytest.raises(ValueError, match="unknown stream 'gps'"):
        w.write("gps", b"x", 1, 1)
    with pytest.raises(ValueError, match="log_time_us=-1 out of range"):
        w.write("imu", b"x", -1, 1)
    with pytest.raises(ValueError, match="out of range"):
        w.write("imu", b"x", MAX_US + 1, 1)
    w.write("imu", b"x", 5, 2**64 - 1)  # a huge sender ts saturates
    w.close()
    w.close()  # idempotent
    with pytest.raises(ValueError, match="is closed"):
        w.write("imu", b"x", 1, 1)
    (d,) = read_datagrams(tmp_path / "e.mcap")
    assert d.publish_time_us == MAX_US


def test_truncated_recording_reads_up_to_the_cut_with_a_warning(tmp_path):
    path = tmp_path / "full.mcap"
    with RecordingWriter(path, chunk_size=4096) as w:
        for i in range(3000):
            w.write("imu", encode(Imu(0, i, i * 5000, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0))), T0 + i * 5000, i * 5000)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.warns(TruncatedRecordingWarning):
        got = list(read_datagrams(cut))
    assert 0 < len(got) < 3000
    assert [msgpack.unpackb(d.data)["seq"] for d in got] == list(range(len(got)))


def test_a_file_that_is_not_mcap_raises_recording_error_naming_it(tmp_path):
    bad = tmp_path / "notes.txt"
    bad.write_bytes(b"hello, not an mcap file")
    with pytest.raises(RecordingError, match="notes.txt"):
        list(read_datagrams(bad))


def test_write_session_merges_truth_after_sensor_datagrams_at_equal_times(tmp_path):
    dg = SimpleNamespace
    session = SimpleNamespace(
        datagrams=[dg(arrival_us=10, stream="imu", dev=0, ts=8, data=b"i0"),
                   dg(arrival_us=20, stream="pos", dev=0, ts=5, data=b"p0")],
        truth=[dg(arrival_us=10, stream="truth", dev=0, ts=10, data=b"t0"),
               dg(arrival_us=15, stream="truth", dev=0, ts=15, data=b"t1")],
        params=[{"accel_bias": np.array([0.1, 0.0, 0.0])}],
        config={"imu_rate_hz": 200},
        seed=3,
    )
    path = tmp_path / "s.mcap"
    assert write_session(path, session) == 4
    assert [(d.data, d.log_time_us, d.publish_time_us) for d in read_datagrams(path)] == [
        (b"i0", 10, 8), (b"t0", 10, 10), (b"t1", 15, 15), (b"p0", 20, 5)]
    meta = read_metadata(path)
    assert json.loads(meta["sim_params"]) == [{"accel_bias": [0.1, 0.0, 0.0]}]
    assert meta["seed"] == "3" and meta["source"] == "fusiond.sim"


# ----------------------------------------------------------------------------
# load_recording


@pytest.fixture()
def mixed_recording(tmp_path) -> Path:
    """Two styluses, every stream, nil fixes, and malformed datagrams."""
    path = tmp_path / "mixed.mcap"
    with RecordingWriter(path) as w:
        for i in range(20):
            ts = T0 + i * 5000
            w.write("imu", encode(Imu(1, i, ts, (0.0, 0.0, 9.8), (0.1, 0.0, 0.0), ts + 100 if i % 2 else None)),
                    ts + 900, ts)
            w.write("truth", _truth(1, ts, i), ts, ts)
            if i % 2 == 0:
                w.write("dmp", encode(Dmp(1, i // 2, ts, (1.0, 0.0, 0.0, 0.0))), ts + 800, ts)
            if i % 4 == 0:
                p = None if i % 8 else (1.0, 2.0, 3.0)
                w.write("pos", encode(Pos(2, i // 4, ts, p, e=0.3 if p else None, n=2 if p else None)), ts + 3e4, ts)
            w.write("pose", encode(Pose(1, i, ts, i, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 2, 150)),
                    ts + 1000, ts)
        w.write("imu", b"\xc1", T0, T0)  # bad_msgpack
        w.write("imu", encode(Imu(1, 99, T0, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0)))[:-3], T0, T0)  # truncated
        w.write("imu", msgpack.packb({"v": 1, "t": "imu", "dev": 1, "seq": 1, "ts": 1, "a": [0, 0, 999],
                                      "g": [0, 0, 0]}), T0, T0)  # out_of_range
        w.write("imu", encode(Dmp(1, 0, T0, (1.0, 0.0, 0.0, 0.0))), T0, T0)  # dmp on the imu topic
        w.write("truth", msgpack.packb({"t": "truth", "dev": 1}), T0, T0)  # missing_key
    return path


def test_load_recording_gives_arrays_of_the_documented_shapes_and_dtypes(mixed_recording):
    rec = load_recording(mixed_recording)
    assert rec.devs == [1, 2]
    imu = rec.imu[1]
    for key in ("seq", "ts", "tx", "arrival"):
        assert imu[key].dtype == np.int64 and imu[key].shape == (20,)
    assert imu["a"].shape == (20, 3) and imu["g"].shape == (20, 3) and imu["a"].dtype == np.float64
    assert rec.dmp[1]["q"].shape == (10, 4)
    assert rec.pos[2]["p"].shape == (5, 3)
    assert rec.truth[1]["p"].shape == (20, 3) and rec.truth[1]["q"].shape == (20, 4)
    assert rec.truth[1]["v"][0].tolist() == [0.0, 0.5, 0.0]
    assert rec.truth[1]["imu_seq"].tolist() == list(range(20))
    assert rec.pose[1]["ypr"].shape == (20, 3) and rec.pose[1]["m"].tolist() == [2] * 20
    np.testing.assert_array_equal(imu["seq"], np.arange(20))
    np.testing.assert_array_equal(imu["arrival"] - imu["ts"], 900)
    # tx: the message's own where present, else its ts
    np.testing.assert_array_equal(imu["has_tx"], np.arange(20) % 2 == 1)
    np.testing.assert_array_equal(imu["tx"], imu["ts"] + np.where(imu["has_tx"], 100, 0))
    assert rec.counts == {"imu": 24, "truth": 21, "dmp": 10, "pos": 5, "pose": 20}


def test_nil_positions_are_nan_rows_and_absent_e_n_are_marked(mixed_recording):
    pos = load_recording(mixed_recording).pos[2]
    nil = np.isnan(pos["p"]).all(axis=1)
    assert nil.tolist() == [False, True, False, True, False]
    assert not np.isnan(pos["p"][~nil]).any()
    assert np.isnan(pos["e"][nil]).all() and (pos["e"][~nil] == 0.3).all()
    assert pos["n"].tolist() == [2, -1, 2, -1, 2]


def test_malformed_datagrams_are_skipped_and_counted_by_reason(mixed_recording):
    rec = load_recording(mixed_recording)
    assert rec.rejected == {"bad_msgpack": 2, "out_of_range": 1, "wrong_stream": 1, "missing_key": 1}
    assert rec.rejected_by_stream == {
        "imu": {"bad_msgpack": 2, "out_of_range": 1, "wrong_stream": 1}, "truth": {"missing_key": 1}}
    assert len(rec.imu[1]["seq"]) == 20  # none of them reached the arrays


def test_empty_recording_loads_with_no_devs(tmp_path):
    path = tmp_path / "empty.mcap"
    RecordingWriter(path).close()
    rec = load_recording(path)
    assert rec.devs == [] and rec.imu == {} and rec.rejected == {} and rec.counts == {}


# ----------------------------------------------------------------------------
# summarize


def test_unwrap_seq_continues_across_the_uint32_wrap():
    seq = np.array([2**32 - 2, 2**32 - 1, 0, 1, 0, 3])
    assert recording_cli._unwrap_seq(seq).tolist() == [2**32 - 2, 2**32 - 1, 2**32, 2**32 + 1, 2**32, 2**32 + 3]


def test_stream_summary_counts_gaps_duplicates_and_reordering():
    seq = [0, 1, 2, 3, 7, 5, 8, 8, 9]  # 4 and 6 missing, 5 late, 8 twice
    ts = [s * 5000 for s in seq]
    s = recording_cli.stream_summary(np.array(ts), np.array(seq))
    assert s["count"] == 9
    assert s["seq_missing"] == 2 and s["seq_gaps"] == 2 and s["largest_seq_gap"] == 1
    assert s["duplicates"] == 1 and s["out_of_order"] == 1
    assert s["median_interval_ms"] == 5.0 and s["largest_gap_ms"] == 10.0
    assert s["time_gaps"] == 0  # threshold 3 x 5 ms
    assert recording_cli.stream_summary(np.array(ts), np.array(seq), gap_ms=7.0)["time_gaps"] == 2
    assert s["duration_s"] == pytest.approx(0.045) and s["rate_hz"] == pytest.approx(7 / 0.045)


def test_summarize_reports_nil_fixes_rejections_and_prints_json(mixed_recording, capsys):
    summary = recording_cli.summarize_recording(mixed_recording)
    rows = {(s["stream"], s["dev"]): s for s in summary["streams"]}
    assert rows[("pos", 2)]["nil"] == 2
    assert rows[("imu", 1)]["rate_hz"] == pytest.approx(200.0)
    assert summary["rejected"]["bad_msgpack"] == 2
    table = recording_cli.format_summary(summary)
    assert "rejected: bad_msgpack 2" in table and "\nimu      1      20" in table

    parser = __import__("argparse").ArgumentParser()
    recording_cli.add_arguments(parser)
    assert recording_cli.main(parser.parse_args([str(mixed_recording), "--json"])) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc[0]["streams"] == json.loads(json.dumps(summary["streams"]))
    assert recording_cli.main(parser.parse_args([str(mixed_recording) + ".missing"])) == 2
    assert "no such file" in capsys.readouterr().err


# ----------------------------------------------------------------------------
# the sample session (tools/replay/sample.mcap)


def test_replaying_the_sample_gives_back_the_simulated_datagrams_byte_for_byte():
    from fusiond.sim import simulate

    assert SAMPLE.exists(), "run tools/replay/make_sample.py"
    session = simulate(SAMPLE_SEED, SAMPLE_DURATION_S, styluses=1)
    assert len(session.datagrams) > 1000 and len(session.truth) > 500
    recorded = list(read_datagrams(SAMPLE))
    sensor = [(d.stream, d.log_time_us, d.publish_time_us, d.data) for d in recorded if d.stream != "truth"]
    truth = [(d.stream, d.log_time_us, d.publish_time_us, d.data) for d in recorded if d.stream == "truth"]
    assert sensor == [(d.stream, d.arrival_us, d.ts, d.data) for d in session.datagrams]
    assert truth == [(d.stream, d.arrival_us, d.ts, d.data) for d in session.truth]
    arrivals = [d.log_time_us for d in recorded]
    assert arrivals == sorted(arrivals)  # file order is arrival order


def test_sample_loads_with_truth_aligned_to_the_imu_sequence():
    rec = load_recording(SAMPLE)
    assert rec.devs == [0] and rec.rejected == {}
    imu, truth = rec.imu[0], rec.truth[0]
    # one truth record per IMU sampling instant, dropped samples included
    assert len(truth["ts"]) >= len(imu["ts"])
    assert set(imu["seq"].tolist()) <= set(truth["imu_seq"].tolist())
    assert np.allclose(np.linalg.norm(truth["q"], axis=1), 1.0, atol=1e-6)
    assert np.isfinite(truth["v"]).all()


def test_sample_summary_shows_the_nominal_rates():
    assert SAMPLE.exists(), "run tools/replay/make_sample.py"
    summary = recording_cli.summarize_recording(SAMPLE)
    rates = {s["stream"]: s["rate_hz"] for s in summary["streams"] if s["dev"] == 0}
    assert rates["imu"] == pytest.approx(200.0, rel=0.05)
    assert rates["dmp"] == pytest.approx(100.0, rel=0.05)
    assert rates["pos"] == pytest.approx(20.0, rel=0.1)
    assert rates["truth"] == pytest.approx(200.0, rel=0.05)
    assert summary["metadata"]["seed"] == str(SAMPLE_SEED)
    assert summary["metadata"]["source"] == "fusiond.sim" and "sim_params" in summary["metadata"]
    assert summary["rejected"] == {}
    assert all(s["duration_s"] == pytest.approx(SAMPLE_DURATION_S, abs=0.2) for s in summary["streams"])


# ----------------------------------------------------------------------------
# the gate of every command that reads a recording (inspect_recording / open_recording)


def _cut_recording(tmp_path, n: int = 3000, keep: float = 0.5):
    """An IMU-only recording in small chunks, and a copy cut at ``keep`` of its bytes."""
    path = tmp_path / "full.mcap"
    with RecordingWriter(path, chunk_size=4096) as w:
        for i in range(n):
            w.write("imu", encode(Imu(0, i, i * 5000, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0))), T0 + i * 5000, i * 5000)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    return path, cut


def test_inspect_recording_of_a_closed_file_counts_its_messages_from_the_summary(tmp_path):
    from fusiond.recording import inspect_recording

    full, _ = _cut_recording(tmp_path, n=50)
    info = inspect_recording(full)
    assert not info.truncated and info.messages == 50 and info.truncation_note() is None


def test_inspect_recording_of_a_cut_file_says_what_was_recovered_and_where(tmp_path):
    from fusiond.recording import inspect_recording

    _, cut = _cut_recording(tmp_path)
    info = inspect_recording(cut)
    with pytest.warns(TruncatedRecordingWarning):
        readable = len(list(read_datagrams(cut)))
    assert info.truncated and info.messages == info.sensor_datagrams == readable
    assert 0 < info.cut_at_byte <= cut.stat().st_size
    assert info.sensor_span_s == pytest.approx((readable - 1) * 0.005)
    assert info.truncation_note() == (f"{cut}: truncated; recovered {readable} datagrams "
                                      f"({info.sensor_span_s:.1f} s) before byte {info.cut_at_byte} "
                                      f"of {cut.stat().st_size}")


def test_a_100_byte_recording_is_refused_as_truncated_before_its_first_message(tmp_path):
    from fusiond.recording import inspect_recording

    _, cut = _cut_recording(tmp_path)
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(cut.read_bytes()[:100])
    with pytest.raises(RecordingError, match=r"tiny.mcap: truncated at byte \d+ of 100 before its first complete "
                                             "message: nothing to read"):
        inspect_recording(tiny)


def _summarize(argv) -> int:
    import argparse

    parser = argparse.ArgumentParser()
    recording_cli.add_arguments(parser)
    return recording_cli.main(parser.parse_args([str(a) for a in argv]))


def test_summarize_of_a_truncated_recording_prints_one_line_then_summarises_what_it_holds(tmp_path, capsys):
    _, cut = _cut_recording(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a raw warning would fail the test
        assert _summarize([cut, "--json"]) == 0
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"fusiond summarize: {cut}: truncated; recovered ")
    doc = json.loads(captured.out)[0]
    n = doc["truncated"]["recovered_sensor_datagrams"]
    assert f"recovered {n} datagrams" in err[0] and doc["streams"][0]["count"] == n


def test_summarize_of_a_100_byte_recording_fails_with_exit_2(tmp_path, capsys):
    _, cut = _cut_recording(tmp_path)
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(cut.read_bytes()[:100])
    assert _summarize([tiny]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "tiny.mcap: truncated at byte" in captured.err and "nothing to read" in captured.err
