"""``fusiond train orientation|position``: train OCasLSTM / PCasLSTM on recordings.

Pipeline: recordings -> :func:`fusiond.learn.data.build_dataset` (windows of
N = m + n - 1 IMU samples, labels, 8:1:1 time-ordered split) -> feature rows
(:mod:`fusiond.core.features`) -> Adam on the MSE of normalised targets, one
loss per unit for PCasLSTM, validation-based early stopping (best weights
restored) -> test-split metrics -> a self-describing checkpoint and its model
card (:mod:`fusiond.learn.checkpoint`).

Everything is seeded (torch, numpy, batch order, the random Gamma) and the
torch thread count is set for the 2-core project machine.

Metrics on the test split (all MAE per axis, in label units):

``mae_label``
    n-step increment predicted by the (last unit of the) cascade vs the label.
``mae_truth``
    the same against the truth channel's increment (NaN without truth).
``per_unit``
    PCasLSTM: each unit's MAE (the paper's Fig. 5).
``mae_label_selffed``
    PCasLSTM: the last unit run the way the daemon runs it, its auxiliary
    input fed by its own previous outputs (Gamma for the first m entries),
    one cell call per step; the gap to ``mae_label`` measures the train/run
    mismatch of design point (a) in ``models.py``.
``baseline_mae_label``
    constant-rate extrapolation: the increment of the previous n steps.

Design point (b), measured: feature layouts (``fusiond.core.features``)
-----------------------------------------------------------------------
Test MAE per axis, m = 10, n = 10, hidden 32.  Toy = the rigid-body toy of
``tests/learn/test_train.py`` (12,000 samples, 12 epochs, k = 1); sim = a
160 s simulated session (``fusiond simulate --seed 0``, first 30,000 IMU
samples, 8 epochs, stride 2; orientation k = 1, position k = 2).

============  ========  ===========================  ==========================
target        layout    toy vs labels                sim vs labels / vs truth
============  ========  ===========================  ==========================
orientation   ag        0.074 0.071 0.064 deg        0.110 0.078 0.073 / 0.158 0.149 0.132
orientation   ag_up     0.036 0.038 0.034 deg        0.121 0.071 0.077 / 0.169 0.142 0.133
position      ag        1.00 1.33 0.24 mm            0.320 0.410 0.681 / 0.323 0.328 0.436
position      enu       0.25 0.21 0.13 mm            0.315 0.409 0.694 / 0.284 0.307 0.426
position      enu_ag    0.40 0.28 0.18 mm            (not run)
============  ========  ===========================  ==========================

Constant-rate baselines: toy orientation 0.60 0.79 0.66 deg, position 1.32
1.44 1.28 mm; sim orientation 0.367 0.302 0.295 deg, position 0.407 0.589
0.889 mm.  Chosen defaults: ``ag_up`` for orientation (half the toy error;
on the sim a tie, better pitch, worse yaw) and ``enu`` for position (4x
better on the toy, where the body rotates fast; on the sim better against
truth on every axis).  On the simulator the position labels (stereo, 20 Hz,
spline-interpolated) are noisy at the scale of a 10-step increment, which
caps what any model scores against them.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fusiond.core.cells import gamma_steps
from fusiond.core.features import feature_rows
from fusiond.learn.augment import feature_signs, mirror_features, mirror_labels
from fusiond.learn.checkpoint import Checkpoint, git_revision, save_checkpoint
from fusiond.learn.config import GAMMA_ALIASES, ModelConfig, TrainConfig, default_model_config
from fusiond.learn.models import PCasLSTM, build_model, unit_losses


@dataclass
class Prepared:
    """One split as tensors: features ``x [W, N, F]``, Gamma ``gamma [W, N, 3]`` (position), labels."""

    x: torch.Tensor
    gamma: torch.Tensor | None
    y: torch.Tensor  # [W, 3] physical label increment
    y_truth: torch.Tensor  # [W, 3], NaN without truth
    y_prev: np.ndarray  # [W, 2, 3]

    def __len__(self) -> int:
        return self.x.shape[0]


def prepare(windows, cfg: ModelConfig, rng: np.random.Generator, stride: int = 1) -> Prepared:
    """Feature rows and Gamma for a ``Windows`` object (every ``stride``-th window)."""
    sl = slice(None, None, stride)
    imu = np.asarray(windows.imu)[sl]
    if imu.shape[1] != cfg.window:
        raise ValueError(f"windows have {imu.shape[1]} samples, the model needs N = m + n - 1 = {cfg.window}")
    x = feature_rows(cfg.features, imu, np.asarray(windows.q)[sl])
    y_prev = np.asarray(windows.y_prev, dtype=np.float32)[sl]
    gamma = None
    if cfg.target == "position":
        gamma = torch.from_numpy(gamma_steps(cfg.gamma, y_prev, cfg.n, cfg.window, rng))
    y_truth = getattr(windows, "y_truth", None)
    y = np.asarray(windows.y, dtype=np.float32)[sl]
    y_truth = np.full_like(y, np.nan) if y_truth is None else np.asarray(y_truth, dtype=np.float32)[sl]
    return Prepared(torch.from_numpy(x), gamma, torch.from_numpy(y), torch.from_numpy(y_truth), y_prev)


def _batches(n_items: int, batch: int, gen: torch.Generator | None):
    idx = torch.randperm(n_items, generator=gen) if gen is not None else torch.arange(n_items)
    for i in range(0, n_items, batch):
        yield idx[i : i + batch]


def _weights(k: int, how: str) -> torch.Tensor:
    if how == "linear":
        w = torch.arange(1, k + 1, dtype=torch.float32)  # w_i = i / sum(1..k)
        return w / w.sum() * k
    return torch.ones(k)


@torch.no_grad()
def predict_units(model, data: Prepared, batch: int = 2048) -> list[np.ndarray]:
    """Physical n-step increments of every unit, ``[k]`` arrays of ``[W, 3]``."""
    model.eval()
    outs: list[list[np.ndarray]] = []
    for idx in _batches(len(data), batch, None):
        g = None if data.gamma is None else data.gamma[idx]
        res = [model.increment(d).numpy() for d in model(data.x[idx], g)]
        outs.append(res)
    return [np.concatenate([o[u] for o in outs]) for u in range(len(outs[0]))] if outs else []


@torch.no_grad()
def predict_selffed(model: PCasLSTM, data: Prepared, batch: int = 2048) -> np.ndarray:
    """n-step increments from the last unit run as in the daemon: aux fed by its own outputs.

    aux_j = Gamma_j for j < m; then for each of the n windows: dy = cell(x_j.., aux_j..),
    and dy becomes the aux entry of the next sample.
    """
    model.eval()
    m, n = model.cfg.m, model.cfg.n
    cell = model.last_cell()
    res = []
    for idx in _batches(len(data), batch, None):
        xn = model.norm_x(data.x[idx])
        aux = model.step_to_norm(data.gamma[idx]).clone()  # [B, N, 3]
        total = torch.zeros(len(idx), 3)
        for j in range(n):
            d = cell(torch.cat([xn[:, j : j + m], aux[:, j : j + m]], dim=-1))  # step m-1+j
            if j + m < aux.shape[1]:
                aux[:, j + m] = d  # the aux at sample j+m is the estimate of step j+m-1
            total += model.step_to_phys(d)
        res.append(total.numpy())
    return np.concatenate(res)


def _mae(pred: np.ndarray, ref: np.ndarray) -> list[float]:
    err = np.abs(pred - ref)
    with np.errstate(all="ignore"):
        out = np.nanmean(err, axis=0) if np.isfinite(err).any() else np.full(3, np.nan)
    return [float(v) for v in out]


def evaluate(model, data: Prepared) -> dict:
    """Test metrics (see the module docstring)."""
    units = predict_units(model, data)
    y, yt = data.y.numpy(), data.y_truth.numpy()
    last = units[-1]
    n = model.cfg.n
    m = {
        "windows": int(len(data)),
        "mae_label": _mae(last, y),
        "mae_truth": _mae(last, yt),
        "mae_label_step": [v / n for v in _mae(last, y)],
        "baseline": "previous n-step increment",
        "baseline_mae_label": _mae(data.y_prev[:, 1], y),
    }
    if isinstance(model, PCasLSTM):
        m["per_unit"] = [{"mae_label": _mae(u, y), "mae_truth": _mae(u, yt)} for u in units]
        m["mae_label_selffed"] = _mae(predict_selffed(model, data), y)
    return m


@torch.no_grad()
def _val_loss(model, data: Prepared, batch: int = 4096) -> float:
    model.eval()
    tot, cnt = 0.0, 0
    for idx in _batches(len(data), batch, None):
        g = None if data.gamma is None else data.gamma[idx]
        outs = model(data.x[idx], g)
        tot += float(unit_losses(outs[-1:], model.norm_y(data.y[idx]))[0]) * len(idx)
        cnt += len(idx)
    return tot / max(cnt, 1)


@torch.no_grad()
def renormalise(model, feat_mean, feat_std, y_mean, y_std) -> None:
    """Give ``model`` new normalisation statistics and rescale its weights so it computes the same function.

    Every input of a unit's first LSTM layer is an affine function of its old normalised value (features:
    ``x_old = (s'/s) x_new + (mu' - mu)/s``; PCasLSTM's auxiliary step increments alike with the step
    statistics ``y / n``), so the input weights are scaled per column and the offset moved into the bias;
    the head's normalised step output is mapped likewise (``d_new = (d_old s_s + mu_s - mu_s')/s_s'``).  The
    physical increments are unchanged up to float rounding (``tests/learn/test_train.py``).
    """
    old = {k: getattr(model, k).clone() for k in ("feat_mean", "feat_std", "y_mean", "y_std")}
    model.set_stats(feat_mean, feat_std, y_mean, y_std)
    new = {k: getattr(model, k).clone() for k in old}
    n = model.cfg.n
    scale = [new["feat_std"] / old["feat_std"]]
    shift = [(new["feat_mean"] - old["feat_mean"]) / old["feat_std"]]
    ss_o, ss_n, sm_o, sm_n = old["y_std"] / n, new["y_std"] / n, old["y_mean"] / n, new["y_mean"] / n
    units = list(model.units) if isinstance(model, PCasLSTM) else [model.unit]
    if isinstance(model, PCasLSTM):  # the aux inputs are normalised step increments
        scale.append(ss_n / ss_o)
        shift.append((sm_n - sm_o) / ss_o)
    scale, shift = torch.cat(scale), torch.cat(shift)
    for unit in units:
        lstm, head = unit.cell.lstm, unit.cell.head
        lstm.bias_ih_l0.add_(lstm.weight_ih_l0 @ shift)
        lstm.weight_ih_l0.mul_(scale[None, :])
        head.bias.copy_((head.bias * ss_o + sm_o - sm_n) / ss_n)
        head.weight.mul_((ss_o / ss_n)[:, None])


def l2sp_penalty(model, anchor: dict) -> torch.Tensor:
    """The L2-SP term ``sum((w - w0)^2)`` over ``model``'s parameters, ``anchor`` the starting ones (by name)."""
    return sum(((p - anchor[k]) ** 2).sum() for k, p in model.named_parameters())


