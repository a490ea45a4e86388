"""The recipe in one place (fusiond/learn/recipes.py), the label-kind options, and the daemon's recipe check."""

import json
import shutil
import sys
from pathlib import Path

import pytest

from fusiond.core.fusion import FusionConfig
from fusiond.core.recipe_check import recipe_mismatches
from fusiond.learn import recipes
from fusiond.learn.config import TrainConfig, default_model_config
from fusiond.learn.evaluate import ProtocolConfig

ROOT = Path(__file__).resolve().parents[2]


def test_every_user_of_the_recipe_reads_the_same_values():
    sys.path.insert(0, str(ROOT / "tools"))
    import train_shipped

    assert train_shipped.RECIPES is recipes.RECIPES
    assert train_shipped.TRAIN_SEEDS == recipes.SIM["train_seeds"]
    t, p = TrainConfig(), ProtocolConfig()
    assert t.lr_final == p.lr_final == recipes.LR_FINAL
    assert t.lr == p.lr == recipes.LR and t.batch == p.batch == recipes.BATCH
    assert t.patience == recipes.PATIENCE["orientation"] and p.patience == recipes.PROTOCOL_PATIENCE
    for kind in ("orientation", "position"):
        m = default_model_config(kind)
        for key, value in recipes.RECIPES[kind]["model"].items():
            if kind == "orientation" and key == "gamma":
                continue
            assert getattr(m, key) == value, (kind, key)


def test_quick_recipe_shortens_training_and_leaves_the_recipe_alone():
    q = recipes.recipe("position", quick=True)
    assert q["train"]["epochs"] == recipes.QUICK["epochs"] and q["window"]["samples"] == recipes.QUICK["samples"]
    assert recipes.RECIPES["position"]["train"]["epochs"] == 10 and "samples" not in recipes.RECIPES["position"]["window"]


def test_fine_tune_recipe_replaces_the_optimiser_values_only_and_leaves_the_recipe_alone():
    from fusiond.learn.train_all import configs

    for kind in ("orientation", "position"):
        ft = recipes.recipe(kind, fine_tune=True)
        want = dict(recipes.RECIPES[kind]["train"], **recipes.FINE_TUNE[kind])
        assert ft["train"] == want
        assert ft["model"] == recipes.RECIPES[kind]["model"] and ft["window"] == recipes.RECIPES[kind]["window"]
        _, t_ft, _ = configs(kind, fine_tune=True)
        _, t_sc, _ = configs(kind)
        for key, value in recipes.FINE_TUNE[kind].items():
            assert getattr(t_ft, key) == value, (kind, key)
        for key, value in recipes.RECIPES[kind]["train"].items():
            assert getattr(t_sc, key) == value, (kind, key)
    assert recipes.FINE_TUNE["orientation"], "the orientation fine-tune differs from the shipped recipe"
    assert recipes.RECIPES["orientation"]["train"]["stride"] == 2 and "lr_schedule" not in recipes.RECIPES["orientation"]["train"]
    q = recipes.recipe("orientation", quick=True, fine_tune=True)
    assert q["train"]["epochs"] == recipes.QUICK["epochs"]
    # rehearsal and L2-SP-like options belong to the fine-tune only: the shipped recipe (from scratch) has none
    for kind in ("orientation", "position"):
        _, t_sc, _ = configs(kind)
        assert (t_sc.rehearsal, t_sc.l2sp, t_sc.ema, t_sc.wise, t_sc.train_on_val) == (0.0, 0.0, 0.0, 1.0, False)
        assert t_sc.augment == "none"
    # the mirror: the orientation fine-tune's only (the position labels have no mirror)
    assert configs("orientation", fine_tune=True)[1].augment == "mirror"
    assert configs("position", fine_tune=True)[1].augment == "none"


def test_rehearsal_data_is_the_first_of_the_shipped_training_sessions():
    assert set(recipes.REHEARSAL["seeds"]) <= set(recipes.SIM["train_seeds"])
    assert recipes.REHEARSAL["duration_s"] == recipes.SIM["duration_s"]
    assert recipes.REHEARSAL["styluses"] == recipes.SIM["styluses"]


def test_train_command_takes_the_shipped_label_kinds_by_default_and_as_options():
    import argparse

    from fusiond.learn import train as train_cmd

    parser = argparse.ArgumentParser()
    train_cmd.add_arguments(parser)
    a = parser.parse_args(["position", "--data", "x.mcap", "--out", "p.pt"])
    assert (a.dmp_lag, a.pos_spline) == (recipes.DMP_LAG, recipes.POS_SPLINE)
    b = parser.parse_args(["all", "--data", "x.mcap", "--out", "m/", "--dmp-lag", "none", "--pos-spline", "cubic"])
    assert (b.target, b.dmp_lag, b.pos_spline) == ("all", "none", "cubic")


def test_shipped_sidecars_record_their_recipe_and_fit_the_default_cascade():
    for kind in ("orientation", "position"):
        meta = json.loads((ROOT / "models" / f"{kind}.json").read_text())
        assert meta["recipe"]["window"]["dmp_lag"] == "estimate"
    assert recipe_mismatches(ROOT / "models", FusionConfig(estimator="cascade")) == []
    assert recipe_mismatches(ROOT / "models", FusionConfig()) == []  # the filter loads no cells


def _model_dir(tmp_path, **window):
    d = tmp_path / "m"
    d.mkdir()
    for kind in ("orientation", "position"):
        meta = json.loads((ROOT / "models" / f"{kind}.json").read_text())
        meta["recipe"]["window"].update(window)
        (d / f"{kind}.json").write_text(json.dumps(meta))
    return d


def test_recipe_check_names_a_dmp_label_kind_the_daemon_does_not_run(tmp_path):
    d = _model_dir(tmp_path)
    msgs = recipe_mismatches(d, FusionConfig.paper())  # the paper places DMP fixes at their stamps
    assert len(msgs) == 2 and all("dmp_lag_estimate = false" in m for m in msgs)
    (tmp_path / "b").mkdir()
    d2 = _model_dir(tmp_path / "b", dmp_lag=None)
    msgs = recipe_mismatches(d2, FusionConfig(estimator="cascade"))
    assert len(msgs) == 2 and all("--dmp-lag estimate" in m for m in msgs)


def test_recipe_check_names_an_imu_rate_the_cells_were_not_trained_at(tmp_path):
    d = _model_dir(tmp_path)
    msgs = recipe_mismatches(d, FusionConfig(estimator="cascade", nominal_imu_rate_hz=1000.0))
    assert len(msgs) == 2 and all("200 Hz" in m and "1000 Hz" in m for m in msgs)


def test_recipe_check_says_when_a_sidecar_has_no_recipe(tmp_path):
    d = _model_dir(tmp_path)
    meta = json.loads((d / "position.json").read_text())
    del meta["recipe"]
    (d / "position.json").write_text(json.dumps(meta))
    msgs = recipe_mismatches(d, FusionConfig(estimator="cascade"))
    assert msgs == [msgs[0]] and "records no recipe" in msgs[0]


def test_daemon_warns_at_start_up_when_the_recipe_does_not_fit(tmp_path, caplog):
    from fusiond.service.config_load import parse_config
    from fusiond.service.engine import load_engine

    d = tmp_path / "models"
    shutil.copytree(ROOT / "models", d)
    cfg = parse_config({"model": {"dir": str(d)}, "fusion": {"estimator": "cascade", "dmp_lag_estimate": False}})
    with caplog.at_level("WARNING"):
        load_engine(cfg)
    assert any("dmp_lag_estimate = false" in r.getMessage() for r in caplog.records)
