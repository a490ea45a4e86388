"""``fusiond evaluate``: metrics core on known answers, and the whole protocol in a small quick variant."""

import argparse
from types import SimpleNamespace

import numpy as np
import pytest

from fusiond.learn.evaluate import (
    ProtocolConfig,
    add_arguments,
    kalman_increments,
    label_description,
    mae,
    make_figures,
    quick_config,
    run_protocol,
    score,
    target_checks,
    write_report,
)


def test_mae_ignores_nan_pairs_and_wraps_angles():
    pred = np.array([[179.0, 1.0, np.nan], [0.0, 3.0, 2.0]])
    ref = np.array([[-179.0, 2.0, 1.0], [1.0, np.nan, 4.0]])
    assert mae(pred, ref, wrap=True) == pytest.approx([1.5, 1.0, 2.0])  # 179 vs -179 is 2 deg apart
    assert mae(pred, ref)[0] == pytest.approx((358.0 + 1.0) / 2)


def test_score_reports_label_and_truth_errors_separately():
    w = SimpleNamespace(y=np.ones((4, 3)), y_truth=np.full((4, 3), 2.0))
    s = score(np.zeros((4, 3)), w, "position")
    assert s["label"] == pytest.approx([1.0] * 3)
    assert s["truth"] == pytest.approx([2.0] * 3)


class _Windows(SimpleNamespace):
    def __len__(self):
        return self.t_end.size


def test_kalman_increments_difference_the_track_at_window_ends():
    t = np.arange(100, dtype=np.int64) * 5000 + 10**9
    track = {(0, 0): {"t": t, "p": np.arange(100)[:, None] * np.array([1.0, 2.0, 3.0]), "ypr": np.zeros((100, 3))}}
    windows = _Windows(t_end=t[[20, 50, 99]], recording=np.zeros(3, np.int32), dev=np.zeros(3, np.int32))
    inc = kalman_increments(track, windows, "position", 10)
    np.testing.assert_allclose(inc, np.tile([10.0, 20.0, 30.0], (3, 1)))  # est(e) - est(e - 10)
    # a window from a stream the filter did not run on stays NaN
    other = _Windows(t_end=t[[20]], recording=np.ones(1, np.int32), dev=np.zeros(1, np.int32))
    assert np.isnan(kalman_increments(track, other, "position", 10)).all()


def test_protocol_config_names_a_bad_key():
    with pytest.raises(ValueError, match="ProtocolConfig.inits"):
        ProtocolConfig(inits=("linear",))


