"""The training recipe, in one place: every value the shipped cells were trained with.

``tools/train_shipped.py`` (the shipped models), the defaults of :mod:`fusiond.learn.config`
(``fusiond train``), ``fusiond train all`` and ``fusiond evaluate``'s
:class:`~fusiond.learn.evaluate.ProtocolConfig` read their values from here; a value defined
here is defined nowhere else.  This module imports neither torch nor numpy, so the daemon's
recipe check (:mod:`fusiond.core.recipe_check`) and ``fusiond summarize --coverage`` can read it.

The shared values
-----------------
``M``, ``HIDDEN``, ``LR``, ``BATCH``, ``SEED``, ``THREADS``
    Cell window (IMU samples), LSTM width, Adam rate, windows per batch, seed, torch threads
    (one: on the shared 2-core machine two threads measured 35-70x slower per batch).
``PATIENCE``
    Early-stopping patience per target: 5 epochs for orientation (the shipped model and
    ``TrainConfig``'s default), 4 for position (the shipped model, and the patience of
    ``fusiond evaluate``'s protocol, which uses one patience for both of its models).
``LR_FINAL``
    The cosine schedule's last rate as a fraction of ``LR``: 0.02, the value measured in
    ``ProtocolConfig.ori_epochs``'s docstring.  ``TrainConfig`` used 0.1 before, a value no run
    measured; no shipped model uses a cosine schedule, so no shipped weight depends on it.

The shipped recipe (:data:`RECIPES`)
------------------------------------
Per target: the model shape, the window (label kinds: ``dmp_lag`` and ``pos_spline``, see
:class:`fusiond.learn.windows.WindowConfig`) and the optimiser settings; with the simulated
training data (:data:`SIM`) it reproduces ``models/orientation.*`` and ``models/position.*``.

The fine-tune recipe (:data:`FINE_TUNE`)
----------------------------------------
``fusiond train all --from DIR`` starts from trained weights; the optimiser values of
:data:`FINE_TUNE` then replace the shipped recipe's (``recipe(target, fine_tune=True)``), and the
sidecar records them (``"recipe": {"name": "fine-tune", "train": ...}``).  The orientation fine-tune rehearses:
each epoch mixes in windows of the shipped cells' own training data (:data:`REHEARSAL`, simulated afresh by
``fusiond train all``), and the sidecar says which (``"recipe": {"rehearsal": ...}``); and it mirrors half of its
training windows afresh each epoch (``augment = "mirror"``, :mod:`fusiond.learn.augment`).
"""

from __future__ import annotations

import copy

M = 10
HIDDEN = 32
LR = 3e-3
BATCH = 256
SEED = 0
THREADS = 1
LR_FINAL = 0.02
PATIENCE = {"orientation": 5, "position": 4}
PROTOCOL_PATIENCE = PATIENCE["position"]

# label kinds (WindowConfig): the daemon places DMP fixes at their stamp minus the estimated lag, so the cells
# learn increments at the same instants; the position labels are the Kalman smoother's tip (docs/LEARNING.md)
DMP_LAG = "estimate"
POS_SPLINE = "kalman"

RECIPES = {
    "orientation": dict(
        model=dict(n=2, m=M, k=1, hidden=HIDDEN, features="ag_up", gamma="uniform_velocity"),
        window=dict(dmp_lag=DMP_LAG),
        train=dict(epochs=25, patience=PATIENCE["orientation"], stride=2, batch=BATCH, lr=LR),
    ),
    "position": dict(
        model=dict(n=10, m=M, k=3, hidden=HIDDEN, features="enu", gamma="uniform_velocity"),
        window=dict(dmp_lag=DMP_LAG, pos_spline=POS_SPLINE),
        train=dict(epochs=10, patience=PATIENCE["position"], stride=6, batch=BATCH, lr=LR,
                   loss_weighting="linear"),
    ),
}

