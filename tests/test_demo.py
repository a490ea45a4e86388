"""``fusiond demo``: the live table's rates, the figure's panels, and the whole chain end to end."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fusiond.demo.live import STREAMS, _IngestRates, _live_line
from fusiond.demo.session import _Simulator
from fusiond.demo.summary import build_figure
from fusiond.protocol.codec import decode
from fusiond.protocol.messages import Pose

REPO = Path(__file__).resolve().parent.parent


def test_ingest_rates_are_the_packet_counters_difference_over_the_interval():
    rates = _IngestRates()
    first = rates.update({"sources": {k: {"packets": 0, "rate_hz": 0.0} for k in STREAMS}}, 10.0)
    assert all(np.isnan(v) for v in first.values())
    # the status document's rate_hz still reads 0 (its first 1 s window has not closed): not used
    doc = {"sources": {"imu": {"packets": 101, "rate_hz": 0.0}, "dmp": {"packets": 50, "rate_hz": 0.0},
                       "pos": {"packets": 10, "rate_hz": 0.0}}}
    r = rates.update(doc, 10.5)
    assert r == pytest.approx({"imu": 202.0, "dmp": 100.0, "pos": 20.0})


def test_ingest_rates_read_nan_not_zero_when_the_daemon_does_not_answer():
    rates = _IngestRates()
    rates.update({"sources": {k: {"packets": 5} for k in STREAMS}}, 1.0)
    r = rates.update({}, 2.0)
    assert all(np.isnan(v) for v in r.values())


def test_live_line_shows_a_dash_not_zero_for_a_rate_it_could_not_read():
    nan = float("nan")
    line = _live_line(2.0, {"imu": nan, "dmp": nan, "pos": nan}, 200.0, np.array([300]), np.array([0.5]),
                      np.array([0.1]), "?")
    assert line.split()[1:4] == ["-", "-", "-"]


def test_live_line_shows_align_until_the_orientation_offsets_are_fitted():
    line = _live_line(1.0, {"imu": 200.0, "dmp": 100.0, "pos": 20.0}, 199.0, np.array([300, 400]),
                      np.array([0.5, 0.7]), np.array([np.nan, np.nan]), "tracking")
    assert "align" in line and " 200.0" in line and "0.600" in line


def _fake_session(seed: int = 3, duration_s: float = 4.0, occlusion=(1.5, 2.3)):
    """A _Simulator filled from a real simulated session (no thread, no socket) and 'received' poses.

    The poses follow the truth with a small error, so only the figure's construction is under test.
    """
    import msgpack

    from fusiond.sim import lab_timing, simulate

    sim = _Simulator(seed, duration_s, 1, ("127.0.0.1", 9))
    sess = simulate(seed, duration_s, 1, lab_timing())
    t0 = sess.t0_us
    poses = []
    rng = np.random.default_rng(0)
    for d in sess.datagrams:
        if d.stream == "pos":
            msg = decode(d.data)
            in_gap = occlusion[0] <= (d.arrival_us - t0) / 1e6 < occlusion[1]
            if msg.p is None or in_gap:
                sim.gaps.append((msg.dev, d.arrival_us))
            else:
                sim.fixes.append((msg.dev, d.arrival_us, msg.p))
        elif d.stream == "dmp":
            msg = decode(d.data)
            sim.dmp.append((msg.dev, d.arrival_us, msg.q))
    for tr in sess.truth:
        r = msgpack.unpackb(tr.data)
        sim.truth[(r["dev"], r["imu_seq"])] = (r["ts"], tuple(r["p"]), tuple(r["q"]))
        p = tuple(np.asarray(r["p"]) + rng.normal(0, 0.2, 3))
        poses.append(Pose(dev=r["dev"], seq=len(poses), ts=r["ts"], imu_seq=r["imu_seq"], p=p,
                                   q=tuple(r["q"]), ypr=(0.0, 0.0, 0.0), m=0, lat=300))
    return sim, poses


def test_figure_has_the_whole_track_a_zoom_on_the_occlusion_and_both_errors_beside_hold(tmp_path):
    sim, poses = _fake_session()
    fig = build_figure(poses, sim)
    titles = [ax.get_title() for ax in fig.axes]
    assert len(fig.axes) == 4
    assert titles[0].startswith("whole session")
    assert titles[1].startswith("zoom on occlusion")
    assert "position error" in titles[2] and "orientation error" in titles[3]
    lo, hi = fig.axes[1].get_xlim()
    assert lo <= 1.5 and hi >= 2.3 and hi - lo < 3.0  # the zoom holds the occlusion, not the whole session
    for ax in fig.axes[2:]:
        labels = " ".join(line.get_label() for line in ax.get_lines())
        assert "fusiond" in labels and "hold newest" in labels
    fig.savefig(tmp_path / "f.png", dpi=40)
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_figure_zooms_on_the_fastest_move_without_an_occlusion():
    sim, poses = _fake_session(occlusion=(0.0, 0.0))
    sim.gaps.clear()
    fig = build_figure(poses, sim)
    assert fig.axes[1].get_title().startswith("zoom on fastest move")


@pytest.mark.integration
def test_demo_live_rates_are_not_zero_while_poses_flow_and_the_figure_is_written(tmp_path):
    figure = tmp_path / "demo.png"
    proc = subprocess.run([sys.executable, "-m", "fusiond", "demo", "--duration", "4", "--figure", str(figure)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = [line.split() for line in proc.stdout.splitlines() if re.match(r"^\s+\d+\.\d\s+[\d.]+\s", line)]
    # poses/s received in that second; the last row's second holds the session's end (a backlog may drain in it)
    flowing = [r for r in rows[:-1] if float(r[4]) > 50]
    assert len(flowing) >= 2, proc.stdout
    for r in flowing:
        imu, dmp, pos = map(float, r[1:4])
        assert imu > 50 and dmp > 25 and pos > 5, r
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "the README's metrics" in proc.stdout
