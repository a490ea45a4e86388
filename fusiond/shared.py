"""The few definitions several floors share, each written once: constants, the angle wrap, JSON values, file digests.

This module is on the lowest floor (docs/DEVELOPING.md): it imports nothing of fusiond, so the codec, the core,
the simulator, the learning code and the shell all take these from here instead of repeating them.

- :data:`GRAVITY`, standard gravity, m/s^2 (the codec's accelerometer range, the filter, the features, the simulator);
- :data:`GAMMA_KINDS` / :data:`GAMMA_ALIASES`, the initialisations of the position cascade (PCasLSTM);
- :func:`wrap180` / :func:`wrap180_array`, the one angle wrap, degrees into ``[-180, 180)`` (the convention of the
  published poses' yaw);
- :func:`jsonable`, numpy values, tuples and dataclasses as plain JSON values;
- :func:`sha256_file`, the hex sha256 of a file's bytes (model sidecars, training sources).

numpy is imported only by the functions that take arrays (the codec's clients need not have it loaded).
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import asdict, is_dataclass
from typing import Any, Callable

__all__ = ["GRAVITY", "GAMMA_KINDS", "GAMMA_ALIASES", "wrap180", "wrap180_array", "jsonable", "nan_to_none",
           "sha256_file"]

GRAVITY = 9.80665
"""Standard gravity, m/s^2."""

GAMMA_KINDS = ("uniform_velocity", "uniform_acceleration", "random")
"""Initialisations of PCasLSTM's first unit (Gamma): the paper's three."""

GAMMA_ALIASES = {"u": "uniform_velocity", "ua": "uniform_acceleration", "r": "random"}
"""Short names of :data:`GAMMA_KINDS` (command lines, file names)."""


def wrap180(x: float) -> float:
    """Angle in degrees wrapped into [-180, 180)."""
    return (x + 180.0) % 360.0 - 180.0  # x' = (x + 180) mod 360 - 180


def wrap180_array(x):
    """:func:`wrap180` for arrays (degrees into ``[-180, 180)``), as float64."""
    import numpy as np

    return (np.asarray(x, dtype=np.float64) + 180.0) % 360.0 - 180.0


def nan_to_none(x: float) -> Any:
    """A NaN as None (JSON ``null``), any other float (infinities too) unchanged: ``nonfinite`` of :func:`jsonable`."""
    return None if x != x else x


def jsonable(x: Any, *, nonfinite: Callable[[float], Any] = repr, skip_private: bool = False) -> Any:
    """``x`` as plain JSON values: dicts with string keys, lists, numbers, strings, booleans, None.

    Parameters
    ----------
    x : any
        Dataclass instances (as their fields), dicts, lists, tuples, numpy arrays and scalars (anything with
        ``tolist``), and JSON values, nested.
    nonfinite : callable
        What a NaN or infinite float becomes: ``repr`` (default: ``'nan'``, ``'inf'``, for metadata that must
        read back as text), ``lambda v: None`` (``null``), or :func:`nan_to_none`.
    skip_private : bool
        Leave out dict keys that begin with ``_``.
    """
    t = type(x)
    if t is int or t is str or t is bool or x is None:  # the leaves, first: most of a status document's nodes
        return x
    if t is float:
        return x if math.isfinite(x) else nonfinite(x)
    if is_dataclass(x) and not isinstance(x, type):
        return jsonable(asdict(x), nonfinite=nonfinite, skip_private=skip_private)
    if isinstance(x, dict):
        return {str(k): jsonable(v, nonfinite=nonfinite, skip_private=skip_private) for k, v in x.items()
                if not (skip_private and str(k).startswith("_"))}
    if isinstance(x, (list, tuple)):
        return [jsonable(v, nonfinite=nonfinite, skip_private=skip_private) for v in x]
    if hasattr(x, "tolist") and not isinstance(x, (str, bytes)):
        return jsonable(x.tolist(), nonfinite=nonfinite, skip_private=skip_private)  # numpy array or scalar
    if isinstance(x, float) and not math.isfinite(x):
        return nonfinite(x)
    return x


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes (read in 1 MiB chunks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