def test_quick_protocol_yields_finite_table1_and_fig5_and_a_report(tmp_path):
    # the --quick protocol shrunk further for the test (same code paths: sim, windows, training, baselines,
    # Kalman filter, figures, report)
    # with the label options that deviate from the paper (the defaults' windows are tested in test_data)
    cfg = quick_config(duration_s=24.0, ratios=(2,), pos_k=2, hidden=8, ori_stride=8, pos_stride=16,
                       val_stride=2, fig4_seconds=2.0, dmp_lag="estimate", pos_spline="smoothing")
    res = run_protocol(cfg, workdir=tmp_path / "sim", progress=False, log=lambda *_: None)
    r2 = res["orientation"]["2"]
    assert np.all(np.isfinite(r2["ocaslstm"]["label"])) and np.all(np.isfinite(r2["ocaslstm"]["truth"]))
    for b in ("zero_order_hold", "constant_velocity", "strapdown", "kalman", "kalman_open_loop"):
        assert np.all(np.isfinite(r2["baselines"][b]["label"])), b
    assert set(res["position"]) == {"uniform_velocity", "uniform_acceleration", "random"}
    for init, r in res["position"].items():
        assert len(r["units"]) == 2
        assert all(np.all(np.isfinite(u["label"])) for u in r["units"]), init
        assert np.all(np.isfinite(r["baselines"]["kalman"]["label"]))
        assert np.all(np.isfinite(r["baselines"]["kalman_open_loop"]["label"]))
    # zero-order hold scores exactly the mean |increment|
    np.testing.assert_allclose(r2["baselines"]["zero_order_hold"]["label"], r2["mean_abs_increment"])
    assert res["data"]["sessions"][0]["seed"] == 101
    (shift,) = res["data"]["dmp_shift_ms"]
    assert 4.0 < shift[0] < 25.0  # one stylus, its DMP lag in the simulator's 5-20 ms range (+- the estimate)
    figs = make_figures(res, tmp_path / "figures")
    for key in ("table1", "fig4_n2", "fig5"):
        assert (tmp_path / "figures").joinpath(figs[key].split("/")[-1]).stat().st_size > 5000, key
    out = write_report(res, tmp_path / "RESULTS.md", figs, "fusiond evaluate --quick")
    text = out.read_text()
    assert "## Table 1" in text and "## Fig. 5" in text and "fusiond evaluate --quick" in text
    assert "figures/fig5_position_units.png" in text
    assert "each device's DMP time stamps were first moved back" in text and "smoothing spline" in text
    assert len(target_checks(res)) >= 4
    # the generalization table: every model scored on a motion family it never trained on too
    assert res["generalize"]["family"] == "tilt"
    g = r2["generalization"]
    assert g["windows"] > 100 and np.all(np.isfinite(g["score"]["label"])) and len(g["ratio_label"]) == 3
    assert all(np.isfinite(r["generalization"]["score"]["label"]).all() for r in res["position"].values())
    assert "## Generalization: scored on a motion family no model trained on (tilt)" in text


def _res(dmp_lag, pos_spline, shifts=None):
    return {"config": {"dmp_lag": dmp_lag, "pos_spline": pos_spline}, "data": {"dmp_shift_ms": shifts or []}}


def test_report_names_lag_corrected_and_smoothed_labels_as_deviations_from_the_paper():
    text = " ".join(label_description(_res("estimate", "smoothing", [{0: 7.25}, {0: 18.5}])))
    assert "Orientation labels: a deviation from the paper" in text and "7.2 to 18.5 ms" in text
    assert "still the DMP's" in text and "Position labels: a deviation from the paper" in text
    assert "targets are unchanged" in text
    plain = " ".join(label_description(_res(None, "cubic")))
    assert "deviation" not in plain and "as the paper" in plain


def test_cli_label_options_reach_the_protocol_config():
    ap = argparse.ArgumentParser()
    add_arguments(ap)
    args = ap.parse_args([])
    assert (args.dmp_lag, args.pos_spline) == ("none", "cubic")  # the paper's labels by default
    args = ap.parse_args(["--dmp-lag", "estimate", "--pos-spline", "smoothing"])
    assert (args.dmp_lag, args.pos_spline) == ("estimate", "smoothing")
    with pytest.raises(SystemExit):
        ap.parse_args(["--dmp-lag", "guess"])
    with pytest.raises(ValueError, match="ProtocolConfig.dmp_lag"):
        ProtocolConfig(dmp_lag="none")


def test_ori_epochs_rule_gives_each_ratio_the_count_of_the_largest_listed_ratio_at_or_below_it():
    cfg = ProtocolConfig(ori_epochs=((2, 30), (8, 45), (10, 50)))
    assert [cfg.ori_epochs_for(n) for n in (1, 2, 4, 8, 9, 10, 12)] == [30, 30, 30, 45, 45, 50, 50]
    assert ProtocolConfig(ori_epochs=7).ori_epochs_for(10) == 7
    with pytest.raises(ValueError, match="ProtocolConfig.ori_epochs"):
        ProtocolConfig(ori_epochs=((2, 0),))


