"""tools/learning_curve.py's training seeds: the model directories' names and the report over the seeds."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import learning_curve as lc  # noqa: E402


def _result(figures):
    """A result with one estimator per ``{name: (pos all, ori)}``, the same on three sessions but scaled."""
    sessions = {}
    for i, scale in enumerate((1.0, 0.9, 1.1)):
        est = {"filter": {"all": 0.7, "vis": 0.7, "settled": 0.3, "ori": 0.14},
               "shipped": {"all": 0.57, "vis": 0.56, "settled": 0.55, "ori": 0.37}}
        for n, (p, o) in figures.items():
            est[n] = {"all": p * scale, "vis": p * scale, "settled": p * scale, "ori": o * scale}
        base = {b: {"all": 0.9, "vis": 0.8, "settled": 0.9} for b in ("kalman", "cv", "hold")}
        base["hold"]["ori"] = 1.0
        sessions[str(3990 + i)] = {"estimators": est, "baselines": base,
                                   "live_replay_identical": {"0": {"identical": True}}}
    return {"sessions": sessions}


def test_seed_zero_keeps_the_names_other_seeds_add_a_suffix(tmp_path):
    assert lc.model_dir(tmp_path, 2.5, "fine-tuned").name == "models-2p5min-fine-tuned"
    assert lc.model_dir(tmp_path, 2.5, "fine-tuned", 0).name == "models-2p5min-fine-tuned"
    assert lc.model_dir(tmp_path, 5, "scratch", 2).name == "models-5min-scratch-seed2"
    assert lc.model_name(5, "scratch") == "5min scratch" and lc.model_name(1, "fine-tuned", 1) == "1min fine-tuned seed1"
    for m, v, s in ((2.5, "fine-tuned", 0), (10, "scratch", 2), (1, "fine-tuned", 11)):
        assert lc.parse_name(lc.model_name(m, v, s)) == (m, v, s)
    assert lc.parse_name("shipped") is None and lc.parse_name("filter") is None


def test_one_seed_no_section_several_seeds_the_medians_and_the_paired_counts():
    one = _result({"2.5min fine-tuned": (0.55, 0.181), "5min scratch": (0.58, 0.180)})
    assert lc.over_seeds(one) == {}
    assert not any("training seeds" in line for line in lc.report(one))
    r = _result({"2.5min fine-tuned": (0.55, 0.181), "5min scratch": (0.58, 0.180),
                 "2.5min fine-tuned seed1": (0.54, 0.179), "5min scratch seed1": (0.57, 0.182),
                 "2.5min fine-tuned seed2": (0.56, 0.185), "5min scratch seed2": (0.59, 0.184)})
    ov = lc.over_seeds(r)
    ft, sc = ov["models"]["2.5min fine-tuned"], ov["models"]["5min scratch"]
    assert ft["seeds"] == sc["seeds"] == [0, 1, 2]
    assert abs(ft["ori"]["median"] - 0.181) < 1e-12 and abs(sc["ori"]["median"] - 0.182) < 1e-12
    assert abs(ft["ori"]["min"] - 0.179) < 1e-12 and abs(ft["ori"]["max"] - 0.185) < 1e-12
    (pr,) = ov["pairs"]
    assert (pr["fine_tuned_minutes"], pr["scratch_minutes"], pr["seeds"]) == (2.5, 5, [0, 1, 2])
    assert pr["ori"]["reached"] and pr["ori"]["paired_reached"] == 1  # seed 1 only: 0.179 <= 0.182
    assert pr["all"]["reached"] and pr["all"]["paired_reached"] == 3
    text = "\n".join(lc.report(r))
    assert "medians over training seeds" in text and "paired 1/3" in text and "cascade 5min scratch seed2" in text
    # a pair is judged on the seeds both models have
    del r["sessions"]["3990"]["estimators"]["5min scratch seed2"]
    for s in r["sessions"].values():
        s["estimators"].pop("5min scratch seed2", None)
    assert lc.over_seeds(r)["pairs"][0]["seeds"] == [0, 1]
