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