#: The fine-tune recipe (``fusiond train all --from DIR``): per target, the ``train`` values that replace the
#: shipped recipe's when a cell starts from trained weights (the shape and the label kinds stay the recipe's).
#: Chosen on the held-out windows of the training recordings only (the test split, the last tenth of every
#: series, scored against the labels; no truth, no unseen session), on 1 and 2.5 min of ``tilt`` recorded
#: through the daemon: docs/LEARNING.md, "The fine-tune recipe"; the orientation refit and rehearsal since on two
#: validation sessions of their own through the daemon (never the unseen ones): "The second fine-tune search".
FINE_TUNE = {
    # every training window (stride 1), batches of 64, 60 epochs on the cosine schedule run to its end (patience
    # 60: the best validation epoch's weights are kept): with the shipped values the fine-tune on 1 min made
    # ~420 Adam steps and its validation loss was still falling.  Since the second search (chosen on validation
    # sessions of their own, through the daemon): the normalisation refitted (tilt turns 2-4x faster than the
    # shipped data, and the kept one lost most at high rates) and rehearsal, half as many windows of the shipped
    # cells' own training data (REHEARSAL) drawn afresh each epoch, at most 12000 (the 5-minute run's time).  Since:
    # half the training windows mirrored afresh each epoch (fusiond.learn.augment; ahead of scratch with twice the
    # data on the validation sessions at 1 and 2.5 min, docs/LEARNING.md "Mirror augmentation")
    "orientation": dict(stride=1, batch=64, epochs=60, lr_schedule="cosine", patience=60, init_stats="refit",
                        rehearsal=0.5, rehearsal_max=12000, augment="mirror"),
    # the shipped optimiser values, the normalisation refitted to the new recordings (tilt moves 2-5x the
    # shipped features' spread), the shipped weights rescaled to it (fusiond.learn.train.renormalise)
    "position": dict(init_stats="refit"),
}

#: The shipped models' simulated training data (``tools/train_shipped.py``): seeds, length, styluses, IMU rate.
SIM = dict(train_seeds=tuple(range(1000, 1006)), eval_seeds=tuple(range(2000, 2005)), duration_s=120.0,
           styluses=2, imu_rate_hz=200)

#: The rehearsal data of a fine-tune (``FINE_TUNE[...]["rehearsal"]``): the first of the shipped models' own simulated
#: training sessions (:data:`SIM`), simulated afresh by ``fusiond train all --from`` (deterministic for the seeds; ~10 s a
#: session here), their training split cut with the recipe's windows; ``quick_duration_s``: ``--quick``'s shorter ones.
REHEARSAL = dict(seeds=SIM["train_seeds"][:2], duration_s=SIM["duration_s"], styluses=SIM["styluses"],
                 quick_duration_s=20.0)

#: ``--quick`` (tests, smoke runs): the recipe's shape, a few epochs on a few thousand samples.
QUICK = dict(samples=6000, epochs=2, patience=2, stride=8)


def recipe(target: str, quick: bool = False, fine_tune: bool = False) -> dict:
    """A deep copy of :data:`RECIPES` ``[target]`` (``model``, ``window``, ``train``).

    ``fine_tune``: the ``train`` values of :data:`FINE_TUNE` replace the shipped ones (starting from trained
    weights); ``quick`` then shortens training as for any recipe.
    """
    if target not in RECIPES:
        raise ValueError(f"no recipe for {target!r}; one of {sorted(RECIPES)}")
    r = copy.deepcopy(RECIPES[target])
    if fine_tune:
        r["train"].update(FINE_TUNE[target])
    if quick:
        r["train"].update(epochs=QUICK["epochs"], patience=QUICK["patience"],
                          stride=max(r["train"]["stride"], QUICK["stride"]))
        r["window"]["samples"] = QUICK["samples"]
    return r


__all__ = ["M", "HIDDEN", "LR", "BATCH", "SEED", "THREADS", "LR_FINAL", "PATIENCE", "PROTOCOL_PATIENCE",
           "DMP_LAG", "POS_SPLINE", "RECIPES", "FINE_TUNE", "SIM", "REHEARSAL", "QUICK", "recipe"]
