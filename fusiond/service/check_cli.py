"""``fusiond check-config FILE``: validate a daemon config the way ``fusiond run`` would, then exit.

It reads the file with the loader ``fusiond run`` uses (:func:`fusiond.service.cli.build_config`)
and builds the fusion engine ``run`` would build (:func:`fusiond.service.daemon.load_engine`),
so the model directory is checked exactly when ``run`` would load cells from it.  It binds no
socket, so it can check a file while the service runs.  Exit status: 0 and one summary line
for a good file; 2 (bad configuration, as ``fusiond run``) or 3 (no model) with the message
``run`` would print; 1 when another start-up stage fails.
"""

from __future__ import annotations

import argparse
import logging
import sys

EXIT_OK = 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``fusiond check-config``."""
    parser.add_argument("config", metavar="FILE", help="TOML config file to check (e.g. /etc/fusiond/fusiond.toml)")


def summary_line(cfg, model: dict) -> str:
    """One line: what ``fusiond run`` would start with this configuration."""
    static = len(cfg.publish.static)
    return (f"{cfg.source}: ok: ingest {cfg.ingest.listen}, publish {cfg.publish.listen}, "
            f"{static} static destination{'s' if static != 1 else ''}, "
            f"allowlist {'set' if cfg.ingest.allow.configured else 'not set (loopback only)'}, "
            f"core {cfg.core.kind}, model {model.get('name')}, log level {cfg.log.level}"
            + (f", recording to {cfg.record.path}" if cfg.record.path else ""))


def main(args: argparse.Namespace) -> int:
    """Check ``args.config``; print one line and return the exit status ``fusiond run`` would have at start."""
    from fusiond.service.cli import EXIT_CONFIG, build_config
    from fusiond.service.engine import StartupError, load_engine
    from fusiond.validate import ConfigError

    ns = argparse.Namespace(config=args.config, ingest=None, publish=None, status_socket=None, model=None,
                            record=None, log_level=None, core=None)
    try:
        cfg, _ = build_config(ns)
    except ConfigError as exc:
        print(f"fusiond check-config: bad configuration: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    # the engine's warnings (e.g. an unused model directory) reach stderr, nothing below them
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        _, model = load_engine(cfg)
    except StartupError as exc:
        print(f"fusiond check-config: {exc}", file=sys.stderr)
        return exc.code
    print(summary_line(cfg, model))
    return EXIT_OK
