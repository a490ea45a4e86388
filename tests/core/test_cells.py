"""Runtime cells (ONNX Runtime) against the torch models, Gamma, features and model loading."""

import json
import subprocess
import sys

import numpy as np
import pytest

from fusiond.core.cells import (
    CellSet,
    ModelNotFoundError,
    OrientationCell,
    PositionModel,
    gamma_steps,
    imu_rate_mismatch,
    load_cells,
)
from fusiond.core.features import LAYOUTS, feature_row, feature_rows, feature_size


def test_importing_cells_does_not_import_torch():
    code = "import sys, fusiond.core.cells, fusiond.core.features; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ---------------------------------------------------------------- exported models


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch = pytest.importorskip("torch")
    from fusiond.learn.checkpoint import Checkpoint
    from fusiond.learn.config import ModelConfig, TrainConfig
    from fusiond.learn.export import export_checkpoint
    from fusiond.learn.models import build_model

    d = tmp_path_factory.mktemp("models")
    rng = np.random.default_rng(3)
    models = {}
    for name, cfg in {
        "orientation": ModelConfig("orientation", m=6, n=4, hidden=16, features="ag_up"),
        "position": ModelConfig("position", m=6, n=3, k=3, hidden=16, features="enu", gamma="uniform_acceleration"),
    }.items():
        torch.manual_seed(0)
        model = build_model(cfg).eval()
        f = model.feat_mean.numel()
        model.set_stats(rng.normal(size=f), 0.5 + rng.random(f), rng.normal(size=3), 1 + rng.random(3))
        ck = Checkpoint(name=name, model=cfg, train=TrainConfig(), state_dict=model.state_dict(),
                        metrics={"mae_label": [0.1, 0.2, 0.3]})
        export_checkpoint(ck, d / f"{name}.onnx")
        models[name] = model
    return d, models


@pytest.mark.parametrize("batch", [1, 4])
def test_orientation_cell_equals_torch(exported, batch):
    import torch

    from fusiond.learn.models import CellGraph

    d, models = exported
    cell = OrientationCell(d / "orientation.json")
    x = np.random.default_rng(batch).normal(size=(batch, cell.m, cell.n_features)).astype(np.float32)
    with torch.no_grad():
        ref = CellGraph(models["orientation"])(torch.from_numpy(x)).numpy()
    got = cell.predict(x)
    assert got.shape == (batch, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)


@pytest.mark.parametrize("batch", [1, 4])
def test_position_cell_and_init_graph_equal_torch(exported, batch):
    import torch

    from fusiond.learn.models import CellGraph, PCasInit

    d, models = exported
    pm = PositionModel(d / "position.json")
    rng = np.random.default_rng(10 + batch)
    x = rng.normal(size=(batch, pm.m, pm.n_features)).astype(np.float32)
    aux = rng.normal(size=(batch, pm.m, 3)).astype(np.float32)
    xw = rng.normal(size=(batch, pm.m + pm.n - 1, pm.n_features)).astype(np.float32)
    gs = gamma_steps(pm.gamma, rng.normal(size=(batch, 2, 3)), pm.n, pm.m + pm.n - 1)
    model = models["position"]
    with torch.no_grad():
        ref = CellGraph(model)(torch.from_numpy(x), torch.from_numpy(aux)).numpy()
        ref_init = PCasInit(model)(torch.from_numpy(xw), torch.from_numpy(gs)).numpy()
    np.testing.assert_allclose(pm.predict(x, aux), ref, atol=1e-5, rtol=0)
    got_init = pm.initialize(xw, gs)
    assert got_init.shape == (batch, pm.m, 3)
    np.testing.assert_allclose(got_init, ref_init, atol=1e-5, rtol=0)


