#!/usr/bin/env python3
"""Summarise MCAP recordings: the same code as ``fusiond summarize``.

Usage: ``.venv/bin/python tools/replay/summarize.py FILE... [--json] [--gap-ms MS] [--list-gaps N]``
"""

from __future__ import annotations

import argparse
import sys

from fusiond import recording_cli


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="summarize.py", description="summarise a recording: duration, rates, gaps")
    recording_cli.add_arguments(parser)
    return recording_cli.main(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
