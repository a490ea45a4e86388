"""The ``fusiond`` command line: one sub-command per job.

Each sub-command lives in its own module and is imported only when it is
called, so ``fusiond status`` or ``fusiond run`` never pays for torch or
matplotlib.  A module registered here provides ``add_arguments(parser)`` and
``main(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("fusiond.service.cli", "run the fusion daemon"),
    "check-config": ("fusiond.service.check_cli", "validate a daemon config file as `run` would, and exit"),
    "status": ("fusiond.service.status_cli", "print the daemon's health (status socket)"),
    "replay": ("fusiond.replay", "run the fusion core over a recording"),
    "simulate": ("fusiond.sim_cli", "simulate the controllers: stream over UDP or write an MCAP session"),
    "convert": ("fusiond.foxglove_convert", "write a recording with Foxglove's schemas (opens in Foxglove)"),
    "summarize": ("fusiond.recording_cli", "summarise a recording: duration, rates, gaps (--coverage: its motion)"),
    "capture": ("fusiond.capture", "a guided recording: prompts for the motion the coverage still misses"),
    "train": ("fusiond.learn.train", "train OCasLSTM / PCasLSTM on recordings"),
    "evaluate": ("fusiond.learn.evaluate", "Table 1 / Fig. 5 and baselines on the test split"),
    "export": ("fusiond.learn.export", "export trained checkpoints to ONNX"),
    "demo": ("fusiond.demo.cli", "simulated controllers -> daemon -> client, with live figures"),
    "stereo": ("stereo.cli", "the visual controller: calibrate, track markers, send positions"),
    "serial-bridge": ("fusiond.serial_bridge", "forward an inertial controller's serial link to UDP"),
}


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to an option's help when it has a default worth showing.

    Like :class:`argparse.ArgumentDefaultsHelpFormatter`, but silent for a default of None (an
    unset option), for flags (``store_true``, ...) and when the help already says its default
    (e.g. one read from the config dataclass that the option's None stands for).
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (not action.option_strings or action.nargs == 0 or "default" in text
                or action.default is None or action.default is argparse.SUPPRESS):  # flags have nargs 0
            return text
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"


def _top_parser() -> argparse.ArgumentParser:
    width = max(map(len, COMMANDS))
    p = argparse.ArgumentParser(
        prog="fusiond",
        description="Visual-inertial fusion daemon for maglev haptic interaction.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="commands:\n" + "\n".join(f"  {n:<{width}} {h}" for n, (_, h) in COMMANDS.items())
        + "\n\nRun 'fusiond COMMAND --help' for a command's options.",
    )
    p.add_argument("--version", action="store_true", help="print the version and exit")
    p.add_argument("command", nargs="?", help="one of the commands below")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        top = _top_parser()
        ns, _ = top.parse_known_args(argv[:1])
        if ns.version:
            from fusiond import __version__

            print(f"fusiond {__version__}")
            return 0
        if ns.command and ns.command not in COMMANDS:
            top.print_usage(sys.stderr)
            print(f"fusiond: unknown command {ns.command!r}; see 'fusiond --help'", file=sys.stderr)
            return 2
        top.print_help()
        return 0
    name = argv[0]
    module_name, help_text = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"fusiond {name}", description=help_text,
                                     formatter_class=DefaultsHelpFormatter)
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.main(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # the reader went away (`fusiond summarize ... | head`): stop quietly, as a Unix filter does
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # Python's flush at exit would raise again
        return 141  # 128 + SIGPIPE, what a shell reports for a filter killed by the signal


if __name__ == "__main__":
    raise SystemExit(main())
