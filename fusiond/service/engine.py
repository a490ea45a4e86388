"""The daemon's engine: loading ``Fusion`` with its cells (or the benchmark floor), the model's description
and fingerprint, the start-up error with its exit status, and :class:`SlowFusion` (a core slowed on purpose).

What the daemon runs is decided here; :mod:`fusiond.service.daemon` only calls :func:`load_engine`.
"""

from __future__ import annotations

import json
import logging
import os
import time
from typing import Any

from fusiond.protocol.messages import Imu
from fusiond.service import compiled
from fusiond.service.config import DaemonConfig

log = logging.getLogger("fusiond")

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_CONFIG = 2
EXIT_NO_MODEL = 3


def _model_fingerprint(cfg) -> str | None:
    """sha256 over the model directory's path and its sidecars (``*.json``, which name their ONNX files'
    sha256): a SIGHUP loads the directory only when this changed.  None when it cannot be read."""
    import hashlib
    from pathlib import Path

    try:
        d = Path(cfg.model_dir())
        h = hashlib.sha256(str(d.resolve()).encode())
        for f in sorted(d.glob("*.json")):
            h.update(f.name.encode() + b"\0" + f.read_bytes())
        return h.hexdigest()
    except (OSError, TypeError, ValueError):
        return None


def _utc_now() -> str:
    """ISO UTC time, seconds (when a model was loaded: the status's ``model.loaded_at``)."""
    import datetime

    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


