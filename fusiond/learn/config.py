"""Hyper-parameters of OCasLSTM / PCasLSTM and of their training, as frozen dataclasses.

Defaults are sized for the project's 2-core machine: the paper's whole protocol
(five OCasLSTM ratios and three PCasLSTM initialisations on 30,000 IMU samples)
has to train in under 20 minutes together (see ``fusiond/learn/train.py``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, fields

from fusiond.learn import recipes as _r
from fusiond.shared import GAMMA_ALIASES, GAMMA_KINDS  # noqa: F401  (imported from here by the learning code)
from fusiond.validate import require

TARGETS = ("orientation", "position")

_check = functools.partial(require, source="bad config")  # (ok, key, reason): "bad config: key: reason"


@dataclass(frozen=True)
class ModelConfig:
    """Shape of a cascade-LSTM model.

    Parameters
    ----------
    target : str
        ``"orientation"`` (OCasLSTM, increments [dyaw, dpitch, droll] deg) or
        ``"position"`` (PCasLSTM, increments [dx, dy, dz] mm, ENU).
    m : int
        IMU samples seen by one shared LSTM cell.
    n : int
        Ratio: cells per CasLSTM unit (label step / IMU step).
    k : int
        CasLSTM units of PCasLSTM (ignored, 1, for orientation).
    hidden : int
        LSTM hidden size.
    layers : int
        Stacked LSTM layers in a cell.
    features : str
        Feature layout of :mod:`fusiond.core.features`.
    gamma : str
        Initialisation of PCasLSTM, one of :data:`GAMMA_KINDS`.
    """

    target: str = "orientation"
    m: int = _r.M
    n: int = 2
    k: int = 1
    hidden: int = _r.HIDDEN
    layers: int = 1
    features: str = "ag"
    gamma: str = "uniform_velocity"

    def __post_init__(self) -> None:
        _check(self.target in TARGETS, "target", f"{self.target!r} not in {TARGETS}")
        _check(self.m >= 1, "m", f"must be >= 1, got {self.m}")
        _check(self.n >= 1, "n", f"must be >= 1, got {self.n}")
        _check(self.k >= 1, "k", f"must be >= 1, got {self.k}")
        _check(self.hidden >= 1, "hidden", f"must be >= 1, got {self.hidden}")
        _check(self.layers >= 1, "layers", f"must be >= 1, got {self.layers}")
        _check(self.gamma in GAMMA_KINDS, "gamma", f"{self.gamma!r} not in {GAMMA_KINDS}")
        from fusiond.core.features import LAYOUTS

        _check(self.features in LAYOUTS, "features", f"{self.features!r} not in {sorted(LAYOUTS)}")
        if self.target == "orientation":
            _check(self.k == 1, "k", "OCasLSTM has a single unit (k = 1)")

    @property
    def window(self) -> int:
        """N = m + n - 1, IMU samples in one CasLSTM input."""
        return self.m + self.n - 1

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings.

    Parameters
    ----------
    lr : float
        Adam learning rate.
    epochs : int
        Upper bound on epochs.
    batch : int
        Windows per batch.
    patience : int
        Epochs without a validation improvement before stopping (best weights restored).
    seed : int
        Seed of torch, numpy and the batch order.
    threads : int
        ``torch.set_num_threads``. 1 by default: on the shared 2-core project machine two
        threads measured 35-70x slower per batch than one (oversubscription).
    stride : int
        Use every ``stride``-th training window (consecutive windows overlap in
        all but one sample, so a stride of 2 costs little accuracy and halves the epoch).
    loss_weighting : str
        PCasLSTM: ``"sum"`` (every unit's loss counts the same) or ``"linear"``
        (unit i of k weighted i / sum(1..k), favouring the last unit, the one
        that runs in the daemon).
    max_minutes : float
        Wall-clock safety cap, min; training stops (best weights restored) after the epoch that
        passes it.  Set it well above the expected time: a run that hits it stopped at an epoch
        chosen by the machine's load, so it is not reproducible (:func:`fusiond.learn.train.fit`
        records ``"stop": "time_cap"`` in the last history entry).
    lr_schedule : str
        ``"constant"`` (Adam at ``lr`` throughout) or ``"cosine"`` (the learning rate of epoch e of
        E falls from ``lr`` to ``lr * lr_final`` as ``lr_final + (1 - lr_final) (1 + cos(pi (e - 1) /
        (E - 1))) / 2``, times ``lr``; a function of the epoch number only, so as reproducible as
        the constant rate).
    lr_final : float
        Cosine schedule: last epoch's learning rate as a fraction of ``lr`` (0 < lr_final <= 1).
    init_stats : str
        Fine-tuning only (an ``init`` checkpoint): ``"keep"`` the init checkpoint's normalisation (its
        weights were fitted to it), or ``"refit"`` it to the training windows as a fresh model does, the
        init weights rescaled so the model starts as the same function (:func:`fusiond.learn.train.renormalise`).
    l2sp : float
        Fine-tuning only: the L2-SP penalty, ``l2sp * sum((w - w0)^2)`` over every weight, added to the
        training loss (``w0``: the starting weights, after a refit of the normalisation); 0 (the default) for
        none.  The loss is the MSE of normalised targets, so ``l2sp`` is in those units per squared weight.
    ema : float
        The decay per Adam step of an exponential moving average of the weights (0, the default: none).  With
        it, validation, early stopping and the weights kept are the average's, not the raw weights'.
    wise : float
        Fine-tuning only: the weights kept are ``w0 + wise * (w - w0)``, an interpolation in weight space
        between the starting weights (0) and the trained ones (1, the default: the trained ones), applied
        after training (to the best validation epoch's weights).
    rehearsal : float
        Fine-tuning only, with rehearsal windows given to :func:`fusiond.learn.train.fit`: each epoch adds
        ``rehearsal`` x as many windows as the (strided) training windows, drawn afresh each epoch from
        them (the data the init was trained on); 0 (the default) for none.  Validation and the test split
        stay the recordings'.
    rehearsal_max : int
        At most this many rehearsal windows an epoch (0, the default: no cap): with long recordings the new data
        is plenty and the cap keeps the epoch's cost.
    train_on_val : bool
        The validation windows join the training windows (every epoch is then validated on windows it trained
        on, so nothing stops early: every epoch runs and the last one's weights are kept).  The test split stays
        held out.  False (the default): the validation split decides early stopping and the weights kept.
    augment : str
        Orientation only: ``"mirror"``: each epoch a fresh seeded draw replaces half of the recordings' training
        windows by their mirror images (the motion reflected across a vertical plane, the body frame with it:
        :mod:`fusiond.learn.augment`); the rehearsal and validation windows are never mirrored.  ``"none"`` (the
        default): no augmentation.
    """

    lr: float = _r.LR
    epochs: int = 30
    batch: int = _r.BATCH
    patience: int = _r.PATIENCE["orientation"]
    seed: int = _r.SEED
    threads: int = _r.THREADS
    stride: int = 1
    loss_weighting: str = "sum"
    max_minutes: float = 10.0
    lr_schedule: str = "constant"
    lr_final: float = _r.LR_FINAL
    init_stats: str = "keep"
    l2sp: float = 0.0
    ema: float = 0.0
    wise: float = 1.0
    rehearsal: float = 0.0
    rehearsal_max: int = 0
    train_on_val: bool = False
    augment: str = "none"

    def __post_init__(self) -> None:
        _check(self.lr > 0, "lr", f"must be > 0, got {self.lr}")
        _check(self.epochs >= 1, "epochs", f"must be >= 1, got {self.epochs}")
        _check(self.batch >= 1, "batch", f"must be >= 1, got {self.batch}")
        _check(self.patience >= 1, "patience", f"must be >= 1, got {self.patience}")
        _check(self.threads >= 1, "threads", f"must be >= 1, got {self.threads}")
        _check(self.stride >= 1, "stride", f"must be >= 1, got {self.stride}")
        _check(self.loss_weighting in ("sum", "linear"), "loss_weighting", "'sum' or 'linear'")
        _check(self.max_minutes > 0, "max_minutes", "must be > 0")
        _check(self.lr_schedule in ("constant", "cosine"), "lr_schedule", "'constant' or 'cosine'")
        _check(0 < self.lr_final <= 1, "lr_final", f"must be in (0, 1], got {self.lr_final}")
        _check(self.init_stats in ("keep", "refit"), "init_stats", "'keep' or 'refit'")
        _check(self.l2sp >= 0, "l2sp", f"must be >= 0, got {self.l2sp}")
        _check(0 <= self.ema < 1, "ema", f"must be in [0, 1), got {self.ema}")
        _check(0 <= self.wise <= 1, "wise", f"must be in [0, 1], got {self.wise}")
        _check(self.rehearsal >= 0, "rehearsal", f"must be >= 0, got {self.rehearsal}")
        _check(self.rehearsal_max >= 0, "rehearsal_max", f"must be >= 0, got {self.rehearsal_max}")
        _check(self.augment in ("none", "mirror"), "augment", f"'none' or 'mirror', got {self.augment!r}")

    def lr_at(self, epoch: int) -> float:
        """Learning rate of ``epoch`` (1-based) under ``lr_schedule``, same unit as ``lr``."""
        if self.lr_schedule == "constant" or self.epochs == 1:
            return self.lr
        frac = (epoch - 1) / (self.epochs - 1)  # 0 at the first epoch, 1 at the last
        return self.lr * (self.lr_final + (1.0 - self.lr_final) * 0.5 * (1.0 + math.cos(math.pi * frac)))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def default_model_config(target: str, n: int | None = None, gamma: str | None = None, **kw) -> ModelConfig:
    """The shipped recipe's shape for ``target`` (:data:`fusiond.learn.recipes.RECIPES`), overridden by the
    arguments that are not None (``n``: the recipe's ratio when None)."""
    _check(target in TARGETS, "target", f"{target!r} not in {TARGETS}")
    base = dict(_r.RECIPES[target]["model"], target=target)
    if n is not None:
        base["n"] = n
    if gamma is not None and target == "position":
        base["gamma"] = gamma
    base.update({k: v for k, v in kw.items() if v is not None})
    return ModelConfig(**base)
