"""``fusiond summarize FILE...``: what is in a recording, per stream and stylus.

For each topic and ``dev``: message count, duration and mean rate (on the
sender's ``ts``), the median sampling interval, the largest time gap and the
gaps above a threshold, sequence-number gaps (missing messages), duplicates
and out-of-order arrivals, nil positions (``pos``), and the datagrams that did
not decode, by reason.  Prints a table, or JSON with ``--json``.

Definitions (all on one stream of one stylus):

* times are the sender ``ts`` (sampling instants), sorted, duplicates removed;
  ``duration_s = (ts_max - ts_min) / 1e6``, ``rate_hz = (K_unique - 1) / duration_s``;
* a time gap is an interval ``ts[i+1] - ts[i]`` above the threshold:
  ``--gap-ms`` if given, else ``--gap-factor`` times the median interval;
* ``seq`` is unwrapped modulo 2**32 in arrival order (a step of more than
  2**31 backwards is a wrap); ``seq_missing = (seq_max - seq_min + 1) - K_unique``,
  ``seq_gaps`` counts the holes, ``largest_seq_gap`` the longest one;
  ``duplicates = K - K_unique``; ``out_of_order`` counts arrivals whose ``seq``
  is below one that arrived before.  Truth records use ``imu_seq``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np

from fusiond.recording import (
    EXIT_BAD_RECORDING,
    STREAMS,
    Recording,
    RecordingError,
    RecordingInfo,
    TruncatedRecordingWarning,
    inspect_recording,
    load_recording,
)

DEFAULT_GAP_FACTOR = 3.0
MAX_LISTED_GAPS = 20


def _unwrap_seq(seq: np.ndarray) -> np.ndarray:
    """Unwrap uint32 sequence numbers given in arrival order.

    step_i = ((s_i - s_{i-1} + 2^31) mod 2^32) - 2^31 ;  u_i = s_0 + sum(step)
    """
    seq = np.asarray(seq, dtype=np.int64)
    if seq.size == 0:
        return seq
    step = (np.diff(seq) + 2**31) % 2**32 - 2**31  # signed step in (-2^31, 2^31]
    return np.concatenate(([seq[0]], seq[0] + np.cumsum(step)))


def stream_summary(
    ts: np.ndarray,
    seq: np.ndarray | None,
    gap_ms: float | None = None,
    gap_factor: float = DEFAULT_GAP_FACTOR,
    max_listed: int = MAX_LISTED_GAPS,
) -> dict[str, Any]:
    """Counts, rate and gaps of one stream of one stylus.

    Parameters
    ----------
    ts : ndarray of int64
        Sampling instants, us, in arrival order.
    seq : ndarray of int64 or None
        Sequence numbers in arrival order (None: no sequence analysis).
    gap_ms : float, optional
        Absolute gap threshold, ms.  Default: ``gap_factor`` x median interval.
    gap_factor : float
        Threshold as a multiple of the median interval when ``gap_ms`` is None.
    max_listed : int
        At most this many gaps listed (the largest ones, in time order).

    Returns
    -------
    dict
        See the module docstring for the definitions.
    """
    ts = np.asarray(ts, dtype=np.int64)
    out: dict[str, Any] = {"count": int(ts.size)}
    uts = np.unique(ts)
    if uts.size:
        out["first_ts_us"] = int(uts[0])
        out["last_ts_us"] = int(uts[-1])
    duration_s = float(uts[-1] - uts[0]) / 1e6 if uts.size > 1 else 0.0
    out["duration_s"] = duration_s
    out["rate_hz"] = (uts.size - 1) / duration_s if duration_s > 0 else None
    d = np.diff(uts) / 1000.0  # ms
    if d.size:
        med = float(np.median(d))
        thr = float(gap_ms) if gap_ms is not None else gap_factor * med
        big = np.flatnonzero(d > thr)
        out["median_interval_ms"] = med
        out["largest_gap_ms"] = float(d.max())
        out["gap_threshold_ms"] = thr
        out["time_gaps"] = int(big.size)
        listed = np.sort(big[np.argsort(d[big], kind="stable")[::-1][:max_listed]])
        out["gaps"] = [{"after_ts_us": int(uts[i]), "gap_ms": float(d[i])} for i in listed]
    else:
        out.update(median_interval_ms=None, largest_gap_ms=None, gap_threshold_ms=gap_ms, time_gaps=0, gaps=[])
    if seq is not None and len(seq):
        u = _unwrap_seq(seq)
        uu = np.unique(u)
        holes = np.diff(uu) - 1
        out["seq_missing"] = int((uu[-1] - uu[0] + 1) - uu.size)
        out["seq_gaps"] = int(np.count_nonzero(holes))
        out["largest_seq_gap"] = int(holes.max()) if holes.size else 0
        out["duplicates"] = int(u.size - uu.size)
        running_max = np.maximum.accumulate(u)
        out["out_of_order"] = int(np.count_nonzero(u[1:] < running_max[:-1]))
    return out


def summarize_recording(
    path: str | os.PathLike,
    gap_ms: float | None = None,
    gap_factor: float = DEFAULT_GAP_FACTOR,
    max_listed: int = MAX_LISTED_GAPS,
    rec: Recording | None = None,
) -> dict[str, Any]:
    """Summary of a whole recording (what ``fusiond summarize --json`` prints).

    Returns
    -------
    dict
        ``path``, ``size_bytes``, ``messages`` (per topic, valid or not),
        ``rejected`` (reason -> count) and ``rejected_by_stream``, ``devs``,
        ``metadata`` (file metadata keys, long values shortened) and
        ``streams``: a list of :func:`stream_summary` dicts with ``stream``,
        ``dev`` and, for ``pos``, ``nil`` (fixes without a position), and
        ``arrival_span_s`` (first to last arrival).
    """
    path = os.fspath(path)
    rec = rec if rec is not None else load_recording(path)
    streams = []
    for stream in STREAMS:
        for dev, arr in getattr(rec, stream).items():
            seq = arr["imu_seq"] if stream == "truth" else arr["seq"]
            s = {"stream": stream, "dev": int(dev)}
            s.update(stream_summary(arr["ts"], seq, gap_ms, gap_factor, max_listed))
            if "arrival" in arr and arr["arrival"].size:
                s["arrival_span_s"] = float(arr["arrival"].max() - arr["arrival"].min()) / 1e6
            if stream == "pos":
                s["nil"] = int(np.count_nonzero(np.isnan(arr["p"][:, 0])))
            streams.append(s)
    meta = {k: (v if len(v) <= 80 else v[:77] + "...") for k, v in rec.metadata.items()}
    return {
        "path": path,
        "size_bytes": os.path.getsize(path),
        "messages": dict(rec.counts),
        "rejected": dict(rec.rejected),
        "rejected_by_stream": dict(rec.rejected_by_stream),
        "devs": list(rec.devs),
        "metadata": meta,
        "streams": streams,
    }


def _fmt(x: Any, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def format_summary(summary: dict[str, Any], list_gaps: int = 0) -> str:
    """The readable table of one :func:`summarize_recording` result."""
    lines = []
    total = sum(summary["messages"].values())
    rej = summary["rejected"]
    rej_s = ", ".join(f"{k} {v}" for k, v in sorted(rej.items())) if rej else "none"
    lines.append(f"{summary['path']}  {summary['size_bytes'] / 1024:.1f} KiB  {total} messages  devs {summary['devs']}")
    lines.append(f"rejected: {rej_s}")
    cut = summary.get("truncated")
    if cut:
        lines.append(f"truncated at byte {cut['cut_at_byte']}: {cut['recovered_messages']} messages recovered, "
                     "summarised below")
    for key in ("source", "seed", "fusiond_version"):
        if key in summary["metadata"]:
            lines.append(f"{key}: {summary['metadata'][key]}")
    header = (
        f"{'stream':<6} {'dev':>3} {'count':>7} {'dur_s':>8} {'rate_hz':>8} {'med_ms':>7} {'maxgap_ms':>9} "
        f"{'gaps':>5} {'>thr_ms':>7} {'seq_miss':>8} {'seq_gaps':>8} {'dup':>4} {'ooo':>4} {'nil':>4}"
    )
    lines.append(header)
    lines.append("-" * len(header))
    for s in summary["streams"]:
        lines.append(
            f"{s['stream']:<6} {s['dev']:>3} {s['count']:>7} {s['duration_s']:>8.3f} {_fmt(s['rate_hz'], '8.2f'):>8} "
            f"{_fmt(s['median_interval_ms'], '7.2f'):>7} {_fmt(s['largest_gap_ms'], '9.2f'):>9} {s['time_gaps']:>5} "
            f"{_fmt(s['gap_threshold_ms'], '7.1f'):>7} {_fmt(s.get('seq_missing'), 'd'):>8} "
            f"{_fmt(s.get('seq_gaps'), 'd'):>8} {_fmt(s.get('duplicates'), 'd'):>4} "
            f"{_fmt(s.get('out_of_order'), 'd'):>4} {_fmt(s.get('nil'), 'd'):>4}"
        )
        if list_gaps:
            for g in s["gaps"][:list_gaps]:
                lines.append(f"{'':>11} gap {g['gap_ms']:.2f} ms after ts {g['after_ts_us']}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------
# the gate of every command that reads a recording


def open_recording(path: str | os.PathLike, command: str) -> RecordingInfo | None:
    """Check a recording for a command; print why it cannot be read, or how much of a cut one is left.

    Every command that reads recordings (``replay``, ``summarize``, ...) calls this first, so
    the same file gets the same message (after ``fusiond COMMAND:``) and the same exit status,
    :data:`fusiond.recording.EXIT_BAD_RECORDING`, from each.

    Parameters
    ----------
    path : str or os.PathLike
        The recording.
    command : str
        The sub-command, for the message prefix (``"replay"``).

    Returns
    -------
    RecordingInfo or None
        None when the file cannot be read (the reason is printed on stderr).  For a
        truncated file, one line on stderr says what was recovered and where the file is cut.
    """
    try:
        info = inspect_recording(path)
    except RecordingError as exc:  # its message names the file
        print(f"fusiond {command}: {exc}", file=sys.stderr)
        return None
    note = info.truncation_note()
    if note:
        print(f"fusiond {command}: {note}", file=sys.stderr)
    return info


@contextlib.contextmanager
def truncation_as_lines(command: str, reported: set[str] | None = None) -> Iterator[None]:
    """Show each :class:`TruncatedRecordingWarning` raised inside as one ``fusiond COMMAND:`` line, once per file.

    Files in ``reported`` (their paths), already described by :func:`open_recording`, are not
    repeated.  Other warnings are shown as usual.
    """
    seen = set(reported or ())
    with warnings.catch_warnings():
        warnings.simplefilter("always", TruncatedRecordingWarning)
        shown = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):
            if not issubclass(category, TruncatedRecordingWarning):
                return shown(message, category, filename, lineno, file, line)
            text = str(message)
            key = text.split(": ", 1)[0]  # the message starts with the file's path
            if key not in seen:
                seen.add(key)
                print(f"fusiond {command}: {text}", file=sys.stderr)

        warnings.showwarning = show
        yield


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``fusiond summarize``."""
    parser.add_argument("files", nargs="+", metavar="FILE", help="MCAP recordings")
    parser.add_argument("--json", action="store_true", help="print one JSON document (a list, one entry per file)")
    parser.add_argument("--gap-ms", type=float, default=None, help="time-gap threshold in ms (default: --gap-factor x median interval)")
    parser.add_argument("--gap-factor", type=float, default=DEFAULT_GAP_FACTOR, help=f"gap threshold as a multiple of the median interval (default {DEFAULT_GAP_FACTOR:g})")
    parser.add_argument("--list-gaps", type=int, default=0, metavar="N", help="list up to N time gaps per stream in the table")
    parser.add_argument("--coverage", action="store_true",
                        help="what the motion of the files (pooled) covers, against what the shipped models trained "
                        "on; warns where a range is thinly covered and says what to record more of")
    parser.add_argument("--reference", default=None, metavar="DIR",
                        help="--coverage: the model directory whose sidecars hold the reference coverage "
                        "(default: the shipped models/)")
    parser.add_argument("--min-seconds", type=float, default=None,
                        help="--coverage: fewest seconds a range needs (default 3)")


