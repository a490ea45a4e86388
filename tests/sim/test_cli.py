"""``fusiond simulate``: MCAP output with truth, UDP streaming, argument errors."""

from __future__ import annotations

import socket

import pytest

from fusiond.cli import main
from fusiond.protocol.codec import decode
from fusiond.protocol.messages import TYPE_NAMES


def test_simulate_out_writes_a_recording_with_truth(tmp_path, capsys):
    path = tmp_path / "s.mcap"
    assert main(["simulate", "--out", str(path), "--duration", "2", "--styluses", "2", "--seed", "3"]) == 0
    from fusiond.recording import load_recording

    rec = load_recording(str(path))
    assert sorted(rec.devs) == [0, 1]
    assert not rec.rejected
    assert len(rec.truth[0]["ts"]) == 400 and len(rec.imu[0]["ts"]) >= 390
    assert len(rec.dmp[1]["ts"]) >= 195 and len(rec.pos[1]["ts"]) >= 38
    out = capsys.readouterr().out
    assert "imu=" in out and "truth=800" in out


@pytest.mark.integration
def test_simulate_to_sends_decodable_datagrams_over_udp(capsys):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.0)
    port = rx.getsockname()[1]
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    assert main(["simulate", "--to", f"127.0.0.1:{port}", "--duration", "0.5", "--seed", "1"]) == 0
    got = {"imu": 0, "dmp": 0, "pos": 0}
    while True:
        try:
            data = rx.recv(2048)
        except BlockingIOError:
            break
        got[TYPE_NAMES[type(decode(data))]] += 1
    rx.close()
    out = capsys.readouterr().out
    assert f"imu={got['imu']}" in out and f"pos={got['pos']}" in out
    assert 90 <= got["imu"] <= 100 and 45 <= got["dmp"] <= 50 and 9 <= got["pos"] <= 10


def test_simulate_rejects_bad_arguments(capsys):
    assert main(["simulate", "--to", "localhost"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err
    assert main(["simulate", "--out", "/tmp/never.mcap", "--imu-rate", "300"]) == 2
    assert "imu_rate_hz" in capsys.readouterr().err


def test_simulate_family_option_writes_that_family_and_rejects_unknown_names(tmp_path, capsys):
    import json

    from fusiond.recording import read_metadata

    path = tmp_path / "reach.mcap"
    assert main(["simulate", "--out", str(path), "--duration", "1", "--family", "reach"]) == 0
    assert json.loads(read_metadata(str(path))["sim_config"])["motion"]["family"] == "reach"
    assert "reach motion" in capsys.readouterr().out
    assert main(["simulate", "--out", str(tmp_path / "never.mcap"), "--family", "nope"]) == 2
    err = capsys.readouterr().err
    assert "'nope'" in err and "general, palpation, reach, tilt" in err
    assert not (tmp_path / "never.mcap").exists()
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    assert "general, palpation, reach, tilt" in " ".join(capsys.readouterr().out.split())


def test_simulate_writes_the_readmes_lab_timing_by_default_and_draws_it_on_request(tmp_path, capsys):
    import json

    from fusiond.recording import read_metadata

    lab = tmp_path / "lab.mcap"
    assert main(["simulate", "--out", str(lab), "--duration", "1", "--seed", "2"]) == 0
    assert "stereo 35 ms late, 3 occlusions/min" in capsys.readouterr().out
    stereo = json.loads(read_metadata(str(lab))["sim_params"])[0]["stereo"]
    assert stereo["latency_ms"] == 35.0 and stereo["occlusions_per_min"] == 3.0

    other = tmp_path / "other.mcap"
    assert main(["simulate", "--out", str(other), "--duration", "1", "--seed", "2",
                 "--stereo-latency", "50", "--occlusions", "0"]) == 0
    stereo = json.loads(read_metadata(str(other))["sim_params"])[0]["stereo"]
    assert stereo["latency_ms"] == 50.0 and stereo["occlusions_per_min"] == 0.0
    capsys.readouterr()

    drawn = tmp_path / "drawn.mcap"
    assert main(["simulate", "--out", str(drawn), "--duration", "1", "--seed", "2", "--drawn-timing"]) == 0
    assert "stereo 20-60 ms late (drawn), 0-8 occlusions/min (drawn)" in capsys.readouterr().out
    stereo = json.loads(read_metadata(str(drawn))["sim_params"])[0]["stereo"]
    assert 20.0 <= stereo["latency_ms"] <= 60.0 and stereo["latency_ms"] != 35.0

    assert main(["simulate", "--out", str(tmp_path / "never.mcap"), "--occlusions", "-1"]) == 2
    assert "occlusions per minute" in capsys.readouterr().err