@torch.no_grad()
def interpolate_weights(model, anchor: dict, wise: float) -> None:
    """``w <- w0 + wise * (w - w0)`` for every parameter (``anchor``: ``w0`` by name); buffers are kept."""
    for k, p in model.named_parameters():
        p.copy_(anchor[k] + wise * (p - anchor[k]))


def fit(splits, mcfg: ModelConfig, tcfg: TrainConfig, progress=True, log=print, init: Checkpoint | None = None,
        rehearsal=None):
    """Train a model on ``splits`` (``.train``, ``.val``, ``.test`` Windows).

    ``progress``: True for a per-model tqdm bar, False for none, or a tqdm bar to advance by one per
    epoch (``fusiond train all``'s bar over both models; the epochs an early stop skips are added at
    the end).  ``init``: a checkpoint of the same shape to start from (fine-tuning): its weights and
    its normalisation (the weights were fitted to it) replace the fresh ones; with ``tcfg.init_stats ==
    "refit"`` the fresh normalisation is kept and the init weights are rescaled to it (:func:`renormalise`).
    ``rehearsal``: windows of the data the init was trained on (a ``Windows`` object); with ``tcfg.rehearsal``
    > 0 each epoch trains on the training windows plus ``tcfg.rehearsal`` x as many of these, drawn afresh
    (seeded).  ``tcfg.augment``, ``tcfg.l2sp``, ``tcfg.ema`` and ``tcfg.wise``: see :class:`~fusiond.learn.config.TrainConfig`.

    Returns
    -------
    model : OCasLSTM or PCasLSTM
        With the best validation weights, in eval mode.
    history : list of dict
        ``epoch``, ``train_loss`` (weighted sum over units), ``val_loss``
        (last unit, normalised MSE), ``lr`` (that epoch's learning rate), ``seconds`` (s).  The
        last entry also has ``stop``: why training ended, ``"epochs"`` (all ``tcfg.epochs`` run),
        ``"early_stop"`` (``tcfg.patience`` epochs without a validation gain) or ``"time_cap"``
        (``tcfg.max_minutes`` passed: the only outcome that depends on wall-clock time).
    stats : dict
        Normalisation ``feat_mean``, ``feat_std``, ``y_mean``, ``y_std``.
    prepared : dict
        ``train``/``val``/``test`` :class:`Prepared`.
    """
    torch.manual_seed(tcfg.seed)
    torch.set_num_threads(tcfg.threads)
    rng = np.random.default_rng(tcfg.seed)
    tr = prepare(splits.train, mcfg, rng, tcfg.stride)
    va = prepare(splits.val, mcfg, np.random.default_rng(tcfg.seed + 1))
    te = prepare(splits.test, mcfg, np.random.default_rng(tcfg.seed + 2))
    if len(tr) == 0 or len(va) == 0:
        raise ValueError(f"need training and validation windows, got {len(tr)} and {len(va)}")
    if tcfg.train_on_val:  # the validation windows (strided like the training ones) join training
        vs = prepare(splits.val, mcfg, np.random.default_rng(tcfg.seed + 1), tcfg.stride)
        tr = Prepared(torch.cat([tr.x, vs.x]), None if tr.gamma is None else torch.cat([tr.gamma, vs.gamma]),
                      torch.cat([tr.y, vs.y]), torch.cat([tr.y_truth, vs.y_truth]),
                      np.concatenate([tr.y_prev, vs.y_prev]))
    flat = tr.x.reshape(-1, tr.x.shape[-1]).numpy().astype(np.float64)
    stats = {
        "feat_mean": flat.mean(axis=0),
        "feat_std": flat.std(axis=0) + 1e-6,
        "y_mean": tr.y.numpy().astype(np.float64).mean(axis=0),
        "y_std": tr.y.numpy().astype(np.float64).std(axis=0) + 1e-9,
    }
    model = build_model(mcfg)
    model.set_stats(stats["feat_mean"], stats["feat_std"], stats["y_mean"], stats["y_std"])
    if init is not None:
        if init.model.to_dict() != mcfg.to_dict():
            raise ValueError(f"cannot fine-tune from {init.name}: its shape {init.model.to_dict()} is not "
                             f"{mcfg.to_dict()}")
        model.load_state_dict(init.state_dict)
        if tcfg.init_stats == "refit":  # the training windows' normalisation, the same function to start from
            renormalise(model, stats["feat_mean"], stats["feat_std"], stats["y_mean"], stats["y_std"])
        else:  # the init's normalisation, which its weights were fitted to
            stats = {k: np.asarray(init.stats[k], dtype=np.float64)
                     for k in ("feat_mean", "feat_std", "y_mean", "y_std")}
    anchor = None  # the starting weights (L2-SP, weight-space interpolation)
    if init is not None and (tcfg.l2sp > 0 or tcfg.wise < 1):
        anchor = {k: p.detach().clone() for k, p in model.named_parameters()}
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
    weights = _weights(mcfg.k, tcfg.loss_weighting)
    gen = torch.Generator().manual_seed(tcfg.seed)
    y_norm = model.norm_y(tr.y)
    reh = None  # the rehearsal pool: prepared once, a fresh draw of it joins every epoch
    if rehearsal is not None and tcfg.rehearsal > 0 and len(rehearsal.y):
        reh = prepare(rehearsal, mcfg, np.random.default_rng(tcfg.seed + 3))
        reh_y = model.norm_y(reh.y)
        n_reh = min(len(reh), int(round(tcfg.rehearsal * len(tr))), tcfg.rehearsal_max or len(reh))
        reh_gen = torch.Generator().manual_seed(tcfg.seed + 3)
        log(f"rehearsal: {n_reh} of {len(reh)} windows of the init's data join the {len(tr)} training windows "
            f"each epoch")
    aug = None  # symmetry augmentation of the training windows (not the rehearsal ones)
    if tcfg.augment != "none":
        if mcfg.target != "orientation":
            raise ValueError(f"augment {tcfg.augment!r}: orientation cells only (the position labels' tip offset "
                             f"is not mirror-symmetric)")
        feature_signs(mcfg.features)  # the layout has a mirror
        aug, aug_gen = tcfg.augment, torch.Generator().manual_seed(tcfg.seed + 4)
        log(f"augment: {aug}, half of the {len(tr)} training windows mirrored afresh each epoch")
    ema = None
    if tcfg.ema > 0:
        ema = {k: v.detach().clone() for k, v in model.state_dict().items()}
    best = (math.inf, None, 0)
    history = []
    t_start = time.monotonic()
    bar, own_bar = None, False
    if progress is not None and hasattr(progress, "update"):
        bar = progress
    elif progress:
        own_bar = True
        from tqdm import tqdm

        bar = tqdm(total=tcfg.epochs, desc=f"{mcfg.target} n={mcfg.n}", unit="epoch", leave=True)
    stop = "epochs"
    for epoch in range(1, tcfg.epochs + 1):
        t0 = time.monotonic()
        for group in opt.param_groups:
            group["lr"] = tcfg.lr_at(epoch)  # a function of the epoch number only (reproducible)
        model.train()
        if mcfg.target == "position" and mcfg.gamma == "random":
            tr.gamma = torch.from_numpy(gamma_steps("random", tr.y_prev, mcfg.n, mcfg.window, rng))  # fresh draw
        ex, eg, ey = tr.x, tr.gamma, y_norm
        if aug is not None:  # this epoch's draw: half of the training windows mirrored (physical units, then normalised)
            flip = torch.rand(len(tr), generator=aug_gen) < 0.5
            ex = torch.where(flip[:, None, None], mirror_features(mcfg.features, tr.x), tr.x)
            ey = model.norm_y(torch.where(flip[:, None], mirror_labels(tr.y), tr.y))
        if reh is not None:  # this epoch's draw of the rehearsal pool, after the training windows
            pick = torch.randperm(len(reh), generator=reh_gen)[:n_reh]
            ex = torch.cat([ex, reh.x[pick]])
            eg = None if tr.gamma is None else torch.cat([tr.gamma, reh.gamma[pick]])
            ey = torch.cat([ey, reh_y[pick]])
        tot, cnt = 0.0, 0
        for idx in _batches(len(ex), tcfg.batch, gen):
            g = None if eg is None else eg[idx]
            losses = unit_losses(model(ex[idx], g), ey[idx])
            loss = (losses * weights).sum()  # one loss per unit, summed (or weighted)
            if anchor is not None and tcfg.l2sp > 0:  # L2-SP: pulled towards the starting weights
                loss = loss + tcfg.l2sp * l2sp_penalty(model, anchor)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if ema is not None:
                with torch.no_grad():
                    for k, v in model.state_dict().items():
                        if v.dtype.is_floating_point:
                            ema[k].mul_(tcfg.ema).add_(v.detach(), alpha=1.0 - tcfg.ema)
                        else:
                            ema[k].copy_(v)
            tot += float(loss.detach()) * len(idx)
            cnt += len(idx)
        if ema is not None:  # validate (and keep) the average
            raw = {k: v.detach().clone() for k, v in model.state_dict().items()}
            model.load_state_dict(ema)
        val = _val_loss(model, va)
        h = {"epoch": epoch, "train_loss": tot / cnt, "val_loss": val, "lr": tcfg.lr_at(epoch),
             "seconds": time.monotonic() - t0}
        history.append(h)
        if val < best[0] or tcfg.train_on_val:  # train_on_val: the last epoch's weights
            best = (val, {k: v.detach().clone() for k, v in model.state_dict().items()}, epoch)
        if ema is not None:
            model.load_state_dict(raw)
        if bar is not None:
            bar.set_postfix(train=f"{h['train_loss']:.4f}", val=f"{val:.4f}", best=f"{best[0]:.4f}@{best[2]}")
            bar.update(1)
        if epoch - best[2] >= tcfg.patience:
            log(f"early stop at epoch {epoch}: no validation gain for {tcfg.patience} epochs")
            stop = "early_stop"
            break
        if epoch < tcfg.epochs and time.monotonic() - t_start > tcfg.max_minutes * 60:
            log(f"WARNING: wall-clock safety cap of {tcfg.max_minutes:g} min hit at epoch {epoch} of {tcfg.epochs}: "
                f"the epochs reached depend on the machine's load, this run is not reproducible")
            stop = "time_cap"
            break
    if own_bar:
        bar.close()
    elif bar is not None and epoch < tcfg.epochs:
        bar.update(tcfg.epochs - epoch)  # the epochs an early stop skipped: the shared bar's total stays right
    history[-1]["stop"] = stop
    model.load_state_dict(best[1])
    if anchor is not None and tcfg.wise < 1:  # weight-space interpolation towards the starting weights
        interpolate_weights(model, anchor, tcfg.wise)
    model.eval()
    return model, history, stats, {"train": tr, "val": va, "test": te}