class StartupError(RuntimeError):
    """A start-up stage failed; ``code`` is the process exit status."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code



def model_info(cells) -> dict:
    """``{"name", "sha256", "orientation": {...}, "position": {...}}`` of a ``CellSet``."""
    parts = {}
    for role in ("orientation", "position"):
        cell = getattr(cells, role, None)
        if cell is not None:
            parts[role] = {"name": getattr(cell, "name", None), "sha256": getattr(cell, "sha256", None),
                           "imu_rate_hz": getattr(cell, "imu_rate_hz", None)}
    names = [p["name"] for p in parts.values() if p["name"]]
    info: dict[str, Any] = {"name": getattr(cells, "name", None) or "+".join(dict.fromkeys(names)) or None,
                            "sha256": getattr(cells, "sha256", None)}
    if info["sha256"] is None and parts:
        import hashlib

        # one digest naming the pair: sha256(orientation sha256 + position sha256)
        info["sha256"] = hashlib.sha256("".join(str(p["sha256"]) for p in parts.values()).encode()).hexdigest()
    info.update(parts)
    return info


def load_engine(cfg: DaemonConfig):
    """Build the core ``[core] kind`` names: ``Fusion`` with the cells of ``cfg.model_dir()``,
    or the benchmark floor (``hold``); wrapped in a ``SlowFusion`` when ``[core] slow_tick_us``.

    Returns
    -------
    (Fusion, dict)
        The core and its model description for the status document.

    Raises
    ------
    StartupError
        Exit 3 when there is no model (the message says how to train one), 1 otherwise.
    """
    if cfg.core.kind == "hold":
        from fusiond.core.floor import HoldFusion

        fusion, info = HoldFusion(), {"name": "hold (benchmark floor: the newest fixes, no estimator)", "sha256": None}
    else:
        fusion, info = _load_fusion(cfg)
        from fusiond.core.estimator import KERNEL

        info["kernel"] = KERNEL  # the filter's hot loops: compiled ("c") or the pure-Python reference
        # the compiled modules whose Python reference runs instead (the start-up log names them too)
        info["not_compiled"] = [src for src, _what, running in compiled.modules() if not running]
    if cfg.core.slow_tick_us:
        log.warning("core slowed on purpose by %d us per IMU tick ([core] slow_tick_us: testing only)",
                    cfg.core.slow_tick_us)
        fusion = SlowFusion(fusion, cfg.core.slow_tick_us)
    return fusion, info


def _load_fusion(cfg: DaemonConfig):
    try:
        from fusiond.core.fusion import Fusion
    except ImportError as exc:
        raise StartupError(EXIT_FAILURE, f"the fusion core is not installed: {exc}") from None
    try:
        fcfg = cfg.fusion_config()
    except (TypeError, ValueError) as exc:
        raise StartupError(EXIT_CONFIG, f"{cfg.source}: fusion: {exc}") from None
    try:
        ccfg = cfg.clock_config()
    except (TypeError, ValueError) as exc:
        raise StartupError(EXIT_CONFIG, f"{cfg.source}: clock: {exc}") from None
    if fcfg.estimator == "filter" and not fcfg.residual_cells:
        # the physics-first filter learns nothing offline: no cells to load (no ONNX Runtime, ~35 MB
        # and ~0.1 s less at start); the model it runs is its noise model, named by a digest
        if cfg.model.dir and not os.path.isdir(cfg.model.dir):
            log.warning("model directory %s %s; the filter engine loads no cells, so it is not used", cfg.model.dir,
                        "is not a directory" if os.path.exists(cfg.model.dir) else "does not exist")
        return Fusion(fcfg, None, clock_config=ccfg), filter_model_info(fcfg)
    from fusiond.core.cells import ModelNotFoundError, load_cells

    try:
        cells = load_cells(cfg.model_dir())
    except ModelNotFoundError as exc:
        raise StartupError(EXIT_NO_MODEL, str(exc)) from None
    except (OSError, ValueError) as exc:
        raise StartupError(EXIT_FAILURE, f"cannot load the model in {cfg.model_dir()}: {exc}") from None
    from fusiond.core.recipe_check import recipe_mismatches

    for msg in recipe_mismatches(cfg.model_dir(), fcfg):  # the cells' training recipe vs this fusion config
        log.warning("model %s: %s", cfg.model_dir(), msg)
    try:
        fusion = Fusion(fcfg, cells, clock_config=ccfg)
    except (TypeError, ValueError) as exc:
        raise StartupError(EXIT_CONFIG, f"{cfg.source}: fusion: {exc}") from None
    return fusion, model_info(cells)


def filter_model_info(fcfg) -> dict:
    """``{"name": "filter", "sha256", "estimator"}``: the filter's model is its noise model and fusion config."""
    import dataclasses
    import hashlib

    from fusiond.core.noise import NoiseModel

    blob = json.dumps({"fusion": fcfg.to_dict(), "noise": dataclasses.asdict(NoiseModel())}, sort_keys=True)
    return {"name": "filter", "sha256": hashlib.sha256(blob.encode()).hexdigest(), "estimator": "filter"}




class SlowFusion:
    """A core that costs ``extra_us`` more per IMU tick: the inner core, then a busy-wait.

    ``[core] slow_tick_us``: lets a test or benchmark overload the daemon on any machine.  It reads
    a clock (the busy-wait), so it lives in the shell, not in the pure core.

    Parameters
    ----------
    inner : Fusion or HoldFusion
        The core that computes the poses (unchanged by the wait).
    extra_us : int
        Busy-wait per IMU message ingested, us (a merged message counts once).
    """

    def __init__(self, inner, extra_us: int) -> None:
        self.inner = inner
        self.extra_us = int(extra_us)
        self.cells = getattr(inner, "cells", None)

    def _wait(self, n: int) -> None:
        end = time.perf_counter_ns() + n * self.extra_us * 1000
        while time.perf_counter_ns() < end:
            pass

    def ingest(self, msg, arrival_us: int):
        out = self.inner.ingest(msg, arrival_us)
        if type(msg) is Imu:
            self._wait(1)
        return out

    def ingest_many(self, items):
        out = self.inner.ingest_many(items)
        self._wait(sum(1 for m, _ in items if type(m) is Imu))
        return out

    def __getattr__(self, name):  # tracker, devs, settle, status: the inner core's
        return getattr(self.inner, name)
