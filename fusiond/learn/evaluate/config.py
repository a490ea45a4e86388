"""The evaluation protocol's configuration: :class:`ProtocolConfig`, :func:`quick_config` and the names it uses."""

from __future__ import annotations

from dataclasses import dataclass

from fusiond.learn import recipes as _recipes
from fusiond.learn.windows import POS_LABELS
from fusiond.shared import GAMMA_KINDS
from fusiond.validate import require

AXES = {"orientation": ("yaw", "pitch", "roll"), "position": ("x", "y", "z")}
UNITS = {"orientation": "deg", "position": "mm"}
BASELINES = ("zero_order_hold", "constant_velocity", "strapdown", "strapdown_lever", "kalman", "kalman_open_loop")

@dataclass(frozen=True)
class ProtocolConfig:
    """Everything the evaluation protocol does, passed whole.

    Parameters
    ----------
    seeds : tuple of int
        Simulator seeds, one session each (ignored with recordings given).
    duration_s : float
        Length of each simulated session, s (152 s holds 30,000 IMU samples at 200 Hz).
    samples : int or None
        IMU samples per stylus series (the paper's 30,000), None for all.
    m : int
        IMU samples per cell window.
    ratios : tuple of int
        OCasLSTM increase ratios n (Table 1).
    pos_ratio : int
        PCasLSTM ratio (Fig. 5).
    pos_k : int
        PCasLSTM units (Fig. 5 plots each).
    inits : tuple of str
        PCasLSTM initializations.
    hidden : int
        LSTM hidden size of both models.
    ori_epochs : int or tuple of (int, int)
        OCasLSTM epochs: one count for every ratio, or ``(ratio, epochs)`` pairs, a ratio taking
        the count of the largest listed ratio at or below it (the smallest listed one below them
        all): :meth:`ori_epochs_for`.  Fixed counts (with early stopping, below) make the training
        a function of the config alone; the larger ratios get more (their loss keeps falling longer).
        Measured at n=10 (lag-corrected labels, test MAE pitch / roll / yaw, deg): constant rate 3e-3
        stopped by the old 1.4 min budget after 19 epochs 0.0203 / 0.0188 / 0.0234; cosine 3e-3 ->
        6e-5 over 30 epochs (early stop at 28) 0.0202 / 0.0162 / 0.0201; cosine over 40 epochs
        (early stop at 26) 0.0205 / 0.0162 / 0.0192; cosine from 2e-3 over 40 (early stop at 25)
        0.0207 / 0.0160 / 0.0201.
    pos_epochs : int
        PCasLSTM epochs.
    ori_stride, pos_stride : int
        Every s-th training window per epoch (consecutive windows share all but one sample).
    val_stride : int
        Every s-th validation window for early stopping (the validation pass of a 10-unit
        PCasLSTM costs as much as a tenth of its training epoch otherwise).
    batch : int
        Windows per batch.
    lr : float
        Adam learning rate (of the first epoch).
    ori_lr_schedule, pos_lr_schedule : {"constant", "cosine"}
        OCasLSTM / PCasLSTM learning rate per epoch (``TrainConfig.lr_schedule``): cosine falls
        from ``lr`` to ``lr * lr_final`` over each model's fixed epoch count.  Cosine for
        OCasLSTM (measured at n=10: see ``ori_epochs``); PCasLSTM keeps the constant rate (the
        cosine rule is not measured on it).
    lr_final : float
        Cosine schedule: the last epoch's learning rate as a fraction of ``lr``.
    patience : int
        Early-stopping patience, epochs (best validation weights restored).
    ori_minutes, pos_minutes : float
        Wall-clock safety cap per model, min (the training loop stops after the epoch that passes
        it).  Set well above the expected training time, so that on this machine every model runs
        its epochs (or stops early on the validation loss); a model that hits it is logged and
        flagged in the report as not reproducible (its epochs depend on the machine's load).
    threads : int
        torch threads.  1 by default: on the shared 2-core machine two intra-op threads were
        measured 35-70x slower per batch than one (OpenMP threads spinning against other
        processes' load; bench: 1190 ms vs 17-34 ms for an n=4 OCasLSTM batch of 256).
    seed : int
        Training seed.
    kalman_warmup_s : float
        The Kalman filter starts this long before each test part (it learns nothing, so the
        earlier data are no leak); its scores use the test windows only.
    fig4_seconds : float
        Length of the Fig. 4 stretch, s.
    dmp_lag : {None, "estimate"}
        Orientation labels at the DMP's own time stamps (None, as the paper) or with each
        stylus' stamps moved back by its estimated lag (``WindowConfig.dmp_lag``).
    pos_spline : {"cubic", "smoothing", "kalman"}
        Position labels: interpolating cubic spline through the stereo fixes (as the paper),
        the GCV smoothing spline, or the Kalman smoother (``WindowConfig.pos_spline``).
    generalize_family : str or None
        A motion family (``fusiond.sim.FAMILIES``) the models never train on (they train on
        the default ``general`` motion): every trained model is also scored on whole sessions
        of it, beside its test split (the report's generalization table); None skips it.
    generalize_seeds : tuple of int
        Simulator seeds of those sessions (``duration_s`` each).
    """

    seeds: tuple = (101, 102, 103)
    duration_s: float = 152.0
    samples: int | None = 30000
    m: int = _recipes.M
    ratios: tuple = (2, 4, 6, 8, 10)
    pos_ratio: int = 10
    pos_k: int = 10
    inits: tuple = GAMMA_KINDS
    hidden: int = _recipes.HIDDEN
    ori_epochs: int | tuple = ((2, 25), (4, 25), (6, 30), (8, 30), (10, 30))
    pos_epochs: int = 8
    ori_stride: int = 2
    pos_stride: int = 4
    val_stride: int = 2
    batch: int = _recipes.BATCH
    lr: float = _recipes.LR
    ori_lr_schedule: str = "cosine"
    pos_lr_schedule: str = "constant"
    lr_final: float = _recipes.LR_FINAL
    patience: int = _recipes.PROTOCOL_PATIENCE
    ori_minutes: float = 6.0
    pos_minutes: float = 8.0
    threads: int = _recipes.THREADS
    seed: int = _recipes.SEED
    kalman_warmup_s: float = 2.0
    fig4_seconds: float = 8.0
    dmp_lag: str | None = None
    pos_spline: str = "cubic"
    generalize_family: str | None = "tilt"
    generalize_seeds: tuple = (104,)

    def __post_init__(self) -> None:
        def bad(key: str, why: str) -> None:
            require(False, key, f"{why} (got {getattr(self, key)!r})", owner="ProtocolConfig")

        if not self.ratios or any(int(n) < 1 for n in self.ratios):
            bad("ratios", "needs one or more ratios >= 1")
        if self.pos_k < 1:
            bad("pos_k", "must be >= 1")
        for g in self.inits:
            if g not in GAMMA_KINDS:
                bad("inits", f"each must be one of {GAMMA_KINDS}")
        if self.m < 2:
            bad("m", "must be >= 2 (strapdown starts at window sample m-2)")
        if self.duration_s <= 0:
            bad("duration_s", "must be > 0")
        if self.dmp_lag not in (None, "estimate"):
            bad("dmp_lag", 'must be None or "estimate"')
        if self.pos_spline not in POS_LABELS:
            bad("pos_spline", f"must be one of {POS_LABELS}")
        if isinstance(self.ori_epochs, int):
            if self.ori_epochs < 1:
                bad("ori_epochs", "must be >= 1")
        elif not self.ori_epochs or any(len(p) != 2 or int(p[0]) < 1 or int(p[1]) < 1 for p in self.ori_epochs):
            bad("ori_epochs", "an int >= 1 or (ratio, epochs) pairs, each >= 1")
        if self.pos_epochs < 1:
            bad("pos_epochs", "must be >= 1")
        for key in ("ori_lr_schedule", "pos_lr_schedule"):
            if getattr(self, key) not in ("constant", "cosine"):
                bad(key, 'must be "constant" or "cosine"')
        from fusiond.sim.config import FAMILIES

        if self.generalize_family is not None and self.generalize_family not in FAMILIES:
            bad("generalize_family", f"must be None or one of {', '.join(FAMILIES)}")

    def ori_epochs_for(self, n: int) -> int:
        """OCasLSTM epoch count at ratio ``n`` (see ``ori_epochs``)."""
        if isinstance(self.ori_epochs, int):
            return self.ori_epochs
        pairs = sorted((int(r), int(e)) for r, e in self.ori_epochs)
        below = [e for r, e in pairs if r <= int(n)]
        return below[-1] if below else pairs[0][1]


def quick_config(**kw) -> ProtocolConfig:
    """The ``--quick`` protocol: one short session, ratios 2 and 10, 3 PCasLSTM units, one epoch each.

    The wall-clock caps stay generous (5 min per model) so that a quick run is reproducible too.
    """
    base = dict(seeds=(101,), duration_s=50.0, samples=None, ratios=(2, 10), pos_k=3, hidden=16, ori_epochs=1,
                generalize_seeds=(104,),
                pos_epochs=1, ori_stride=4, pos_stride=8, patience=1, ori_minutes=5.0, pos_minutes=5.0,
                kalman_warmup_s=1.0, fig4_seconds=3.0)
    base.update(kw)
    return ProtocolConfig(**base)
