"""Training, checkpoints and export on a small physics toy shaped like fusiond.learn.data's Windows."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fusiond.core.cells import OrientationCell, PositionModel
from fusiond.learn.checkpoint import load_checkpoint
from fusiond.learn.config import ModelConfig, TrainConfig
from fusiond.learn.export import export_checkpoint
from fusiond.learn.models import build_model
from fusiond.learn.train import _val_loss, evaluate, fit, prepare, train

G = 9.80665
DT = 0.005  # s, 200 Hz IMU


def _smooth(rng, t, amp, k=4):
    """Sum of k random sinusoids (0.2-3 Hz) per axis: [T, 3]."""
    out = np.zeros((t.size, 3))
    for _ in range(k):
        f = rng.uniform(0.2, 3.0, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        out += amp / k * np.sin(2 * np.pi * f * t[:, None] + ph)
    return out


def toy_splits(target: str, m: int, n: int, samples: int = 2400, seed: int = 0):
    """A rigid body with smooth rotation and translation; Windows-like splits (8:1:1 in time order)."""
    rng = np.random.default_rng(seed)
    t = np.arange(samples) * DT
    w = _smooth(rng, t, 1.5)  # rad/s body
    rots = [Rotation.identity()]
    for i in range(samples - 1):
        rots.append(rots[-1] * Rotation.from_rotvec(w[i] * DT))
    r = Rotation.concatenate(rots)
    acc = _smooth(rng, t, 2.0)  # m/s^2 ENU
    vel = np.cumsum(acc, axis=0) * DT + rng.normal(0, 0.05, 3)
    pos = np.cumsum(vel, axis=0) * DT * 1000.0  # mm
    a_body = r.inv().apply(acc + [0.0, 0.0, G]) + rng.normal(0, 0.02, (samples, 3))
    g_body = w + rng.normal(0, 0.002, (samples, 3))
    imu = np.hstack([a_body, g_body]).astype(np.float32)
    q = np.roll(r.as_quat(), 1, axis=1).astype(np.float32)
    if target == "orientation":
        label = r.as_euler("ZYX", degrees=True)
        label = np.unwrap(label, period=360.0, axis=0)
    else:
        label = pos
    big_n = m + n - 1
    ends = np.arange(big_n - 1 + 2 * n, samples)
    idx = ends[:, None] + np.arange(-big_n + 1, 1)[None, :]
    s = ends - n  # start of the last n steps
    win = dict(
        imu=imu[idx], q=q[idx],
        y=(label[ends] - label[s]).astype(np.float32),
        y_prev=np.stack([label[s - n] - label[s - 2 * n], label[s] - label[s - n]], axis=1).astype(np.float32),
        y0=label[s].astype(np.float32),
        t_end=(ends * 5000).astype(np.int64), recording=np.zeros(ends.size, np.int32),
    )
    win["y_truth"] = win["y"].copy()
    cut = [int(ends.size * 0.8), int(ends.size * 0.9)]
    parts = [slice(0, cut[0] - big_n), slice(cut[0], cut[1] - big_n), slice(cut[1], None)]
    sp = [SimpleNamespace(**{k: v[p] for k, v in win.items()}) for p in parts]
    return SimpleNamespace(train=sp[0], val=sp[1], test=sp[2], stats={}, sources=[])


QUICK = TrainConfig(epochs=4, batch=64, lr=5e-3, patience=4, threads=1, seed=0)


def test_tiny_orientation_training_reduces_validation_loss():
    cfg = ModelConfig("orientation", m=6, n=2, hidden=16, features="ag_up")
    splits = toy_splits("orientation", cfg.m, cfg.n)
    model, history, stats, prep = fit(splits, cfg, QUICK, progress=False, log=lambda *_: None)
    torch.manual_seed(QUICK.seed)
    untrained = build_model(cfg)
    untrained.set_stats(stats["feat_mean"], stats["feat_std"], stats["y_mean"], stats["y_std"])
    before = _val_loss(untrained, prep["val"])
    after = min(h["val_loss"] for h in history)
    assert after < 0.5 * before, (before, after)
    # the restored weights are the best epoch's
    assert _val_loss(model, prep["val"]) == pytest.approx(after, rel=1e-5)
    metrics = evaluate(model, prep["test"])
    assert all(np.isfinite(metrics["mae_label"]))


def test_position_training_reports_every_unit_and_the_self_fed_cell():
    cfg = ModelConfig("position", m=4, n=5, k=2, hidden=8, features="enu", gamma="uniform_velocity")
    splits = toy_splits("position", cfg.m, cfg.n, samples=1500)
    tcfg = TrainConfig(epochs=2, batch=64, threads=1, seed=0)
    model, history, _, prep = fit(splits, cfg, tcfg, progress=False, log=lambda *_: None)
    m = evaluate(model, prep["test"])
    assert len(m["per_unit"]) == 2
    assert len(m["mae_label_selffed"]) == 3 and all(np.isfinite(m["mae_label_selffed"]))
    assert m["mae_truth"] == pytest.approx(m["mae_label"])  # toy truth == labels


def test_training_is_deterministic_for_a_seed():
    cfg = ModelConfig("orientation", m=4, n=2, hidden=8, features="ag")
    splits = toy_splits("orientation", cfg.m, cfg.n, samples=800)
    tcfg = TrainConfig(epochs=1, batch=64, threads=1, seed=5)
    a = fit(splits, cfg, tcfg, progress=False)[1][0]["val_loss"]
    b = fit(splits, cfg, tcfg, progress=False)[1][0]["val_loss"]
    assert a == b


def test_checkpoint_round_trip_and_exported_cells_reproduce_the_test_metrics(tmp_path):
    cfg = ModelConfig("position", m=4, n=3, k=2, hidden=8, features="enu", gamma="uniform_acceleration")
    splits = toy_splits("position", cfg.m, cfg.n, samples=1200)
    out = tmp_path / "pos.pt"
    ckpt = train(splits, cfg, TrainConfig(epochs=1, batch=64, threads=1), out, window={"m": 4, "n": 3},
                 sources=[{"path": "toy", "sha256": "0" * 64, "samples": 1200}], progress=False)
    assert (tmp_path / "pos.md").read_text().startswith("# pos: PCasLSTM")
    back = load_checkpoint(out)
    assert back.model == cfg and back.train == ckpt.train
    assert back.sources[0]["sha256"] == "0" * 64 and back.metrics["windows"] == ckpt.metrics["windows"]
    for k, v in ckpt.state_dict.items():
        torch.testing.assert_close(back.state_dict[k], v)

    export_checkpoint(back, tmp_path / "pos.onnx")
    pm = PositionModel(tmp_path / "pos.json")
    te = prepare(splits.test, cfg, np.random.default_rng(0))
    aux = pm.initialize(te.x.numpy(), te.gamma.numpy())
    model = back.build()
    with torch.no_grad():
        ref = model.init_aux(te.x, te.gamma).numpy()
    np.testing.assert_allclose(aux, ref, atol=1e-4)


def test_orientation_export_runs_on_feature_rows_of_the_runtime(tmp_path):
    cfg = ModelConfig("orientation", m=4, n=2, hidden=8, features="ag_up")
    splits = toy_splits("orientation", cfg.m, cfg.n, samples=800)
    train(splits, cfg, TrainConfig(epochs=1, batch=64, threads=1), tmp_path / "ori.pt", progress=False)
    export_checkpoint(tmp_path / "ori.pt", tmp_path / "ori.onnx")
    cell = OrientationCell(tmp_path / "ori.json")
    w = splits.test
    rows = np.stack([cell.features(w.imu[0, i, :3], w.imu[0, i, 3:], w.q[0, i]) for i in range(cfg.m)])
    model = load_checkpoint(tmp_path / "ori.pt").build()
    x = prepare(w, cfg, np.random.default_rng(0)).x[:1, : cfg.m]
    from fusiond.learn.models import CellGraph

    with torch.no_grad():
        ref = CellGraph(model)(x).numpy()
    np.testing.assert_allclose(cell.predict(rows[None]), ref, atol=1e-5)


def test_train_command_runs_end_to_end_on_a_simulated_recording(tmp_path):
    import argparse

    from fusiond.learn import train as train_cmd
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    rec = tmp_path / "s.mcap"
    write_session(str(rec), simulate(seed=3, duration_s=12.0))
    parser = argparse.ArgumentParser()
    train_cmd.add_arguments(parser)
    out = tmp_path / "pos.pt"
    args = parser.parse_args(["position", "--data", str(rec), "--ratio", "4", "--init", "ua", "--k", "2",
                              "--hidden", "8", "--epochs", "1", "--threads", "1", "--quick", "--no-progress",
                              "--out", str(out)])
    assert train_cmd.main(args) == 0
    ckpt = load_checkpoint(out)
    assert ckpt.model.gamma == "uniform_acceleration" and ckpt.model.k == 2 and ckpt.model.n == 4
    assert ckpt.sources and len(ckpt.sources[0]["sha256"]) == 64
    assert ckpt.metrics["windows"] > 0 and len(ckpt.metrics["mae_truth"]) == 3
    assert (tmp_path / "pos.md").exists()


class _SlowClock:
    """A stand-in for the ``time`` module whose clock jumps ``step_s`` seconds at every reading."""

    def __init__(self, step_s: float):
        self.now, self.step_s = 0.0, step_s

    def monotonic(self) -> float:
        self.now += self.step_s
        return self.now


def test_training_below_the_cap_does_not_depend_on_wall_clock_time(monkeypatch):
    import fusiond.learn.train as train_mod

    cfg = ModelConfig("orientation", m=4, n=2, hidden=8, features="ag")
    splits = toy_splits("orientation", cfg.m, cfg.n, samples=800)
    tcfg = TrainConfig(epochs=3, batch=64, threads=1, seed=5, patience=3, max_minutes=600.0,
                       lr_schedule="cosine", lr_final=0.1)
    fast = fit(splits, cfg, tcfg, progress=False, log=lambda *_: None)
    monkeypatch.setattr(train_mod, "time", _SlowClock(30.0))  # a machine where every reading is 30 s later
    slow = fit(splits, cfg, tcfg, progress=False, log=lambda *_: None)
    assert [h["val_loss"] for h in slow[1]] == [h["val_loss"] for h in fast[1]]
    assert slow[1][-1]["stop"] == fast[1][-1]["stop"] == "epochs"
    for a, b in zip(slow[0].state_dict().values(), fast[0].state_dict().values()):
        assert torch.equal(a, b)


def test_wall_clock_cap_stops_training_and_says_so(monkeypatch):
    import fusiond.learn.train as train_mod

    cfg = ModelConfig("orientation", m=4, n=2, hidden=8, features="ag")
    splits = toy_splits("orientation", cfg.m, cfg.n, samples=800)
    monkeypatch.setattr(train_mod, "time", _SlowClock(100.0))  # 100 s per reading: past 1 min after epoch 1
    logged = []
    _, history, _, _ = fit(splits, cfg, TrainConfig(epochs=5, batch=64, threads=1, max_minutes=1.0),
                           progress=False, log=logged.append)
    assert len(history) == 1 and history[-1]["stop"] == "time_cap"
    assert any("not reproducible" in line for line in logged)


def test_cosine_learning_rate_falls_from_lr_to_its_final_fraction():
    tcfg = TrainConfig(lr=1e-2, epochs=11, lr_schedule="cosine", lr_final=0.1)
    lrs = [tcfg.lr_at(e) for e in range(1, 12)]
    assert lrs[0] == pytest.approx(1e-2) and lrs[-1] == pytest.approx(1e-3)
    assert lrs[5] == pytest.approx(0.5 * (1e-2 + 1e-3))  # halfway down at the middle epoch
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    assert TrainConfig(lr=1e-2, epochs=11).lr_at(11) == 1e-2  # constant by default
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="step")


def test_train_help_shows_the_defaults_of_the_config_dataclasses(capsys):
    import re

    from fusiond.cli import main as fusiond_main
    from fusiond.learn.config import TrainConfig, default_model_config

    with pytest.raises(SystemExit) as e:
        fusiond_main(["train", "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    t, o = TrainConfig(), default_model_config("orientation", 2)
    for flag, value in (("--epochs", t.epochs), ("--batch", t.batch), ("--lr", f"{t.lr:g}"), ("--seed", t.seed),
                        ("--hidden", o.hidden)):
        assert re.search(rf"{flag} \S+ [^-]*\(default {re.escape(str(value))}\b", text), flag
    assert "(default: False)" not in text and "(default: None)" not in text



def test_train_refuses_a_file_that_is_not_a_recording_with_the_message_of_every_recording_command(tmp_path, capsys):
    from fusiond.cli import main as fusiond_main

    bad = tmp_path / "notes.mcap"
    bad.write_text("not a recording\n")
    assert fusiond_main(["train", "orientation", "--data", str(bad), "--out", str(tmp_path / "o.pt")]) == 2
    assert capsys.readouterr().err == (f"fusiond train: {bad}: not an MCAP recording "
                                       "(it does not start with the MCAP magic bytes)\n")
    assert not (tmp_path / "o.pt").exists()


@pytest.mark.parametrize("target", ["orientation", "position"])
def test_renormalise_keeps_the_function_under_new_statistics(target):
    from fusiond.core.features import feature_size
    from fusiond.learn.train import renormalise

    torch.manual_seed(0)
    cfg = ModelConfig(target, m=4, n=3, k=1 if target == "orientation" else 2, hidden=8,
                      features="ag_up" if target == "orientation" else "enu")
    model = build_model(cfg)
    f = feature_size(cfg.features)
    rng = np.random.default_rng(1)
    model.set_stats(rng.normal(size=f), rng.uniform(0.5, 2, f), rng.normal(size=3), rng.uniform(0.5, 2, 3))
    x = torch.randn(16, cfg.window, f) * 3
    g = torch.randn(16, cfg.window, 3) if target == "position" else None
    with torch.no_grad():
        before = [model.increment(d) for d in model(x, g)]
        renormalise(model, rng.normal(size=f), rng.uniform(0.2, 5, f), rng.normal(size=3), rng.uniform(0.2, 5, 3))
        after = [model.increment(d) for d in model(x, g)]
    assert not torch.allclose(model.feat_std, torch.ones(f))
    for a, b in zip(after, before):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-5)


def test_fine_tuning_keeps_or_refits_the_init_normalisation():
    cfg = ModelConfig("orientation", m=4, n=2, hidden=8, features="ag")
    splits = toy_splits("orientation", cfg.m, cfg.n, samples=800)
    tcfg = TrainConfig(epochs=1, batch=64, threads=1, seed=5)
    model, hist, stats, _ = fit(splits, cfg, tcfg, progress=False, log=lambda *_: None)
    init = SimpleNamespace(name="init", model=cfg, state_dict=model.state_dict(),
                           stats={k: np.asarray(v) * 2.0 for k, v in stats.items()})  # another normalisation
    init.state_dict["feat_std"] = torch.as_tensor(init.stats["feat_std"], dtype=torch.float32)
    kept = fit(splits, cfg, tcfg, progress=False, log=lambda *_: None, init=init)[2]
    refit = fit(splits, cfg, TrainConfig(epochs=1, batch=64, threads=1, seed=5, init_stats="refit"),
                progress=False, log=lambda *_: None, init=init)[2]
    assert np.allclose(kept["feat_std"], init.stats["feat_std"])
    assert np.allclose(refit["feat_std"], stats["feat_std"])  # the training windows' own


def _toy_init(cfg, splits):
    """A trained checkpoint-like init of ``cfg`` (the toy's own fit)."""
    model, _, stats, _ = fit(splits, cfg, TrainConfig(epochs=1, batch=64, threads=1, seed=5), progress=False,
                             log=lambda *_: None)
    return SimpleNamespace(name="init", model=cfg, state_dict=model.state_dict(), stats=stats)


def test_l2sp_penalty_is_zero_at_the_starting_weights_and_grows_away_from_them():
    from fusiond.learn.train import l2sp_penalty

    torch.manual_seed(0)
    model = build_model(ModelConfig("orientation", m=4, n=2, hidden=8, features="ag"))
    anchor = {k: p.detach().clone() for k, p in model.named_parameters()}
    assert float(l2sp_penalty(model, anchor).detach()) == 0.0
    with torch.no_grad():
        next(model.parameters()).add_(0.5)
    n = next(model.parameters()).numel()
    assert float(l2sp_penalty(model, anchor).detach()) == pytest.approx(0.25 * n)


def test_l2sp_keeps_a_fine_tune_closer_to_its_starting_weights():
    from fusiond.learn.train import l2sp_penalty

    cfg = ModelConfig("orientation", m=4, n=2, hidden=8, features="ag")
    splits = toy_splits("orientation", cfg.m, cfg.n, samples=800)
    init = _toy_init(cfg, toy_splits("orientation", cfg.m, cfg.n, samples=800, seed=3))
    start = build_model(cfg)
    start.load_state_dict(init.state_dict)
    anchor = {k: p.detach().clone() for k, p in start.named_parameters()}
    dist = {}
    for alpha in (0.0, 1.0):
        tcfg = TrainConfig(epochs=2, batch=64, threads=1, seed=5, l2sp=alpha)
        model = fit(splits, cfg, tcfg, progress=False, log=lambda *_: None, init=init)[0]
        dist[alpha] = float(l2sp_penalty(model, anchor).detach())
    assert 0 < dist[1.0] < dist[0.0]


def test_weight_interpolation_ends_between_the_starting_and_the_trained_weights():
    cfg = ModelConfig("orientation", m=4, n=2, hidden=8, features="ag")
    splits = toy_splits("orientation", cfg.m, cfg.n, samples=800)
    init = _toy_init(cfg, toy_splits("orientation", cfg.m, cfg.n, samples=800, seed=3))
    kw = dict(epochs=2, batch=64, threads=1, seed=5)
    full = fit(splits, cfg, TrainConfig(**kw), progress=False, log=lambda *_: None, init=init)[0].state_dict()
    half = fit(splits, cfg, TrainConfig(**kw, wise=0.5), progress=False, log=lambda *_: None, init=init)[0].state_dict()
    for k, w0 in init.state_dict.items():
        assert torch.allclose(half[k], 0.5 * (w0 + full[k]), atol=1e-6), k  # buffers (stats) alike: unchanged


def test_weight_average_is_what_validation_sees_and_what_is_kept():
    cfg = ModelConfig("orientation", m=4, n=2, hidden=8, features="ag")
    splits = toy_splits("orientation", cfg.m, cfg.n, samples=800)
    tcfg = TrainConfig(epochs=3, batch=64, threads=1, seed=5, ema=0.9, patience=3)
    model, hist, _, prep = fit(splits, cfg, tcfg, progress=False, log=lambda *_: None)
    raw = fit(splits, cfg, dataclasses.replace(tcfg, ema=0.0), progress=False, log=lambda *_: None)[1]
    assert _val_loss(model, prep["val"]) == pytest.approx(min(h["val_loss"] for h in hist), rel=1e-5)
    assert [h["val_loss"] for h in hist] != [h["val_loss"] for h in raw]


def test_rehearsal_draws_the_given_share_of_old_windows_every_epoch():
    cfg = ModelConfig("orientation", m=4, n=2, hidden=8, features="ag")
    splits = toy_splits("orientation", cfg.m, cfg.n, samples=800)
    old = toy_splits("orientation", cfg.m, cfg.n, samples=1600, seed=3).train
    init = _toy_init(cfg, toy_splits("orientation", cfg.m, cfg.n, samples=800, seed=3))
    lines = []
    tcfg = TrainConfig(epochs=2, batch=64, threads=1, seed=5, rehearsal=0.5)
    a = fit(splits, cfg, tcfg, progress=False, log=lines.append, init=init, rehearsal=old)[1]
    b = fit(splits, cfg, tcfg, progress=False, log=lambda *_: None, init=init, rehearsal=old)[1]
    none = fit(splits, cfg, dataclasses.replace(tcfg, rehearsal=0.0), progress=False, log=lambda *_: None,
               init=init, rehearsal=old)[1]
    n_train = len(prepare(splits.train, cfg, np.random.default_rng(0)))
    assert any(f"rehearsal: {round(0.5 * n_train)} of " in line for line in lines), lines
    assert [h["val_loss"] for h in a] == [h["val_loss"] for h in b]  # seeded draws
    assert [h["val_loss"] for h in a] != [h["val_loss"] for h in none]
    capped = []
    fit(splits, cfg, dataclasses.replace(tcfg, epochs=1, rehearsal_max=7), progress=False, log=capped.append, init=init,
        rehearsal=old)
    assert any("rehearsal: 7 of " in line for line in capped), capped


def test_training_on_the_validation_windows_runs_every_epoch_and_keeps_the_last():
    cfg = ModelConfig("orientation", m=4, n=2, hidden=8, features="ag")
    splits = toy_splits("orientation", cfg.m, cfg.n, samples=800)
    tcfg = TrainConfig(epochs=3, batch=64, threads=1, seed=5, patience=1, train_on_val=True)
    model, hist, _, prep = fit(splits, cfg, tcfg, progress=False, log=lambda *_: None)
    assert len(hist) == 3 and hist[-1]["stop"] == "epochs"
    assert _val_loss(model, prep["val"]) == pytest.approx(hist[-1]["val_loss"], rel=1e-5)
    n_train = len(prepare(splits.train, cfg, np.random.default_rng(0)))
    assert len(prep["train"]) == n_train + len(prep["val"])
