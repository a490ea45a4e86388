"""``fusiond run``: the fusion daemon.

Flags override the TOML config file (``--config``, default ``/etc/fusiond/fusiond.toml``
when it exists).  Exit status: 0 after a clean stop (SIGTERM/SIGINT), 1 when a start-up
stage fails (a port taken, ...), 2 for a bad configuration, 3 when there is no model.
``fusiond check-config FILE`` (:mod:`fusiond.service.check_cli`) checks a file the same way without
starting the daemon.
"""

from __future__ import annotations

import argparse
import logging
import sys

from fusiond.service.config import LOG_LEVELS, DaemonConfig
from fusiond.service.config_load import DEFAULT_CONFIG_PATH, apply_overrides, load_config, resolve_config_path
from fusiond.validate import ConfigError

EXIT_CONFIG = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``fusiond run``."""
    parser.add_argument("--config", metavar="FILE",
                        help=f"TOML config file (default {DEFAULT_CONFIG_PATH} when present)")
    parser.add_argument("--ingest", metavar="HOST:PORT", help="UDP address for sensor data (default 0.0.0.0:47800)")
    parser.add_argument("--publish", metavar="HOST:PORT",
                        help="UDP address poses are sent from and subscriptions received on (default 0.0.0.0:47810)")
    parser.add_argument("--status-socket", metavar="PATH",
                        help="AF_UNIX status socket, in a directory that exists (default "
                             "$RUNTIME_DIRECTORY/status.sock, else /run/fusiond/status.sock)")
    parser.add_argument("--model", metavar="DIR", help="directory of the exported ONNX cells (default: models/)")
    parser.add_argument("--record", metavar="FILE.mcap", help="record every ingested datagram and published pose")
    parser.add_argument("--log-level", choices=LOG_LEVELS, help="log level (default info)")
    parser.add_argument("--core", choices=("fusion", "hold"),
                        help="fusion (default) or hold: the benchmark floor, the newest fixes per IMU datagram, no model")
    parser.add_argument("--foxglove", metavar="[HOST:]PORT",
                        help="serve the live view (Foxglove WebSocket protocol) here, e.g. 8765 (default off; "
                             "open ws://HOST:PORT in Foxglove)")


def _overrides(args: argparse.Namespace) -> dict:
    return {"ingest": args.ingest, "publish": args.publish, "status_socket": args.status_socket,
            "model": args.model, "record": args.record, "log_level": args.log_level,
            "core": getattr(args, "core", None), "foxglove": getattr(args, "foxglove", None)}


def build_config(args: argparse.Namespace) -> tuple[DaemonConfig, str | None]:
    """The configuration of the file (if any) with the flags applied; and the file's path.

    Raises
    ------
    ConfigError
        Naming the file (or flag), the key and the reason.
    """
    path = resolve_config_path(args.config)
    return apply_overrides(load_config(path), **_overrides(args)), path


def setup_logging(level: str) -> None:
    """Log lines to stderr (journald adds the time under systemd; a terminal gets it here)."""
    fmt = "%(levelname)s %(name)s: %(message)s"
    if sys.stderr.isatty():
        fmt = "%(asctime)s " + fmt
    logging.basicConfig(level=level.upper(), format=fmt, stream=sys.stderr, force=True)


def main(args: argparse.Namespace) -> int:
    """Run the daemon until SIGTERM/SIGINT; returns the exit status."""
    try:
        cfg, path = build_config(args)
    except ConfigError as exc:
        print(f"fusiond run: bad configuration: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    setup_logging(cfg.log.level)
    from fusiond.service.daemon import run_daemon

    def reload() -> DaemonConfig:
        return apply_overrides(load_config(path), **_overrides(args))

    if path:
        logging.getLogger("fusiond").info("config %s", path)
    return run_daemon(cfg, reload if path else None)
