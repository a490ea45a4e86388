"""The shipped models (models/*.onnx) through the whole fusion core (the cascade engine) on a short session they
never saw.

Seed 2100 (tools/train_shipped.py trains on 1000-1005, bench/accuracy.py scores 2000-2004), 15 s, one
stylus, stereo latency 35 ms, occlusions on.  Bounds from the measurement (2026-12-13, shipped models of
that day): default fusion position MAE 0.49 mm (hold-newest-fix 0.46), the paper's fusion 2.58 mm;
orientation 0.88 deg (hold 1.00; the DMP's own floor: its mounting misalignment and yaw wander, see
docs/LEARNING.md).  The bounds leave 20-30 % margin, so a regression of the cells or the tracker fails.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fusiond.core.cells import default_model_dir, load_cells
from fusiond.core.fusion import Fusion, FusionConfig
from fusiond.protocol.codec import decode
from fusiond.protocol.messages import Imu
from fusiond.replay import accuracy_against_truth, replay

SEED = 2100
DURATION_S = 15.0
CASCADE = FusionConfig(estimator="cascade")  # the cells' engine, with the measured deviations

pytestmark = pytest.mark.skipif(not (default_model_dir() / "position.json").exists(),
                                reason="no shipped models (run tools/train_shipped.py)")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from fusiond.recording import write_session
    from fusiond.sim import simulate
    from fusiond.sim.config import SimConfig, fixed

    cfg = SimConfig()
    cfg = dataclasses.replace(cfg, stereo=dataclasses.replace(cfg.stereo, latency_ms=fixed(35.0),
                                                              occlusions_per_min=fixed(3.0)))
    sess = simulate(seed=SEED, duration_s=DURATION_S, styluses=1, config=cfg)
    path = tmp_path_factory.mktemp("shipped") / "s2100.mcap"
    write_session(path, sess)
    return sess, path


@pytest.fixture(scope="module")
def scored(session):
    _, path = session
    res = replay(path, None, fusion_config=CASCADE)
    return res, accuracy_against_truth(path, res.poses)[0]


def test_shipped_cells_load_by_default_with_the_documented_shapes():
    cells = load_cells()
    assert (cells.orientation.n, cells.position.n) == (2, 10)
    assert cells.position.k >= 2  # k = 1 self-fed is worse than a baseline (models.py)
    for name in ("orientation.onnx", "position.onnx", "position-init.onnx", "orientation.pt", "position.pt",
                 "orientation.md", "position.md"):
        p = default_model_dir() / name
        assert p.exists() and p.stat().st_size < 4_000_000, name


def test_every_imu_sample_after_initialization_gets_a_pose(session, scored):
    sess, _ = session
    res, _ = scored
    seqs = [decode(d.data).seq for d in sess.datagrams if d.stream == "imu"]
    seqs = sorted(set(seqs))  # the link duplicates a few datagrams; lost ones are bridged without a pose
    got = [p.imu_seq for p in res.poses]
    assert len(got) == len(set(got)), "one pose per IMU sample"
    first = got[0]
    expected = {s for s in seqs if s >= first}
    assert set(got) == expected
    st = res.status["styluses"]["0"]
    assert st["initializations"] == 1 and st["refreshes"] > 0.8 * DURATION_S * 20 * 0.8


def test_shipped_cells_track_an_unseen_session_within_the_measured_bounds(scored):
    _, acc = scored
    fused, hold = acc["fused"], acc["hold_newest_fix"]
    assert fused["pos_mae_mm"] < 0.65, fused  # measured 0.49
    assert fused["pos_p99_mm"] < 8.0, fused
    assert fused["pos_mae_mm"] < 1.4 * hold["pos_mae_mm"]
    assert fused["ori_mae_deg"] < 1.05, fused  # measured 0.88
    assert fused["ori_mae_deg"] < hold["ori_mae_deg"]


def test_measured_defaults_beat_the_papers_fusion_on_position(session, scored):
    _, path = session
    _, acc = scored
    paper = accuracy_against_truth(path, replay(path, None, fusion_config=FusionConfig.paper()).poses)[0]["fused"]
    assert acc["fused"]["pos_mae_mm"] < 0.4 * paper["pos_mae_mm"]  # measured 0.49 vs 2.58 mm


def test_daemon_finds_the_dmp_lag_of_an_unseen_device(session, scored):
    sess, _ = session
    res, _ = scored
    true_ms = sess.params[0]["dmp"]["latency_ms"]
    est_ms = res.status["styluses"]["0"]["dmp_lag_ms"] + FusionConfig().gyro_delay_ms  # relative to the gyro
    assert abs(est_ms - true_ms) < 1.5, (est_ms, true_ms)


def test_shipped_sidecars_record_the_200_hz_imu_rate_they_were_trained_at():
    import json

    for kind in ("orientation", "position"):
        meta = json.loads((default_model_dir() / f"{kind}.json").read_text())
        assert meta["imu_rate_hz"] == pytest.approx(200.0, rel=1e-3)
        assert all(s["imu_rate_hz"] == pytest.approx(200.0, rel=1e-3) for s in meta["checkpoint"]["sources"])
