"""``python -m fusiond.learn.evaluate``: the same as ``fusiond evaluate``."""

import sys

from fusiond.cli import main

raise SystemExit(main(["evaluate", *sys.argv[1:]]))