def main(args: argparse.Namespace) -> int:
    """Summarise each file; exit 2 (:data:`~fusiond.recording.EXIT_BAD_RECORDING`) if any could not be read.

    The other files are still printed.  A truncated file is summarised from what it holds
    before the cut, after one line on stderr that says so.
    """
    if args.gap_ms is not None and args.gap_ms <= 0:
        print("fusiond summarize: --gap-ms must be > 0", file=sys.stderr)
        return 2
    if args.gap_factor <= 0:
        print("fusiond summarize: --gap-factor must be > 0", file=sys.stderr)
        return 2
    if getattr(args, "coverage", False):
        return coverage_main(args)
    status = 0
    docs = []
    printed = 0
    for path in args.files:
        info = open_recording(path, "summarize")
        if info is None:
            status = EXIT_BAD_RECORDING
            continue
        try:
            with truncation_as_lines("summarize", {info.path}):
                summary = summarize_recording(path, args.gap_ms, args.gap_factor)
        except RecordingError as exc:  # its message names the file
            print(f"fusiond summarize: {exc}", file=sys.stderr)
            status = EXIT_BAD_RECORDING
            continue
        except OSError as exc:
            print(f"fusiond summarize: {path}: {exc.strerror or exc}", file=sys.stderr)
            status = EXIT_BAD_RECORDING
            continue
        summary["truncated"] = None if not info.truncated else {
            "cut_at_byte": info.cut_at_byte, "recovered_messages": info.messages,
            "recovered_sensor_datagrams": info.sensor_datagrams}
        if args.json:
            docs.append(summary)
        else:
            if printed:
                print()
            print(format_summary(summary, args.list_gaps))
            printed += 1
    if args.json:
        json.dump(docs, sys.stdout, indent=2)
        print()
    return status


