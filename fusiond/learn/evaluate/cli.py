"""``fusiond evaluate``'s command line: options, the full run, ``--report-only``."""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path


from fusiond.learn.windows import POS_LABELS
from fusiond.learn.evaluate.config import ProtocolConfig, quick_config
from fusiond.learn.evaluate.figures import make_figures
from fusiond.learn.evaluate.report import _jsonable, capped_models, target_checks, write_report
from fusiond.learn.evaluate.run import run_protocol


DEFAULT_OUT = "out/RESULTS.md"  # a run writes into docs/ only when --out says so


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``fusiond evaluate``; the defaults shown are :class:`ProtocolConfig`'s and :func:`quick_config`'s."""
    full, quick = ProtocolConfig(), quick_config()

    def both(key: str) -> str:
        def fmt(v):
            return " ".join(map(str, v)) if isinstance(v, tuple) else f"{v:g}"

        return f"default {fmt(getattr(full, key))}; {fmt(getattr(quick, key))} with --quick"

    parser.add_argument("--out", default=DEFAULT_OUT,
                        help=f"Markdown report to write (default {DEFAULT_OUT}, gitignored; the shipped report: "
                             "--out docs/RESULTS.md)")
    parser.add_argument("--figures", default=None, help="directory of the PNGs (default: figures/ beside --out)")
    parser.add_argument("--data", nargs="+", default=None, metavar="REC.mcap",
                        help="recordings to evaluate on instead of simulating sessions")
    parser.add_argument("--workdir", default=None, help="keep the simulated sessions here (default: a temp dir)")
    parser.add_argument("--quick", action="store_true", help="small data, one epoch, ratios 2 and 10 (< 2 min)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help=f"simulator seeds, one session each ({both('seeds')})")
    parser.add_argument("--duration", type=float, default=None,
                        help=f"seconds per simulated session ({both('duration_s')})")
    parser.add_argument("--ratios", type=int, nargs="+", default=None,
                        help=f"OCasLSTM ratios, Table 1 ({both('ratios')})")
    parser.add_argument("--threads", type=int, default=full.threads, help="torch threads (see ProtocolConfig.threads)")
    parser.add_argument("--dmp-lag", choices=("none", "estimate"), default="none",
                        help="orientation labels at the DMP's stamps (none, the paper's) or with each device's "
                             "estimated lag taken off them (estimate)")
    parser.add_argument("--pos-spline", choices=POS_LABELS, default="cubic",
                        help="position labels: interpolating cubic spline (the paper's), GCV smoothing spline, "
                             "or the Kalman smoother over the IMU, DMP and fixes (kalman)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--report-only", default=None, metavar="RESULTS.json",
                        help="rewrite the Markdown from a saved results.json (figures already in --figures)")


def _report_only(args) -> int:
    """Rewrite the report from a results.json of an earlier run, with the PNGs beside it."""
    src = Path(args.report_only)
    if not src.is_file():
        print(f"fusiond evaluate: {src} does not exist (run `fusiond evaluate` first)", file=sys.stderr)
        return 2
    res = json.loads(src.read_text())
    for part in ("orientation", "position"):
        res[part] = {k: _nan_back(v) for k, v in res[part].items()}
    out = Path(args.out)
    figdir = Path(args.figures) if args.figures else src.parent
    names = {"table1": "table1_orientation_mae.png", "fig5": "fig5_position_units.png"}
    names.update({f"fig4_n{n}": f"fig4_orientation_n{n}.png" for n in res["orientation"]})
    figs = {k: str(figdir / v) for k, v in names.items() if (figdir / v).is_file()}
    write_report(res, out, figs, res.get("command", "fusiond evaluate"))
    print(f"report: {out} (from {src})")
    return 0


def _nan_back(x):
    """JSON null -> NaN inside the metric lists."""
    if isinstance(x, dict):
        return {k: _nan_back(v) for k, v in x.items()}
    if isinstance(x, list):
        return [math.nan if v is None else _nan_back(v) for v in x]
    return x


def main(args) -> int:
    if args.report_only:
        return _report_only(args)
    t0 = time.monotonic()
    kw = {"threads": args.threads, "dmp_lag": None if args.dmp_lag == "none" else args.dmp_lag,
          "pos_spline": args.pos_spline}
    if args.seeds:
        kw["seeds"] = tuple(args.seeds)
    if args.duration:
        kw["duration_s"] = args.duration
    if args.ratios:
        kw["ratios"] = tuple(args.ratios)
    try:
        cfg = quick_config(**kw) if args.quick else ProtocolConfig(**kw)
    except ValueError as exc:
        print(f"fusiond evaluate: {exc}", file=sys.stderr)
        return 2
    from fusiond.recording import EXIT_BAD_RECORDING
    from fusiond.recording_cli import open_recording, truncation_as_lines

    infos = [open_recording(p, "evaluate") for p in args.data or ()]  # the gate of every recording command
    if any(i is None for i in infos):
        return EXIT_BAD_RECORDING
    with truncation_as_lines("evaluate", {i.path for i in infos}):
        res = run_protocol(cfg, data=args.data, workdir=args.workdir, progress=not args.no_progress)
    out = Path(args.out)
    figdir = Path(args.figures) if args.figures else out.parent / "figures"
    out.parent.mkdir(parents=True, exist_ok=True)  # the default out/ may not exist yet
    figs = make_figures(res, figdir)
    res["timings"]["total"] = time.monotonic() - t0
    command = "fusiond evaluate " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 1 \
        and sys.argv[1] == "evaluate" else "fusiond evaluate" + (" --quick" if args.quick else "")
    res["command"] = command.strip()
    write_report(res, out, figs, res["command"])
    (figdir / "results.json").write_text(json.dumps(_jsonable(res), indent=1, sort_keys=True) + "\n")
    print(f"report: {out}  figures: {figdir}  ({res['timings']['total']:.0f} s)")
    for c in target_checks(res):
        print(f"  [{'met' if c['met'] else 'MISSED'}] {c['what']}: {c['measured']:.4g}")
    capped = capped_models(res)
    if capped:
        print(f"WARNING: the wall-clock safety cap cut short {', '.join(capped)}: not reproducible", file=sys.stderr)
    return 0
