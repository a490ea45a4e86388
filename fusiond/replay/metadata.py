"""What a live run recorded for its replay (fusion config, decode limits), with the values older recordings
lacked, and the checks of a recording file before it is replayed."""

from __future__ import annotations

import json
from pathlib import Path

from fusiond.protocol.limits import DEFAULT_LIMITS, Limits


class ReplayError(RuntimeError):
    """A recording that cannot be replayed (missing, not MCAP, bad metadata); the message says why."""


# FusionConfig keys added since recordings began, with the value that reproduces the behaviour
# before they existed; other missing keys take today's defaults.
PRE_KEY_VALUES = {"defer_fix_work": False, "estimator": "cascade"}


def missing_config_keys(metadata: dict) -> list[str]:
    """FusionConfig keys a live run's recorded ``fusion_config`` lacks (recorded by an older version).

    Replay fills them from :data:`PRE_KEY_VALUES`, else with today's defaults,
    so its poses can differ from the recorded ones; ``fusiond replay`` says so.  ``[]`` for a recording without a
    ``fusion_config`` (a simulated session) or with every key.
    """
    from fusiond.core.fusion import FusionConfig

    raw = metadata.get("fusion_config") if metadata else None
    if not raw:
        return []
    have = set(json.loads(raw))
    return sorted(k for k in FusionConfig.__dataclass_fields__ if k not in have)


def fusion_config_from_metadata(metadata: dict):
    """The FusionConfig a live run recorded (metadata ``fusion_config`` as JSON), else the default.

    Keys this version does not know are ignored (a newer recorder); a key with
    a bad value raises ``ValueError`` naming it (from ``FusionConfig``).
    """
    from fusiond.core.fusion import FusionConfig

    raw = metadata.get("fusion_config") if metadata else None
    if not raw:
        return FusionConfig()
    values = json.loads(raw)
    known = set(FusionConfig.__dataclass_fields__)
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items() if k in known}
    for k, v in PRE_KEY_VALUES.items():
        values.setdefault(k, v)  # recorded before the key existed: the behaviour of then
    return FusionConfig(**values)


def clock_config_from_metadata(metadata: dict):
    """The clock alignment settings a live run recorded (metadata ``clock_config`` as JSON), else the defaults.

    Recordings made before the daemon recorded them (and simulated sessions) replay with ``ClockConfig()``, the
    values those runs used.  Keys this version does not know are ignored; a bad value raises ``ValueError``
    naming it (from ``ClockConfig``).
    """
    from fusiond.core.clock import ClockConfig

    raw = metadata.get("clock_config") if metadata else None
    if not raw:
        return ClockConfig()
    values = json.loads(raw)
    known = set(ClockConfig.__dataclass_fields__)
    return ClockConfig(**{k: v for k, v in values.items() if k in known})


def limits_from_metadata(metadata: dict) -> Limits:
    """The decode limits a live run recorded (metadata ``limits`` as JSON), else the defaults.

    The daemon rejects what is outside its limits; replaying with the same
    limits rejects the same datagrams.
    """
    raw = metadata.get("limits") if metadata else None
    if not raw:
        return DEFAULT_LIMITS
    values = json.loads(raw)
    known = set(Limits.__dataclass_fields__)
    return Limits(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items() if k in known})


def default_model_dir() -> Path:
    """The shipped ``models/`` directory (the daemon's default too: :func:`fusiond.core.cells.default_model_dir`)."""
    from fusiond.core.cells import default_model_dir as shipped

    return shipped()


def check_recording(path: str | Path) -> Path:
    """``path`` as a Path once it is known to be a readable MCAP recording; else :class:`ReplayError` saying why.

    The checks are :func:`fusiond.recording.inspect_recording`'s, shared by every command that reads a recording.
    """
    from fusiond.recording import RecordingError, inspect_recording

    try:
        inspect_recording(path)
    except RecordingError as exc:
        raise ReplayError(str(exc)) from None
    return Path(path)


def message_count(path: str | Path) -> int | None:
    """Messages in the recording from its summary (a few seeks), None when it has none (writer died)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # no summary section, or a cut file: the progress bar runs without a total
        return None
    if summary is None or summary.statistics is None:
        return None
    return int(summary.statistics.message_count)