def test_default_protocol_trains_fixed_epochs_with_a_cap_far_above_the_training_time():
    cfg = ProtocolConfig()
    assert cfg.ori_epochs_for(10) > cfg.ori_epochs_for(2)  # the larger ratios train longer
    assert cfg.ori_minutes >= 5.0 and cfg.pos_minutes >= 5.0  # a safety cap, not a budget


def test_protocol_training_does_not_depend_on_wall_clock_time_below_the_cap(tmp_path, monkeypatch):
    import fusiond.learn.train as train_mod

    class SlowClock:  # every reading 20 s after the previous one: a heavily loaded machine
        now = 0.0

        def monotonic(self):
            self.now += 20.0
            return self.now

    # quick_config's own caps: generous enough that even this clock does not cut its training short
    cfg = quick_config(duration_s=16.0, ratios=(2,), pos_k=1, hidden=4, ori_epochs=2, pos_epochs=1,
                       ori_stride=16, pos_stride=32, patience=2, inits=("uniform_velocity",), fig4_seconds=1.0)
    quiet = dict(progress=False, log=lambda *_: None)
    a = run_protocol(cfg, workdir=tmp_path / "a", **quiet)
    monkeypatch.setattr(train_mod, "time", SlowClock())
    b = run_protocol(cfg, workdir=tmp_path / "b", **quiet)
    for res in (a, b):
        assert res["orientation"]["2"]["epochs"] == 2 and res["orientation"]["2"]["stop"] == "epochs"
    assert a["orientation"]["2"]["ocaslstm"] == b["orientation"]["2"]["ocaslstm"]
    assert a["orientation"]["2"]["val_loss"] == b["orientation"]["2"]["val_loss"]
    assert a["position"]["uniform_velocity"]["units"] == b["position"]["uniform_velocity"]["units"]


def test_report_flags_a_model_cut_short_by_the_wall_clock_cap():
    from fusiond.learn.evaluate import capped_models, training_rule

    res = {"orientation": {"2": {"stop": "epochs"}, "10": {"stop": "time_cap"}},
           "position": {"random": {"stop": "early_stop"}}}
    assert capped_models(res) == ["OCasLSTM n=10"]
    rule = training_rule({"ori_epochs": [[2, 30], [10, 50]], "pos_epochs": 8, "lr": 3e-3, "ori_lr_schedule": "cosine",
                          "lr_final": 0.03, "patience": 4, "ori_minutes": 6.0, "pos_minutes": 8.0})
    assert "n=2: 30, n=10: 50 epochs" in rule and "safety cap" in rule and "not reproducible" in rule
    assert "wall-clock budget" not in rule


def test_evaluate_help_shows_the_protocol_defaults(capsys):
    from fusiond.cli import main as fusiond_main
    from fusiond.learn.evaluate import ProtocolConfig

    with pytest.raises(SystemExit):
        fusiond_main(["evaluate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    cfg = ProtocolConfig()
    assert f"(default {' '.join(map(str, cfg.seeds))};" in text and f"(default {cfg.duration_s:g};" in text


def test_evaluate_writes_into_out_by_default_and_into_docs_only_when_told(tmp_path, monkeypatch):
    # `fusiond evaluate --quick` must leave the shipped docs/RESULTS.md alone: the default lands in out/
    # (gitignored) under the working directory; the report is rewritten here from a saved results.json
    from pathlib import Path

    from fusiond.learn.evaluate import main

    saved = Path(__file__).resolve().parents[2] / "docs" / "figures" / "results.json"
    ap = argparse.ArgumentParser()
    add_arguments(ap)
    assert ap.parse_args([]).out == "out/RESULTS.md"
    monkeypatch.chdir(tmp_path)
    assert main(ap.parse_args(["--report-only", str(saved)])) == 0
    assert (tmp_path / "out" / "RESULTS.md").read_text().startswith("# ")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert main(ap.parse_args(["--report-only", str(saved), "--out", str(tmp_path / "docs" / "R.md")])) == 0
    assert (tmp_path / "docs" / "R.md").is_file()
