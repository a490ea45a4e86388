"""``python -m fusiond.learn.evaluate``: the same options as ``fusiond evaluate``."""

import argparse

from fusiond.learn.evaluate.cli import add_arguments, main

parser = argparse.ArgumentParser(prog="python -m fusiond.learn.evaluate", description=__doc__)
add_arguments(parser)
raise SystemExit(main(parser.parse_args()))
