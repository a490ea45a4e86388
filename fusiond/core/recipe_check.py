"""Does a model directory's recipe fit the estimator the daemon runs?  (No torch: read from the sidecars.)

Every sidecar (``NAME.json``, written by ``fusiond export`` / ``fusiond train all``) records the IMU rate
its cell was trained at and, since issue 15, the full recipe (``"recipe": {"model", "train",
"window"}``; ``window`` holds the label kinds ``dmp_lag`` and ``pos_spline``).  A cell learned
increments at the instants and the rate its labels had; a daemon that places the DMP fixes
differently, or receives another IMU rate, feeds it inputs it never saw.  :func:`recipe_mismatches`
names each such mismatch; the daemon logs them as warnings at start-up, where it loads the cells.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

RATE_TOLERANCE = 0.2  # as fusiond.core.cells.RATE_TOLERANCE: relative IMU-rate difference that breaks a cell

# the sidecars the daemon may load from a model directory, by role
ROLES = {"orientation": "orientation.json", "position": "position.json",
         "residual orientation": "residual-orientation.json", "residual position": "residual-position.json"}


def _sidecars(model_dir: str | os.PathLike, fcfg) -> dict[str, dict]:
    d = Path(model_dir)
    roles = []
    if fcfg.estimator == "cascade":
        roles += ["orientation", "position"]
    if getattr(fcfg, "residual_cells", False):
        roles += ["residual orientation", "residual position"]
    out = {}
    for role in roles:
        p = d / ROLES[role]
        try:
            out[role] = json.loads(p.read_text())
        except (OSError, ValueError):
            continue  # loading the cells reports a missing or broken sidecar, with its own message
    return out


def recipe_mismatches(model_dir: str | os.PathLike, fcfg) -> list[str]:
    """Sentences naming where the recipe of ``model_dir``'s cells does not fit ``fcfg`` (a ``FusionConfig``).

    Checked, for every cell the engine of ``fcfg`` loads: the training IMU rate against
    ``fcfg.nominal_imu_rate_hz`` (beyond :data:`RATE_TOLERANCE`); for the cascade's cells, the DMP
    label kind (``window.dmp_lag``: ``"estimate"`` labels need ``dmp_lag_estimate = true``, labels at
    the DMP's own stamps need it false).  A sidecar without a recipe (an export before issue 15) is
    named once, as unchecked.  An empty list: nothing found.
    """
    out = []
    for role, meta in _sidecars(model_dir, fcfg).items():
        name = meta.get("name", role)
        rate = meta.get("imu_rate_hz")
        want = float(fcfg.nominal_imu_rate_hz)
        if rate is not None and abs(want / float(rate) - 1.0) > RATE_TOLERANCE:
            out.append(f"the {role} cell {name!r} was trained at {float(rate):.0f} Hz but the fusion config expects "
                       f"{want:.0f} Hz IMU samples (nominal_imu_rate_hz): its per-step increments are wrong at that "
                       f"rate; train for it (fusiond train all on recordings at that rate)")
        recipe = meta.get("recipe")
        if role not in ("orientation", "position"):
            continue  # the residual cells' labels come from the filter itself (tools/train_residual.py)
        if recipe is None:
            out.append(f"the {role} cell {name!r} records no recipe (exported before the recipe was written "
                       f"into sidecars): its label kinds are not checked")
            continue
        lag = (recipe.get("window") or {}).get("dmp_lag")
        if lag == "estimate" and not fcfg.dmp_lag_estimate:
            out.append(f"the {role} cell {name!r} learned from DMP labels moved back by the estimated lag "
                       f"(dmp_lag = estimate) but the daemon places DMP fixes at their stamps "
                       f"(dmp_lag_estimate = false): set dmp_lag_estimate = true or train with --dmp-lag none")
        elif lag is None and fcfg.dmp_lag_estimate:
            out.append(f"the {role} cell {name!r} learned from DMP labels at their own stamps (dmp_lag none) "
                       f"but the daemon moves DMP fixes back by the estimated lag (dmp_lag_estimate = true): "
                       f"set dmp_lag_estimate = false or train with --dmp-lag estimate")
    return out


__all__ = ["recipe_mismatches", "RATE_TOLERANCE", "ROLES"]
