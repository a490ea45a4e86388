"""The residual cells' training path: rows captured from the daemon core, residual labels, a short training,
and the exported ONNX cell matching the torch model."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fusiond.learn.config import ModelConfig, TrainConfig


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    path = tmp_path_factory.mktemp("residual") / "s2300.mcap"
    write_session(path, simulate(2300, 12.0))
    return path


def test_captured_rows_are_the_filters_own_strapdown_increments(recording):
    from fusiond.learn.residual import capture

    cap = capture(recording)[0]
    K = cap["t"].size
    assert K > 0.9 * 12.0 * 200 and cap["o"].shape == (K, 9) and cap["p"].shape == (K, 9)
    assert np.all(np.diff(cap["t"]) > 0)
    # the ENU acceleration is gravity-free (a hand, not a falling stylus) and the increments are one step's
    assert abs(np.median(cap["p"][:, 2])) < 0.3
    step_mm = np.linalg.norm(cap["p"][:, 6:], axis=1)
    assert 0.0 < np.median(step_mm) < 1.0  # mm per 5 ms: under 200 mm/s
    assert np.median(np.linalg.norm(cap["o"][:, 6:], axis=1)) < 1.0  # deg per 5 ms


def test_residual_labels_are_what_the_strapdown_misses_and_a_short_training_learns_them(recording, tmp_path):
    from fusiond.core.residual import ResidualCell
    from fusiond.learn.checkpoint import Checkpoint
    from fusiond.learn.export import export_checkpoint
    from fusiond.learn.residual import fit_residual, residual_windows

    data = residual_windows([recording], "position", 4, 2, 4800, progress=False, log=lambda *_: None)
    assert len(data.y["train"]) > 500 and data.x["train"].shape[1:] == (5, 9)
    # a small fraction of the increment: the filter's strapdown is most of the motion
    assert np.abs(data.y["train"]).mean() < 0.5 * np.abs(data.strapdown["train"]).mean()
    mcfg = ModelConfig(target="position", m=4, n=2, k=1, hidden=8, features="residual")
    model, history, stats, metrics = fit_residual(data, mcfg, TrainConfig(epochs=2, patience=2, batch=256),
                                                  progress=False, log=lambda *_: None)
    assert len(history) == 2 and np.isfinite(history[-1]["val_loss"])
    assert len(metrics["mae_model"]) == 3 and np.all(np.isfinite(metrics["mae_model"]))
    # exported, the ONNX cell gives the torch cell's one-step residual
    ckpt = Checkpoint(name="residual-position", model=mcfg, train=TrainConfig(), state_dict=model.state_dict(),
                      stats=stats, metrics=metrics)
    meta = export_checkpoint(ckpt, tmp_path / "residual-position.onnx")
    meta.update(kind="residual", target="position", training_families=["general"])
    (tmp_path / "residual-position.json").write_text(json.dumps(meta, default=float))
    cell = ResidualCell(tmp_path / "residual-position.json")
    x = data.x["test"][:32, -4:]
    from fusiond.learn.models import CellGraph

    with torch.no_grad():
        want = CellGraph(model)(torch.from_numpy(np.ascontiguousarray(x))).numpy()
    np.testing.assert_allclose(cell.predict(x), want, rtol=1e-4, atol=1e-6)
    assert cell.target == "position" and cell.training_families == ["general"]