def coverage_main(args: argparse.Namespace) -> int:
    """``fusiond summarize --coverage FILE...``: exit 0 (thin ranges are warnings; ``--json`` has
    ``comparison.sufficient``), 2 on an unreadable file or no reference."""
    from fusiond.learn.coverage import MIN_SECONDS, compare, coverage_of, format_comparison, shipped_coverage

    recs = []
    for path in args.files:
        info = open_recording(path, "summarize")
        if info is None:
            return EXIT_BAD_RECORDING
        try:
            with truncation_as_lines("summarize", {info.path}):
                recs.append(load_recording(path))
        except (RecordingError, OSError) as exc:
            print(f"fusiond summarize: {path}: {exc}", file=sys.stderr)
            return EXIT_BAD_RECORDING
    ref = shipped_coverage(args.reference)
    if ref is None:
        print(f"fusiond summarize: no reference coverage in the sidecars of {args.reference or 'models/'}; "
              "write it with `python tools/shipped_coverage.py --models DIR`", file=sys.stderr)
        return 2
    cov = coverage_of(recs)
    cmp = compare(cov, ref, MIN_SECONDS if args.min_seconds is None else args.min_seconds)
    if args.json:
        json.dump({"coverage": cov, "comparison": cmp}, sys.stdout, indent=2)
        print()
    else:
        print(format_comparison(cov, ref, cmp, ", ".join(os.path.basename(f) for f in args.files)))
    return 0
