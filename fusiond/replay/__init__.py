"""``fusiond replay``: the fusion core over a recording, deterministically.

The package: :mod:`.driver` (the replay loop, through the daemon's path :class:`fusiond.core.driver.Driver`),
:mod:`.metadata` (what the live run recorded, and the file checks), :mod:`.poses_io` (pose CSV / MCAP),
:mod:`.scoring` (accuracy against the truth, recorded poses reproduced) and :mod:`.cli`.

The live daemon hands every datagram to the core (:class:`fusiond.core.fusion.Fusion`)
with the arrival time it read once for that datagram, and ``--record`` stores
exactly those bytes with that time as MCAP ``log_time`` (rejected datagrams
too).  Replay feeds the same bytes, in the same order, with the same times, to
a fresh ``Fusion`` built from the same models, the recorded fusion
configuration and the recorded decode limits, so it yields exactly the poses
the live run published: same values, same order per stylus.  Nothing in the
core reads a clock, which is what makes this hold.  (The daemon may batch
datagrams of several styluses into one core call; the shared driver puts the
poses back in one-by-one order, so even the interleaving of styluses is the
replay's: ``tests/service/test_live_equals_replay.py``.)

Usage::

    fusiond replay session.mcap --fast --out poses.csv
    fusiond replay session.mcap --speed 10         # paced at ten times real time
    fusiond replay live.mcap --out poses.mcap --json

With a ``truth`` channel (``fusiond simulate --out``), the accuracy of the fused
poses against the truth is printed per stylus, next to that of holding the
newest stereo / DMP fix; with a ``pose`` channel (``fusiond run --record``), it
says whether the replay reproduced the recorded poses.
"""

from __future__ import annotations

from fusiond.replay.cli import add_arguments, main
from fusiond.replay.driver import PROGRESS_MIN_MESSAGES, ReplayResult, replay, replay_datagrams
from fusiond.replay.metadata import (
    PRE_KEY_VALUES,
    ReplayError,
    check_recording,
    clock_config_from_metadata,
    default_model_dir,
    fusion_config_from_metadata,
    limits_from_metadata,
    message_count,
    missing_config_keys,
)
from fusiond.replay.poses_io import CSV_HEADER, check_out_path, poses_to_arrays, read_poses_csv, write_poses
from fusiond.replay.scoring import (
    METRIC_NOTE,
    accuracy_against_truth,
    compare_with_recorded,
    session_conditions,
    stereo_gaps,
)

__all__ = ["replay", "replay_datagrams", "ReplayResult", "ReplayError", "PROGRESS_MIN_MESSAGES", "PRE_KEY_VALUES",
           "check_recording", "clock_config_from_metadata", "default_model_dir", "fusion_config_from_metadata", "limits_from_metadata",
           "message_count", "missing_config_keys", "CSV_HEADER", "check_out_path", "poses_to_arrays", "read_poses_csv",
           "write_poses", "METRIC_NOTE", "accuracy_against_truth", "compare_with_recorded", "session_conditions",
           "stereo_gaps", "add_arguments", "main"]
