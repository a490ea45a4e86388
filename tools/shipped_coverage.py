"""Write the coverage of the shipped models' training data into their sidecars (``"coverage"``).

The shipped cells trained on simulated sessions (``fusiond.learn.recipes.SIM``: seeds 1000-1005,
120 s, 2 styluses); this simulates the same sessions (``fusiond.learn.train_all.simulate_training_data``,
deterministic) and records :func:`fusiond.learn.coverage.coverage_of` of them in
``models/orientation.json`` and ``models/position.json`` (the ONNX files and their sha256 are not
touched), the reference ``fusiond summarize --coverage`` and ``fusiond capture`` compare with.

Usage::

    .venv/bin/python tools/shipped_coverage.py [--models models/] [--data-dir DIR]   # ~2-3 min
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default=str(ROOT / "models"))
    ap.add_argument("--data-dir", default=None, help="keep the simulated sessions here (default: a temporary dir)")
    args = ap.parse_args(argv)
    from fusiond.learn.train_all import simulate_training_data

    from fusiond.learn.coverage import coverage_of_paths

    with tempfile.TemporaryDirectory() as tmp:
        paths = simulate_training_data(Path(args.data_dir or tmp))
        cov = coverage_of_paths(paths)
    cov["source"] = ("the shipped recipe's simulated training sessions (fusiond.learn.recipes.SIM), "
                     "written by tools/shipped_coverage.py")
    for name in ("orientation.json", "position.json"):
        p = Path(args.models) / name
        meta = json.loads(p.read_text())
        meta["coverage"] = cov
        p.write_text(json.dumps(meta, indent=2) + "\n")
        print(f"{p}: coverage of {cov['seconds']:.0f} s written")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
