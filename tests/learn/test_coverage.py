"""``fusiond summarize --coverage``: what a recording's motion covers against the shipped training data."""

import json

import numpy as np
import pytest

from fusiond.learn import coverage as cv


@pytest.fixture(scope="module")
def general(tmp_path_factory):
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    p = tmp_path_factory.mktemp("cov") / "general.mcap"
    write_session(str(p), simulate(seed=2104, duration_s=20.0))
    return p


@pytest.fixture(scope="module")
def still(tmp_path_factory):
    from fusiond.recording import write_session
    from fusiond.sim import SimConfig, simulate

    p = tmp_path_factory.mktemp("cov") / "still.mcap"
    write_session(str(p), simulate(seed=2105, duration_s=12.0, config=SimConfig().at_rest()))
    return p


def test_stereo_latency_and_dmp_lag_are_estimated_near_what_the_simulator_drew(general):
    from fusiond.recording import load_recording, read_metadata

    rec = load_recording(str(general))
    drawn = json.loads(read_metadata(general)["sim_params"])[0]
    q = cv.stylus_quantities(rec, rec.devs[0])
    assert q["stereo_latency_ms"] == pytest.approx(drawn["stereo"]["latency_ms"], abs=2.0)
    assert q["dmp_lag_ms"] is not None and 0.0 < q["dmp_lag_ms"] < 60.0
    assert 0.0 <= q["occlusion_share"] < 0.5


def test_occlusion_share_counts_the_time_without_fixes(general):
    from fusiond.recording import load_recording

    rec = load_recording(str(general))
    dev = rec.devs[0]
    before = cv.stylus_quantities(rec, dev)["occlusion_share"]
    p = rec.pos[dev]["p"]
    k = len(p)
    p[k // 4: 3 * k // 4] = np.nan  # half the fixes gone
    after = cv.stylus_quantities(rec, dev)["occlusion_share"]
    assert 0.48 <= after <= before + 0.52  # the half plus the occlusions outside it (some fall inside)


def test_a_still_recording_is_thin_where_the_reference_moves_and_says_what_to_record(general, still):
    ref = cv.coverage_of_paths([general])
    cov = cv.coverage_of_paths([still])
    cmp = cv.compare(cov, ref)
    assert not cmp["sufficient"]
    keys = {t["key"] for t in cmp["thin"]}
    assert {"speed_mm_s", "turn_deg_s"} <= keys
    assert any(t["prompt"].startswith("sweep the tip") for t in cmp["thin"])
    assert cv.compare(ref, ref, min_seconds=0.0)["sufficient"]  # a recording covers itself (shares alone)


def test_prompts_name_the_movement_of_the_missing_range():
    assert cv.prompt_for("x_mm", -np.inf, -100.0) == "reach far to the left (about 100 mm from the middle)"
    assert cv.prompt_for("tilt_deg", 20.0, 30.0) == "tilt 25 deg from vertical and hold"
    assert cv.prompt_for("speed_mm_s", 0.0, 5.0) == "stay still 5 s"


def test_summarize_coverage_compares_with_the_shipped_training_data(still, capsys):
    from fusiond.cli import main as fusiond_main

    assert cv.shipped_coverage() is not None  # written into models/*.json by tools/shipped_coverage.py
    assert fusiond_main(["summarize", "--coverage", str(still)]) == 0
    out = capsys.readouterr().out
    assert "time in occlusion" in out and "DMP lag estimated" in out and "stereo latency" in out
    assert "WARNING" in out and "record more of" in out and "THIN" in out
    assert fusiond_main(["summarize", "--coverage", "--json", str(still)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["comparison"]["sufficient"] is False and doc["coverage"]["seconds"] > 10
