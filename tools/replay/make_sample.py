#!/usr/bin/env python3
"""Regenerate ``tools/replay/sample.mcap``: 5 s of one simulated stylus, seed 1, with ground truth.

Usage::

    .venv/bin/python tools/replay/make_sample.py            # (re)write the sample
    .venv/bin/python tools/replay/make_sample.py --check    # exit 1 if the file differs from a fresh simulation

The output is a pure function of the seed and the simulator's code: running it twice gives the same bytes (no
creation time or host name is stored).  If the simulator changes what it produces, ``--check`` fails and
``tests/test_recording.py`` too; then rerun this script and commit the new sample.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
SAMPLE = HERE / "sample.mcap"
SEED = 1
DURATION_S = 5.0
STYLUSES = 1


def make(path: Path) -> int:
    """Simulate the sample session and write it to ``path``; returns the number of messages."""
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    session = simulate(SEED, DURATION_S, styluses=STYLUSES)
    meta = {
        "seed": str(SEED),
        "duration_s": repr(DURATION_S),
        "styluses": str(STYLUSES),
        "made_by": "tools/replay/make_sample.py",
    }
    return write_session(path, session, metadata=meta)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=SAMPLE, help=f"output file (default {SAMPLE})")
    ap.add_argument("--check", action="store_true", help="compare a fresh simulation with the existing file instead")
    args = ap.parse_args(argv)
    if args.check:
        from fusiond.recording import read_datagrams

        if not args.out.exists():
            print(f"{args.out}: missing; run without --check to create it", file=sys.stderr)
            return 1
        with tempfile.TemporaryDirectory() as tmp:
            fresh = Path(tmp) / "fresh.mcap"
            make(fresh)
            same_bytes = _sha256(fresh) == _sha256(args.out)
            same_datagrams = list(read_datagrams(fresh)) == list(read_datagrams(args.out))
        print(f"{args.out}: datagrams {'identical' if same_datagrams else 'DIFFER'}; "
              f"file bytes {'identical' if same_bytes else 'differ'}")
        return 0 if same_datagrams else 1
    n = make(args.out)
    print(f"wrote {args.out}: {n} messages, {os.path.getsize(args.out) / 1024:.1f} KiB, sha256 {_sha256(args.out)[:16]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