def test_load_cells_reads_the_sidecars(exported):
    d, _ = exported
    cells = load_cells(d)
    assert isinstance(cells, CellSet)
    assert (cells.orientation.m, cells.position.m, cells.position.n, cells.position.k) == (6, 6, 3, 3)
    assert cells.position.gamma == "uniform_acceleration"
    assert len(cells.orientation.sha256) == 64 and cells.orientation.name == "orientation"
    assert cells.orientation.metrics["mae_label"] == [0.1, 0.2, 0.3]
    row = cells.position.features((0.0, 0.0, 9.80665), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    assert row.shape == (6,) and np.allclose(row, 0.0, atol=1e-5)


def test_cell_rejects_windows_of_the_wrong_shape(exported):
    d, _ = exported
    cell = OrientationCell(d / "orientation.json")
    with pytest.raises(ValueError, match=r"windows must have shape \[B, 6, 9\]"):
        cell.predict(np.zeros((1, 5, 9), np.float32))


def test_tampered_graph_fails_its_sha256_check(exported, tmp_path):
    d, _ = exported
    for p in d.iterdir():
        (tmp_path / p.name).write_bytes(p.read_bytes())
    with open(tmp_path / "orientation.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(ValueError, match="sha256"):
        OrientationCell(tmp_path / "orientation.json")


def test_missing_model_says_how_to_train_one(tmp_path):
    with pytest.raises(ModelNotFoundError, match="fusiond train orientation"):
        load_cells(tmp_path)


def test_single_sidecar_of_a_kind_is_found_by_kind(exported, tmp_path):
    d, _ = exported
    for p in d.iterdir():
        target = p.name.replace("position", "pos-ua")
        (tmp_path / target).write_bytes(p.read_bytes())
    meta = json.loads((tmp_path / "pos-ua.json").read_text())
    meta["files"] = {k: v.replace("position", "pos-ua") for k, v in meta["files"].items()}
    (tmp_path / "pos-ua.json").write_text(json.dumps(meta))
    cells = load_cells(tmp_path)
    assert cells.position.k == 3


# ---------------------------------------------------------------- Gamma


def test_uniform_velocity_gamma_repeats_the_last_interval_rate():
    y_prev = np.array([[[1.0, 2.0, 3.0], [4.0, -8.0, 2.0]]])
    g = gamma_steps("u", y_prev, n=4, N=13)
    assert g.shape == (1, 13, 3) and g.dtype == np.float32
    np.testing.assert_allclose(g[0], np.tile([1.0, -2.0, 0.5], (13, 1)))


def test_uniform_acceleration_gamma_reproduces_both_previous_intervals():
    m, n = 10, 4
    big_n = m + n - 1
    y_prev = np.random.default_rng(0).normal(size=(5, 2, 3))
    g = gamma_steps("uniform_acceleration", y_prev, n, big_n).astype(np.float64)
    # entry j holds step j-1; y1 covers steps m-1-n .. m-2, y0 the n steps before
    np.testing.assert_allclose(g[:, m - n : m].sum(axis=1), y_prev[:, 1], atol=1e-5)
    np.testing.assert_allclose(g[:, m - 2 * n : m - n].sum(axis=1), y_prev[:, 0], atol=1e-5)
    d = np.diff(g, axis=1)
    np.testing.assert_allclose(d, np.broadcast_to(d[:, :1], d.shape), atol=1e-5)  # linear in time


def test_random_gamma_is_seeded_and_centred_on_the_known_rate():
    y_prev = np.tile(np.array([[3.0, 0.0, 30.0], [4.0, -10.0, 40.0]]), (2000, 1, 1))
    a = gamma_steps("r", y_prev, 5, 14, np.random.default_rng(7))
    b = gamma_steps("r", y_prev, 5, 14, np.random.default_rng(7))
    c = gamma_steps("r", y_prev, 5, 14, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    steps = a.reshape(-1, 3)
    np.testing.assert_allclose(steps.mean(axis=0), [0.8, -2.0, 8.0], rtol=0.02)  # E[d] = y1 / n
    np.testing.assert_allclose(steps.std(axis=0), np.abs([0.8, -2.0, 8.0]) / np.sqrt(3), rtol=0.05)  # U(0, 2)


def test_unknown_gamma_kind_is_rejected():
    with pytest.raises(ValueError, match="unknown gamma kind"):
        gamma_steps("teleport", np.zeros((1, 2, 3)), 2, 5)


# ---------------------------------------------------------------- features


@pytest.mark.parametrize("layout", sorted(k for k in LAYOUTS if k != "residual"))
def test_scalar_feature_row_equals_vectorised_rows(layout):
    rng = np.random.default_rng(0)
    imu = rng.normal(size=(20, 6)) * [5, 5, 5, 1, 1, 1]
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    rows = feature_rows(layout, imu, q)
    assert rows.shape == (20, feature_size(layout))
    for i in range(20):
        np.testing.assert_allclose(feature_row(layout, imu[i, :3], imu[i, 3:], q[i]), rows[i], atol=1e-5)


def test_the_residual_layout_is_refused_from_raw_samples():
    # the residual cells' rows come from the filter's state (fusiond.core.residual.residual_row)
    with pytest.raises(ValueError, match="from its state"):
        feature_rows("residual", np.zeros((2, 6)), np.tile([1.0, 0, 0, 0], (2, 1)))
    with pytest.raises(ValueError, match="from its state"):
        feature_row("residual", (0.0, 0.0, 9.8), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    assert feature_size("residual") == 9


def test_enu_features_remove_gravity_whatever_the_tilt():
    from scipy.spatial.transform import Rotation

    r = Rotation.from_euler("ZYX", [40, 25, -60], degrees=True)
    a_body = r.inv().apply([0.0, 0.0, 9.80665])  # a body at rest measures +G up
    q = np.roll(r.as_quat(), 1)  # xyzw -> wxyz
    w_body = r.inv().apply([0.0, 0.0, 1.5])  # spinning about ENU up at 1.5 rad/s
    row = feature_row("enu", a_body, w_body, q)
    np.testing.assert_allclose(row, [0, 0, 0, 0, 0, 1.5], atol=1e-5)


def test_imu_rate_far_from_the_models_training_rate_is_flagged():
    assert imu_rate_mismatch(200.0, 1000.0) == pytest.approx(1000.0)  # a 1 kHz stream, 200 Hz models
    assert imu_rate_mismatch(200.0, 5000.0) is None
    assert imu_rate_mismatch(200.0, 5000.0 / 1.15) is None  # within 20 %
    assert imu_rate_mismatch(200.0, 5000.0 / 1.25) == pytest.approx(250.0)
    assert imu_rate_mismatch(None, 1000.0) is None and imu_rate_mismatch(200.0, None) is None


def test_a_model_directory_that_does_not_exist_is_named_as_missing(tmp_path):
    with pytest.raises(ModelNotFoundError, match=f"model directory {tmp_path / 'absent'} does not exist"):
        load_cells(tmp_path / "absent")


def test_a_model_path_that_is_a_file_is_named_as_not_a_directory(tmp_path):
    f = tmp_path / "orientation.onnx"
    f.write_bytes(b"")
    with pytest.raises(ModelNotFoundError, match="is a file, not a directory"):
        load_cells(f)
