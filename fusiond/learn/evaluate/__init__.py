"""``fusiond evaluate``: the paper's Table 1 / Fig. 4 / Fig. 5 with baselines, as a Markdown report.

One module per section (evo-style): :mod:`.config` (:class:`ProtocolConfig`,
:func:`quick_config`), :mod:`.scoring` (the pure metrics core: :func:`mae`, :func:`score`,
:func:`baseline_predictions`, :func:`kalman_increments`), :mod:`.run` (:func:`run_protocol`:
data -> models -> predictions -> a results dict), :mod:`.figures` (:func:`make_figures`),
:mod:`.report` (:func:`write_report`) and :mod:`.cli` (:func:`add_arguments`, :func:`main`).
Every public name is importable from this package, as before the split.

Output: the report and its figures go to ``out/`` (gitignored) unless ``--out`` names another
place; the shipped ``docs/RESULTS.md`` is rewritten only by an explicit ``--out docs/RESULTS.md``.

Protocol
--------
Data: simulated sessions with fixed seeds (``--data`` takes recordings
instead).  Each stylus series is cut 8:1:1 in time order by
:func:`fusiond.learn.data.build_dataset`, which keeps a window only when its
whole extent lies inside one part; models train on the train parts, stop on
the validation parts and are scored on the test parts only, which no model
(and no normalisation statistic) saw.  Every score is an MAE per axis over
the test windows' n-step increments, against the labels (DMP orientation,
stereo position: as the paper scores) and against the simulator's truth.
Two label options depart from the paper and the report says so when used:
``dmp_lag="estimate"`` (``--dmp-lag estimate``) moves each device's DMP stamps
back by its estimated lag (:mod:`fusiond.learn.lag`) before the orientation
labels are interpolated, and ``pos_spline="smoothing"`` (``--pos-spline
smoothing``) interpolates the stereo fixes with a GCV smoothing spline.

Models: OCasLSTM at every ratio of ``ratios`` (Table 1), PCasLSTM at
``pos_ratio`` with ``pos_k`` units for each initialization (Fig. 5: every
unit's MAE).  Baselines on the very same windows: zero-order hold,
constant velocity (the previous n-step increment), strapdown integration
(:mod:`fusiond.learn.baselines`), and the loosely-coupled Kalman filter of
:mod:`fusiond.learn.kalman` run causally over each test part's whole stream
(from ``kalman_warmup_s`` before it) and differenced at the windows' ends.
"""

from __future__ import annotations

from fusiond.learn.evaluate.cli import add_arguments, main
from fusiond.learn.evaluate.config import AXES, BASELINES, GAMMA_KINDS, UNITS, ProtocolConfig, quick_config
from fusiond.learn.evaluate.figures import make_figures
from fusiond.learn.evaluate.report import (
    capped_models,
    kalman_comparison,
    label_description,
    target_checks,
    training_rule,
    write_report,
)
from fusiond.learn.evaluate.run import run_protocol, simulate_sessions
from fusiond.learn.evaluate.scoring import baseline_predictions, kalman_increments, kalman_tracks, mae, score

__all__ = [
    "ProtocolConfig",
    "quick_config",
    "mae",
    "score",
    "baseline_predictions",
    "kalman_tracks",
    "kalman_increments",
    "run_protocol",
    "make_figures",
    "write_report",
    "add_arguments",
    "main",
    "simulate_sessions",
    "target_checks",
    "capped_models",
    "training_rule",
    "label_description",
    "kalman_comparison",
    "GAMMA_KINDS",
    "AXES",
    "UNITS",
    "BASELINES",
]
