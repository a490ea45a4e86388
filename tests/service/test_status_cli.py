"""``fusiond status``: a clear error when no daemon runs; a compact table when one answers."""

import argparse
import socket
import threading

from fusiond.service import status_cli


def _args(path, as_json=False):
    return argparse.Namespace(socket=str(path), json=as_json)


def test_status_without_a_daemon_says_it_is_not_running(tmp_path, capsys):
    assert status_cli.main(_args(tmp_path / "none.sock")) == 1
    err = capsys.readouterr().err
    assert "no status socket" in err and "fusiond run" in err


def test_stale_socket_file_is_reported(tmp_path, capsys):
    path = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(path))
    s.close()  # bound, never listening: connect is refused
    assert status_cli.main(_args(path)) == 1
    assert "nothing answers" in capsys.readouterr().err


def _serve_once(path, payload: bytes):
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(path))
    srv.listen(1)

    def answer():
        conn, _ = srv.accept()
        conn.sendall(payload)
        conn.close()
        srv.close()

    t = threading.Thread(target=answer, daemon=True)
    t.start()
    return t


def test_table_shows_state_sources_styluses_and_nonzero_rejections(tmp_path, capsys):
    doc = (b'{"state":"tracking","uptime_s":3.5,"ticks":700,"published":690,"subscribers":2,'
           b'"sources":{"imu":{"packets":700,"rate_hz":200.0,"last_age_ms":2.5}},'
           b'"rejected":{"bad_msgpack":0,"not_allowed":3},"tick_latency_us":{"p50":180,"p99":400,"max":950},'
           b'"model":{"name":"caslstm","sha256":"abcdef0123456789"},'
           b'"styluses":{"0":{"state":"tracking","degraded":[],"ticks":700,'
           b'"cases":{"imu_only":300,"pos_fix":40,"ori_fix":320,"both":40},'
           b'"last_fix_age_ms":{"imu":3.2,"dmp":7.0,"pos":44.0},"drops":{"imu_duplicate":2},"reinitializations":0}}}')
    t = _serve_once(tmp_path / "s.sock", doc)
    assert status_cli.main(_args(tmp_path / "s.sock")) == 0
    t.join(2)
    out = capsys.readouterr().out
    assert "state TRACKING" in out and "caslstm abcdef012345" in out
    assert "p50 180 / p99 400 / max 950 us" in out
    assert "300/40/320/40" in out and "3/7/44" in out
    assert "rejected: not_allowed 3" in out and "bad_msgpack" not in out


def test_json_flag_prints_the_document(tmp_path, capsys):
    t = _serve_once(tmp_path / "s.sock", b'{"state":"initializing"}\n')
    assert status_cli.main(_args(tmp_path / "s.sock", as_json=True)) == 0
    t.join(2)
    assert '"state": "initializing"' in capsys.readouterr().out


def test_garbage_answer_is_an_error_not_a_traceback(tmp_path, capsys):
    t = _serve_once(tmp_path / "s.sock", b"hello")
    assert status_cli.main(_args(tmp_path / "s.sock")) == 1
    t.join(2)
    assert "not a JSON status document" in capsys.readouterr().err


def test_table_shows_late_fixes_placed_by_rewind_beside_the_four_cases():
    from fusiond.service.status_cli import render

    doc = {"state": "tracking", "styluses": {"0": {
        "state": "tracking", "ticks": 574, "cases": {"imu_only": 573, "pos_fix": 0, "ori_fix": 0, "both": 0},
        "rewinds": {"pos": 58, "ori": 286}, "last_fix_age_ms": {"imu": 1.0, "dmp": 2.0, "pos": 3.0}}}}
    text = render(doc)
    assert "late pos/ori" in text
    assert "573/0/0/0" in text and "58/286" in text


def test_table_says_when_and_why_the_daemon_merged_ticks_under_overload():
    from fusiond.service.status_cli import render

    quiet = {"state": "tracking", "overload": {"events": 0, "merged_imu": 0, "backlog_max": 3, "reason": None}}
    assert "overload" not in render(quiet)
    busy = {"state": "tracking", "overload": {"events": 12, "merged_imu": 340, "backlog_max": 96,
                                              "reason": "the core fell behind the sensors: stale IMU samples were merged"}}
    text = render(busy)
    assert "overload: 340 IMU samples merged in 12 wakeups" in text and "fell behind" in text


