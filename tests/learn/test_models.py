"""CasLSTM / OCasLSTM / PCasLSTM behaviour (torch side)."""

import numpy as np
import pytest
import torch

from fusiond.core.cells import gamma_steps
from fusiond.learn.config import ModelConfig, TrainConfig
from fusiond.learn.models import CasLSTM, PCasLSTM, build_model, unit_losses


def _seeded(cfg: ModelConfig):
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    f = model.feat_mean.numel()
    rng = np.random.default_rng(1)
    model.set_stats(rng.normal(size=f), 0.5 + rng.random(f), [1.0, -2.0, 0.5], [2.0, 3.0, 4.0])
    return model


def test_caslstm_sum_equals_individually_applied_cells():
    torch.manual_seed(0)
    m, n, f = 5, 4, 6
    unit = CasLSTM(f, m, n, hidden=8, layers=1).eval()
    x = torch.randn(3, m + n - 1, f)
    with torch.no_grad():
        d = unit(x)  # [3, n, 3]
        one_by_one = torch.stack([unit.cell(x[:, j : j + m]) for j in range(n)], dim=1)
    assert d.shape == (3, n, 3)
    torch.testing.assert_close(d, one_by_one, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(d.sum(dim=1), one_by_one.sum(dim=1), rtol=1e-5, atol=1e-6)


def test_caslstm_rejects_a_window_of_the_wrong_length():
    unit = CasLSTM(6, 5, 4, hidden=8, layers=1)
    with pytest.raises(ValueError, match="N = m \\+ n - 1 = 8"):
        unit(torch.randn(2, 9, 6))


def test_increment_is_physical_sum_and_loss_uses_normalised_mean():
    model = _seeded(ModelConfig("orientation", m=4, n=3, hidden=8, features="ag"))
    d = torch.randn(5, 3, 3)
    inc = model.increment(d)
    # (sum_j dy_j - y_mean) / y_std == mean_j d_j
    torch.testing.assert_close(model.norm_y(inc), d.mean(dim=1), rtol=1e-5, atol=1e-5)


def test_pcaslstm_has_one_loss_per_unit_and_every_unit_learns():
    cfg = ModelConfig("position", m=4, n=3, k=3, hidden=8, features="enu")
    model = _seeded(cfg).train()
    x = torch.randn(6, cfg.window, 6)
    g = torch.from_numpy(gamma_steps("u", np.random.default_rng(0).normal(size=(6, 2, 3)), cfg.n, cfg.window))
    outs = model(x, g)
    losses = unit_losses(outs, torch.randn(6, 3))
    assert losses.shape == (3,)
    assert torch.isfinite(losses).all()
    losses.sum().backward()
    for unit in model.units:
        assert unit.cell.head.weight.grad is not None and unit.cell.head.weight.grad.abs().sum() > 0


def test_later_unit_sees_the_previous_units_estimates():
    cfg = ModelConfig("position", m=4, n=3, k=2, hidden=8, features="enu")
    model = _seeded(cfg)
    x = torch.randn(2, cfg.window, 6)
    g = torch.zeros(2, cfg.window, 3)
    with torch.no_grad():
        before = [o.clone() for o in model(x, g)]
        model.units[0].cell.head.bias.add_(1.0)
        after = model(x, g)
    assert not torch.allclose(before[0], after[0])
    # unit 2's first window only sees Gamma (aux entries 0..m-1); its later windows see unit 1
    torch.testing.assert_close(before[1][:, 0], after[1][:, 0])
    assert not torch.allclose(before[1][:, 1:], after[1][:, 1:])


@pytest.mark.parametrize("m,n", [(4, 6), (6, 2), (5, 5)])
def test_init_aux_holds_the_last_m_step_estimates(m, n):
    cfg = ModelConfig("position", m=m, n=n, k=2, hidden=8, features="enu")
    model = _seeded(cfg)
    x = torch.randn(3, cfg.window, 6)
    g = torch.randn(3, cfg.window, 3)
    with torch.no_grad():
        aux = model.init_aux(x, g)
        est = model.step_to_phys(model(x, g)[-1])
    assert aux.shape == (3, m, 3)
    tail = min(m, n)
    torch.testing.assert_close(aux[:, m - tail :], est[:, n - tail :])
    if n < m:  # steps N-m .. m-2 come from Gamma, whose entry e+1 holds step e
        torch.testing.assert_close(aux[:, : m - n], g[:, cfg.window - m + 1 : m])


def test_bad_config_names_the_key():
    with pytest.raises(ValueError, match="features"):
        ModelConfig("orientation", features="nope")
    with pytest.raises(ValueError, match="k: OCasLSTM"):
        ModelConfig("orientation", k=3)
    with pytest.raises(ValueError, match="loss_weighting"):
        TrainConfig(loss_weighting="max")
    with pytest.raises(ValueError, match="gamma"):
        ModelConfig("position", gamma="teleport")


def test_pcaslstm_requires_gamma():
    model = build_model(ModelConfig("position", m=3, n=2, k=1, hidden=4, features="enu"))
    assert isinstance(model, PCasLSTM)
    with pytest.raises(ValueError, match="Gamma"):
        model(torch.randn(1, 4, 6))