def train(splits, mcfg: ModelConfig, tcfg: TrainConfig, out: str | Path, window: dict | None = None,
          sources: list | None = None, progress=True, log=print, init: Checkpoint | None = None,
          rehearsal=None) -> Checkpoint:
    """:func:`fit`, :func:`evaluate` on the test split, and save the checkpoint + model card at ``out``."""
    t0 = time.monotonic()
    model, history, stats, prep = fit(splits, mcfg, tcfg, progress=progress, log=log, init=init, rehearsal=rehearsal)
    metrics = evaluate(model, prep["test"]) if len(prep["test"]) else {"windows": 0}
    metrics["train_seconds"] = time.monotonic() - t0
    if init is not None:
        metrics["fine_tuned_from"] = {"name": init.name, "git_rev": init.git_rev, "created": init.created}
    out = Path(out)
    ckpt = Checkpoint(
        name=out.stem, model=mcfg, train=tcfg, state_dict=model.state_dict(), window=window or {},
        stats=stats, sources=list(sources or []), metrics=metrics, history=history, git_rev=git_revision(),
    )
    save_checkpoint(out, ckpt)
    return ckpt


# ----------------------------------------------------------------------------
# command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``fusiond train``; the defaults shown are read from the config dataclasses that hold them."""
    from fusiond.learn.windows import WindowConfig

    t = TrainConfig()
    o, p = default_model_config("orientation", 2), default_model_config("position", 10)

    def per_target(key: str) -> str:
        return f"default {getattr(o, key)} orientation, {getattr(p, key)} position"

    from fusiond.learn import recipes
    from fusiond.learn.windows import POS_LABELS

    parser.add_argument("target", choices=["orientation", "position", "all"],
                        help="one cell, or `all`: both cells with the shipped recipe, exported, scored beside the "
                        "shipped models (--out is then a model directory)")
    parser.add_argument("--data", nargs="+", required=True, metavar="REC.mcap", help="recordings with truth or not")
    parser.add_argument("--dmp-lag", default=recipes.DMP_LAG, choices=["none", "estimate"],
                        help="orientation labels: DMP stamps as recorded (none, as the paper) or moved back by "
                        "each stylus's estimated lag (WindowConfig.dmp_lag; default %(default)s, the shipped recipe)")
    parser.add_argument("--pos-spline", default=recipes.POS_SPLINE, choices=POS_LABELS,
                        help="position labels from the stereo fixes (WindowConfig.pos_spline; default %(default)s, "
                        "the shipped recipe)")
    parser.add_argument("--from", dest="init_from", default=None, metavar="DIR",
                        help="fine-tune from the checkpoints (NAME.pt) in DIR, e.g. the shipped models/")
    parser.add_argument("--shipped", default=None, metavar="DIR",
                        help="train all: the models to compare with (default: the shipped models/)")
    parser.add_argument("--ratio", "-n", type=int, default=None,
                        help=f"n: label step / IMU step ({per_target('n')})")
    parser.add_argument("--init", default="u", choices=sorted(GAMMA_ALIASES), help="PCasLSTM Gamma: u, ua, r")
    parser.add_argument("--out", required=True, help="checkpoint to write, models/NAME.pt (card NAME.md beside)")
    parser.add_argument("--epochs", type=int, default=None,
                        help=f"upper bound on epochs (default {t.epochs}; 3 with --quick)")
    parser.add_argument("--hidden", type=int, default=None, help=f"LSTM hidden size ({per_target('hidden')})")
    parser.add_argument("--m", type=int, default=None, help=f"IMU samples per cell window ({per_target('m')})")
    parser.add_argument("--k", type=int, default=None, help=f"PCasLSTM units (default {p.k})")
    parser.add_argument("--features", default=None,
                        help=f"feature layout, fusiond.core.features.LAYOUTS ({per_target('features')})")
    parser.add_argument("--seed", type=int, default=None, help=f"seed of torch, numpy and the batch order "
                        f"(default {t.seed}); train all: the training seed of both cells (recipes.SEED unless "
                        f"given; recorded in the sidecars)")
    parser.add_argument("--samples", type=int, default=WindowConfig.samples,
                        help="first IMU samples per recording (0 = all)")
    parser.add_argument("--batch", type=int, default=None, help=f"windows per batch (default {t.batch})")
    parser.add_argument("--lr", type=float, default=None, help=f"Adam learning rate (default {t.lr:g})")
    parser.add_argument("--stride", type=int, default=None,
                        help=f"use every s-th training window (default {t.stride})")
    parser.add_argument("--threads", type=int, default=None,
                        help=f"torch threads (default {t.threads}; see TrainConfig)")
    parser.add_argument("--quick", action="store_true", help="a small, fast run (smoke test): 6000 samples, 3 epochs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def main(args) -> int:
    from fusiond.learn.data import build_dataset
    from fusiond.learn.windows import WindowConfig

    if args.target == "all":
        from fusiond.learn.train_all import main_all

        return main_all(args)

    mcfg = default_model_config(args.target, args.ratio, GAMMA_ALIASES[args.init], m=args.m, k=args.k, hidden=args.hidden,
                                features=args.features)
    tkw = {}
    for key in ("seed", "threads", "epochs", "batch", "lr", "stride"):  # unset: TrainConfig's default
        if getattr(args, key) is not None:
            tkw[key] = getattr(args, key)
    samples = None if args.samples == 0 else args.samples
    if args.quick:
        samples = min(samples or 6000, 6000)
        tkw.setdefault("epochs", 3)
        tkw["patience"] = 3
    tcfg = TrainConfig(**tkw)
    wcfg = WindowConfig(target=args.target, m=mcfg.m, n=mcfg.n, samples=samples,
                        dmp_lag=None if args.dmp_lag == "none" else args.dmp_lag, pos_spline=args.pos_spline)
    init = None
    if args.init_from:
        from fusiond.learn.checkpoint import load_checkpoint

        init = load_checkpoint(Path(args.init_from) / f"{args.target}.pt")
    from fusiond.recording import EXIT_BAD_RECORDING
    from fusiond.recording_cli import open_recording, truncation_as_lines

    infos = [open_recording(p, "train") for p in args.data]  # the gate of every recording command
    if any(i is None for i in infos):
        return EXIT_BAD_RECORDING
    t0 = time.monotonic()
    with truncation_as_lines("train", {i.path for i in infos}):
        splits = build_dataset(list(args.data), wcfg)
    print(f"dataset: {len(splits.train.y)} train / {len(splits.val.y)} val / {len(splits.test.y)} test windows "
          f"(N={mcfg.window}) in {time.monotonic() - t0:.1f} s")
    window = dataclasses.asdict(wcfg)
    ckpt = train(splits, mcfg, tcfg, args.out, window=window, sources=getattr(splits, "sources", []),
                 progress=not args.no_progress, init=init)
    _print_metrics(ckpt)
    print(f"checkpoint: {args.out}  card: {Path(args.out).with_suffix('.md')}")
    return 0


def _print_metrics(ckpt: Checkpoint) -> None:
    m = ckpt.metrics
    unit = "deg" if ckpt.model.target == "orientation" else "mm"
    axes = "yaw/pitch/roll" if ckpt.model.target == "orientation" else "x/y/z"

    def f(v):
        return " ".join(f"{x:.4g}" for x in v)

    print(f"test MAE over n={ckpt.model.n} steps ({axes}, {unit}): labels {f(m['mae_label'])}; "
          f"truth {f(m['mae_truth'])}; baseline {f(m['baseline_mae_label'])}")
    for i, u in enumerate(m.get("per_unit", []), 1):
        print(f"  unit {i}: labels {f(u['mae_label'])}  truth {f(u['mae_truth'])}")
    if "mae_label_selffed" in m:
        print(f"  last unit self-fed (as run in the daemon): labels {f(m['mae_label_selffed'])}")
    print(f"trained in {m.get('train_seconds', 0):.0f} s")


__all__ = ["fit", "l2sp_penalty", "interpolate_weights", "renormalise", "train", "evaluate", "prepare", "predict_units", "predict_selffed", "add_arguments", "main"]
