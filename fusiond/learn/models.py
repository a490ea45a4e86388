"""CasLSTM, OCasLSTM and PCasLSTM (theta-increment learning), in torch.

Notation (paper, section III): an input of N = m + n - 1 IMU samples
``X = (x_0 .. x_{N-1})``; the shared LSTM cell sees the window
``X_j = (x_j .. x_{j+m-1})``, j = 0..n-1, and predicts the increment of the
target over one IMU step, the step that *ends* at the window's last sample
``j + m - 1``.  The n cells cover the steps ending at samples m-1 .. N-1, i.e.
the last n steps, and their sum is trained against the label increment over
those n steps:  ``dY_hat = sum_j dY_j``.

Normalisation lives inside the modules (buffers), so a module takes raw
features and returns physical increments, and the ONNX graphs exported from
it need no pre- or post-processing:

    x_n   = (x - feat_mean) / feat_std                 (features)
    d_j   = cell(x_n[j : j+m])                          (normalised step output)
    dy_j  = d_j * step_std + step_mean                 (physical step increment)
    step_mean = y_mean / n, step_std = y_std / n       (so that)
    (sum_j dy_j - y_mean) / y_std = mean_j d_j         (normalised n-step prediction)

and the loss is ``MSE(mean_j d_j, (y - y_mean) / y_std)``: MSE on normalised
targets.

Design point (a): PCasLSTM's auxiliary per-step input
---------------------------------------------------
Each PCasLSTM unit's input row at window sample j is the feature row ``x_j``
concatenated with ``aux_j``, *the increment estimate of the step before
sample j* (step j-1, mm over one IMU step: a velocity-like state).  Using the
previous step and not the step being predicted is what makes the last unit
runnable tick by tick in the daemon: at tick t it needs ``aux`` for samples
t-m+1 .. t, i.e. estimates of steps t-m .. t-1, all known before step t is
predicted (its own previous outputs).

* Unit 1: ``aux = G`` from the initialization Gamma (:func:`gamma_steps`):
  per-step increments assumed from the two n-step label increments before the
  window's last n steps (``y_prev``), uniform velocity, uniform acceleration
  or random.
* Unit i+1: a unit only estimates the last n steps (m-1 .. N-1), its successor
  needs N auxiliary values: ``aux_{i+1} = [G_0 .. G_{m-1}, e_i(m-1) ..
  e_i(N-2)]``, the first m entries from Gamma, the remaining n-1 from unit i's
  estimates of the steps before each sample.
* Run time: the daemon calls ``initialize`` once (whole PCasLSTM on the N
  samples up to now, :class:`PCasInit`), which returns the estimates of the
  last m steps (steps N-m .. N-1: the last unit's, completed from Gamma when
  n < m): exactly the auxiliary window the last unit needs for the next tick.
  Then per tick: ``dy = cell(features window, aux window)``; roll ``dy`` into
  the aux window and the new feature row into the feature window.  The cell is
  stateless; the caller carries two rolling windows (features [m, F], aux
  [m, 3]) and nothing else.
* The train/run mismatch this leaves: in training the last unit's aux comes
  from unit k-1 (from Gamma when k = 1), at run time from itself.  Measured
  with ``train.py``'s self-fed metric (last unit fed by its own outputs over
  n = 10 steps from a Gamma start) on the rigid-body toy of
  ``tests/learn/test_train.py``, uniform-velocity Gamma, MAE x/y/z mm:
  k = 1: cascade 0.25/0.21/0.13, self-fed 1.74/1.86/1.92 (worse than the
  constant-rate baseline 1.32/1.44/1.28: a unit trained on a lagging constant
  Gamma velocity double-counts acceleration when fed current velocities);
  k = 3: cascade 0.28/0.25/0.12, self-fed 0.44/0.38/0.16.  Later units are
  trained on aux that looks like the run-time aux, so **k >= 2 is required**
  for the tick-by-tick cell (default k = 3).  The tracker should also re-run
  ``initialize`` whenever a new position fix gives it fresh ``y_prev``
  (one init call per 10 ticks), which bounds the self-fed stretch to what
  this metric measures.

Design point (b), the features, is settled in :mod:`fusiond.core.features`
and measured in ``train.py``'s module docstring.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from fusiond.core.features import feature_size
from fusiond.learn.config import ModelConfig


class SharedCell(nn.Module):
    """The shared LSTM cell: an LSTM over m samples and a linear head on its last hidden state.

    Input ``[B, m, F]`` (normalised), output ``[B, 3]`` (normalised one-step increment).
    """

    def __init__(self, f_in: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.lstm = nn.LSTM(f_in, hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, _ = self.lstm(x)  # [B, m, H]
        return self.head(h[:, -1])  # d = W h_m + b


class CasLSTM(nn.Module):
    """n applications of one :class:`SharedCell` over the n sliding windows of N = m + n - 1 samples.

    ``forward(x [B, N, F]) -> d [B, n, 3]``: the normalised increment of each of
    the last n steps (sum them for the n-step increment).  The n windows run as
    one batch of B*n sequences (``unfold``), not a Python loop.
    """

    def __init__(self, f_in: int, m: int, n: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.m, self.n = m, n
        self.cell = SharedCell(f_in, hidden, layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, big_n, f = x.shape
        if big_n != self.m + self.n - 1:
            raise ValueError(f"CasLSTM expects N = m + n - 1 = {self.m + self.n - 1} samples, got {big_n}")
        w = x.unfold(1, self.m, 1)  # [B, n, F, m]: window j = x[:, j:j+m]
        w = w.permute(0, 1, 3, 2).reshape(b * self.n, self.m, f)
        return self.cell(w).reshape(b, self.n, 3)


class _Scaled(nn.Module):
    """Holds the normalisation buffers shared by OCasLSTM and PCasLSTM."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        f = feature_size(cfg.features)
        self.register_buffer("feat_mean", torch.zeros(f))
        self.register_buffer("feat_std", torch.ones(f))
        self.register_buffer("y_mean", torch.zeros(3))
        self.register_buffer("y_std", torch.ones(3))

    def set_stats(self, feat_mean, feat_std, y_mean, y_std) -> None:
        """Set normalisation: feature mean/std [F] (raw units), label mean/std [3] (n-step increment units)."""
        for name, v in (("feat_mean", feat_mean), ("feat_std", feat_std), ("y_mean", y_mean), ("y_std", y_std)):
            t = torch.as_tensor(np.asarray(v, dtype=np.float32))
            if name.endswith("std"):
                t = torch.clamp(t, min=1e-6)
            getattr(self, name).copy_(t)

    @property
    def step_mean(self) -> torch.Tensor:
        return self.y_mean / self.cfg.n  # mean of a one-step increment

    @property
    def step_std(self) -> torch.Tensor:
        return self.y_std / self.cfg.n  # scale of a one-step increment

    def norm_x(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.feat_mean) / self.feat_std  # x_n = (x - mu) / sigma

    def norm_y(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.y_mean) / self.y_std

    def step_to_phys(self, d: torch.Tensor) -> torch.Tensor:
        return d * self.step_std + self.step_mean  # dy_j = d_j sigma_s + mu_s

    def step_to_norm(self, dy: torch.Tensor) -> torch.Tensor:
        return (dy - self.step_mean) / self.step_std

    def increment(self, d: torch.Tensor) -> torch.Tensor:
        """Physical n-step increment from normalised step outputs ``d [B, n, 3]``."""
        return self.step_to_phys(d).sum(dim=1)  # dY_hat = sum_j dy_j