def test_drops_are_named_and_what_is_not_a_loss_is_not_summed():
    from fusiond.service.status_cli import render

    doc = {"state": "tracking", "styluses": {"0": {
        "state": "tracking", "ticks": 900, "cases": {"imu_only": 500, "pos_fix": 30, "ori_fix": 300, "both": 70},
        "drops": {"imu_missing": 3, "imu_duplicate": 1, "pos_nil": 58, "imu_bridged": 3, "imu_time_fixups": 0},
        "restarts": {"imu": 1, "dmp": 1, "pos": 0}, "reinitializations": 1}}}
    text = render(doc)
    row = next(line for line in text.splitlines() if line.startswith("0 "))
    assert row.split()[-3:] == ["4", "1", "2"]  # drops (3 missing + 1 duplicate), reinit, restarts
    assert "dropped: IMU samples lost on the way 3, IMU duplicates 1" in text
    assert "not dropped: stereo frames without the marker (occluded) 58, IMU gaps bridged by interpolation 3" in text
    assert "controller restarts: imu 1, dmp 1" in text
    assert "a late fix counts at the pose it reached" in text


def test_state_line_says_why_the_daemon_is_not_tracking():
    from fusiond.service.status_cli import render

    text = render({"state": "degraded", "state_reason": "no sensor data for 3.2 s: every stream stopped"})
    assert "state DEGRADED (no sensor data for 3.2 s: every stream stopped)" in text


def test_explain_prints_one_line_per_figure_with_what_to_do(tmp_path, capsys):
    from fusiond.service.status_cli import EXPLAIN

    t = _serve_once(tmp_path / "s.sock", b'{"state":"tracking"}')
    args = _args(tmp_path / "s.sock")
    args.explain = True
    assert status_cli.main(args) == 0
    t.join(2)
    out = capsys.readouterr().out
    lines = [ln for ln in out.split("\n\n", 1)[1].splitlines() if ln.strip()]
    assert len(lines) == len(EXPLAIN)
    for (name, _, _), line in zip(EXPLAIN, lines):
        assert line.startswith(name) and "When bad:" in line
    for figure in ("cases imu/pos/ori/both", "fix age ms imu/dmp/pos", "drops", "restarts", "state"):
        assert any(line.startswith(figure) for line in lines)
    # without a daemon the explanations are still printed (exit 1, the error on stderr)
    args = _args(tmp_path / "none.sock")
    args.explain = True
    assert status_cli.main(args) == 1
    cap = capsys.readouterr()
    assert "no status socket" in cap.err and "When bad:" in cap.out


def test_state_reason_names_stopped_streams_and_degraded_styluses():
    from fusiond.service.status import state_reason
    from fusiond.service.stats import SourceStats

    def sources(**last):
        out = {}
        for k in ("imu", "dmp", "pos"):
            st = SourceStats()
            if last.get(k) is not None:
                st.add(last[k])
            out[k] = st
        return out

    now = 10_000_000
    assert state_reason({}, sources(), now) == "no sensor data yet"
    quiet = sources(imu=now - 3_200_000, dmp=now - 3_300_000, pos=now - 3_250_000)
    assert state_reason({"0": {"state": "degraded"}}, quiet, now) == "no sensor data for 3.2 s: every stream stopped"
    live = sources(imu=now - 5_000, dmp=now - 9_000, pos=now - 40_000)
    assert state_reason({"0": {"state": "tracking"}}, live, now) is None
    occluded = {"0": {"state": "degraded", "degraded": ["vision"], "last_fix_age_ms": {"pos": 1800.0}}}
    assert state_reason(occluded, live, now) == "stylus 0 degraded: no stereo fix for 1.8 s"
    assert "stylus 1 initializing" in state_reason({"1": {"state": "initializing"}}, live, now)