class _OneUnit(_Scaled):
    """One CasLSTM unit on the model's features, no initialization: ``forward(x [B, N, F]) -> [d]``.

    ``d`` is a one-element list of ``[B, n, 3]`` normalised step outputs (a uniform interface with PCasLSTM).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        self.unit = CasLSTM(feature_size(cfg.features), cfg.m, cfg.n, cfg.hidden, cfg.layers)

    def forward(self, x: torch.Tensor, gamma: torch.Tensor | None = None) -> list[torch.Tensor]:
        return [self.unit(self.norm_x(x))]

    def last_cell(self) -> SharedCell:
        return self.unit.cell


class OCasLSTM(_OneUnit):
    """Orientation: one CasLSTM unit on orientation features (the input is the derivative of the target)."""

    def __init__(self, cfg: ModelConfig) -> None:
        if cfg.target != "orientation":
            raise ValueError("OCasLSTM needs a ModelConfig with target='orientation'")
        super().__init__(cfg)


class PCasLSTM(_Scaled):
    """Position: k CasLSTM units with separate parameters, the first fed by Gamma.

    ``forward(x [B, N, F], gamma [B, N, 3]) -> [d_1 .. d_k]``, each ``[B, n, 3]``
    normalised step outputs of one unit (one loss per unit).  ``gamma`` is the
    physical auxiliary sequence of :func:`gamma_steps` (mm per step).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        if cfg.target != "position":
            raise ValueError("PCasLSTM needs a ModelConfig with target='position'")
        super().__init__(cfg)
        f = feature_size(cfg.features) + 3
        self.units = nn.ModuleList(CasLSTM(f, cfg.m, cfg.n, cfg.hidden, cfg.layers) for _ in range(cfg.k))

    def forward(self, x: torch.Tensor, gamma: torch.Tensor | None = None) -> list[torch.Tensor]:
        if gamma is None:
            raise ValueError("PCasLSTM needs the Gamma auxiliary sequence [B, N, 3]")
        m = self.cfg.m
        xn = self.norm_x(x)
        g = self.step_to_norm(gamma)  # [B, N, 3] normalised aux of unit 1
        aux = g
        outs = []
        for unit in self.units:
            d = unit(torch.cat([xn, aux], dim=-1))  # [B, n, 3], steps m-1 .. N-1
            outs.append(d)
            aux = torch.cat([g[:, :m], d[:, :-1]], dim=1)  # aux_{i+1}[j] = e_i(step j-1), j >= m
        return outs

    def last_cell(self) -> SharedCell:
        return self.units[-1].cell

    def init_aux(self, x: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
        """The last unit's auxiliary window for the tick after the window (physical, ``[B, m, 3]``).

        Estimates of steps N-m .. N-1: the last unit's (steps m-1 .. N-1), and
        for n < m the earlier ones from Gamma (step e's Gamma estimate is ``gamma[:, e+1]``).
        """
        m, n = self.cfg.m, self.cfg.n
        big_n = m + n - 1
        est = self.step_to_phys(self.forward(x, gamma)[-1])  # [B, n, 3]
        if n >= m:
            return est[:, n - m :]
        return torch.cat([gamma[:, big_n - m + 1 : m], est], dim=1)


class ResidualCasLSTM(_OneUnit):
    """A residual cell's cascade: one CasLSTM unit on the ``"residual"`` features, either target.

    It learns what the filter's strapdown increment misses (:mod:`fusiond.learn.residual`); no
    Gamma (a residual carries no velocity-like state of its own).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        if cfg.features != "residual":
            raise ValueError("ResidualCasLSTM needs a ModelConfig with features='residual'")
        super().__init__(cfg)


def build_model(cfg: ModelConfig) -> OCasLSTM | PCasLSTM | ResidualCasLSTM:
    """OCasLSTM or PCasLSTM for ``cfg.target`` (a :class:`ResidualCasLSTM` for the residual features)."""
    if cfg.features == "residual":
        return ResidualCasLSTM(cfg)
    return OCasLSTM(cfg) if cfg.target == "orientation" else PCasLSTM(cfg)


def unit_losses(outs: list[torch.Tensor], y_norm: torch.Tensor) -> torch.Tensor:
    """One MSE per unit between its normalised n-step prediction and the normalised label.

    ``mean_j d_j`` is the normalised n-step prediction (see module docstring).
    Returns ``[k]``.
    """
    return torch.stack([((d.mean(dim=1) - y_norm) ** 2).mean() for d in outs])


# ----------------------------------------------------------------------------
# export wrappers: raw features in, physical increments out


class CellGraph(nn.Module):
    """The single cell that runs per tick: OCasLSTM's shared cell, or PCasLSTM's last unit's.

    ``forward(x [B, m, F])`` (orientation) or ``forward(x [B, m, F], aux [B, m, 3])``
    (position) -> ``[B, 3]`` physical one-step increment.
    """

    def __init__(self, model: OCasLSTM | PCasLSTM) -> None:
        super().__init__()
        self.model = model
        self.cell = model.last_cell()
        self.position = isinstance(model, PCasLSTM)

    def forward(self, x: torch.Tensor, aux: torch.Tensor | None = None) -> torch.Tensor:
        xn = self.model.norm_x(x)
        if self.position:
            xn = torch.cat([xn, self.model.step_to_norm(aux)], dim=-1)
        return self.model.step_to_phys(self.cell(xn))


class PCasInit(nn.Module):
    """The whole PCasLSTM, for ``initialize``: ``(x [B, N, F], gamma [B, N, 3]) -> aux [B, m, 3]``."""

    def __init__(self, model: PCasLSTM) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
        return self.model.init_aux(x, gamma)
