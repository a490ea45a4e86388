"""``fusiond capture``: a guided recording, prompting for the motion the coverage still misses.

Two sources:

* ``--listen HOST:PORT`` (default: the daemon's default ingest address): records the controllers directly, binding the
  UDP ingest address they send to (stop the daemon first, or point the controllers here); every
  datagram is written to ``--out`` as ``fusiond run --record`` would (its exact bytes, the arrival
  time, the sender's ``ts``);
* ``--follow REC.mcap``: a live daemon's recording (``fusiond run --record REC.mcap``), re-read
  every ``--every`` seconds (a growing MCAP reads up to its last complete chunk); ``--out`` is then
  not written, the daemon's file is the recording.

Every ``--every`` seconds the coverage so far (:mod:`fusiond.learn.coverage`) is compared with
the shipped models' training data (or ``--reference DIR``'s sidecars) and the movements still
missing are printed as prompts ("reach far to the left", "tilt 25 deg from vertical and hold",
"stay still 5 s").  The capture stops when the coverage is sufficient (no thin range) or after
``--minutes``; it prints the final coverage table.  Exit 0 when sufficient, 1 when time ran out
first (the recording is kept either way), 2 on a bad argument.
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

from fusiond.learn.coverage import MIN_SECONDS, compare, coverage_of, format_comparison, shipped_coverage

_STREAM_OF = {"Imu": "imu", "Dmp": "dmp", "Pos": "pos"}


class LiveRecording:
    """Datagrams received so far, kept as rows and turned into a :class:`fusiond.recording.Recording` on demand."""

    def __init__(self) -> None:
        self.rows: dict[str, dict[int, list[tuple]]] = {"imu": {}, "dmp": {}, "pos": {}}
        self.count = 0

    def add(self, msg, arrival_us: int) -> str | None:
        import math

        stream = _STREAM_OF.get(type(msg).__name__)
        if stream is None:
            return None
        head = (msg.seq, msg.ts, msg.ts if msg.tx is None else msg.tx, arrival_us, msg.tx is not None)
        if stream == "imu":
            row = head + (msg.a, msg.g)
        elif stream == "dmp":
            row = head + (msg.q,)
        else:
            row = head + ((math.nan,) * 3 if msg.p is None else msg.p, math.nan if msg.e is None else msg.e,
                          -1 if msg.n is None else msg.n)
        self.rows[stream].setdefault(msg.dev, []).append(row)
        self.count += 1
        return stream

    def recording(self):
        from fusiond.recording import _SPECS, Recording, _arrays  # the loader's own row layout

        rec = Recording(path="<live>")
        devs: set[int] = set()
        for stream, per_dev in self.rows.items():
            arrays = {dev: _arrays(r, _SPECS[stream]) for dev, r in sorted(per_dev.items()) if r}
            setattr(rec, stream, arrays)
            devs.update(arrays)
        rec.devs = sorted(devs)
        return rec


def _prompts(cmp: dict, limit: int = 3) -> list[str]:
    """The thin ranges as movements, the most missing first (by the share still to fill)."""
    thin = sorted(cmp["thin"], key=lambda t: t["share"] / max(t["ref_share"], 1e-9))
    out = []
    for t in thin:
        if t["prompt"] not in out:
            out.append(t["prompt"])
    return out[:limit]


def capture(ref: dict, minutes: float, every_s: float = 5.0, listen: str | None = None, out: str | None = None,
            follow: str | None = None, min_seconds: float = MIN_SECONDS, log=print, clock=time.monotonic) -> dict:
    """Run a guided capture; returns ``{"sufficient", "seconds", "datagrams", "comparison", "coverage"}``."""
    deadline = clock() + minutes * 60.0
    next_check = clock() + every_s
    cov = cmp = None
    last_prompts: list[str] = []
    sock = writer = live = None
    if follow is None:
        from fusiond.protocol.codec import decode
        from fusiond.protocol.limits import ProtocolError
        from fusiond.recording import RecordingWriter
        from fusiond.service.config import DEFAULT_INGEST
        from fusiond.validate import parse_hostport

        host, port = parse_hostport(listen or DEFAULT_INGEST)
        sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((host, port))
        sock.settimeout(0.2)
        writer = RecordingWriter(out, {"capture": "fusiond capture", "listen": f"{host}:{port}"}, chunk_size=64 * 1024)
        live = LiveRecording()
        log(f"capture: listening on {host}:{port}, recording to {out}; up to {minutes:g} min")
    else:
        log(f"capture: following {follow}; up to {minutes:g} min")
    try:
        while True:
            now = clock()
            if sock is not None:
                try:
                    data, _ = sock.recvfrom(65536)
                except socket.timeout:
                    data = None
                if data is not None:
                    arrival = time.time_ns() // 1000
                    try:
                        msg = decode(data)
                    except ProtocolError:
                        msg = None
                    stream = live.add(msg, arrival) if msg is not None else None
                    if stream is not None:
                        writer.write(stream, data, arrival, msg.ts)
            else:
                time.sleep(min(0.2, max(0.0, next_check - now)))
            if now < next_check and now < deadline:
                continue
            next_check = now + every_s
            if follow is not None:
                import warnings

                from fusiond.recording import RecordingError, load_recording

                try:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")  # a growing file is truncated by nature
                        rec = load_recording(follow)
                except (RecordingError, OSError):
                    rec = None
            else:
                rec = live.recording()
            if rec is not None and rec.devs:
                cov = coverage_of([rec])
                cmp = compare(cov, ref, min_seconds)
                prompts = _prompts(cmp)
                if cmp["sufficient"]:
                    log(f"[{cov['seconds']:5.0f} s] coverage sufficient: stopping")
                    break
                if prompts != last_prompts:
                    log(f"[{cov['seconds']:5.0f} s] still missing: " + "; ".join(prompts))
                    last_prompts = prompts
            if now >= deadline:
                log(f"capture: {minutes:g} min passed before the coverage was sufficient")
                break
    finally:
        if sock is not None:
            sock.close()
        if writer is not None:
            writer.close()
    return {"sufficient": bool(cmp and cmp["sufficient"]), "seconds": cov["seconds"] if cov else 0.0,
            "datagrams": live.count if live else None, "comparison": cmp, "coverage": cov}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=10.0, help="stop after this long at the latest")
    parser.add_argument("--out", default=None, metavar="REC.mcap", help="the recording to write (with --listen)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--listen", default=None, metavar="HOST:PORT",
                     help="record the controllers directly on this UDP address (default: the daemon's ingest "
                     "address, [ingest] listen's default: stop the daemon first)")
    src.add_argument("--follow", default=None, metavar="REC.mcap",
                     help="follow a live daemon's recording (fusiond run --record REC.mcap) instead")
    parser.add_argument("--every", type=float, default=5.0, help="seconds between coverage checks and prompts")
    parser.add_argument("--reference", default=None, metavar="DIR",
                        help="model directory whose sidecars hold the reference coverage (default: the shipped models/)")
    parser.add_argument("--min-seconds", type=float, default=MIN_SECONDS,
                        help="fewest seconds a range needs to count as covered")


def main(args) -> int:
    if args.minutes <= 0 or args.every <= 0:
        print("fusiond capture: --minutes and --every must be > 0", file=sys.stderr)
        return 2
    if args.follow is None and not args.out:
        print("fusiond capture: --out REC.mcap is needed to record the controllers (or --follow a daemon's "
              "recording)", file=sys.stderr)
        return 2
    ref = shipped_coverage(args.reference)
    if ref is None:
        print("fusiond capture: no reference coverage in the sidecars; write it with "
              "`python tools/shipped_coverage.py --models DIR`", file=sys.stderr)
        return 2
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    res = capture(ref, args.minutes, args.every, listen=args.listen, out=args.out, follow=args.follow,
                  min_seconds=args.min_seconds)
    if res["coverage"] is not None:
        print(format_comparison(res["coverage"], ref, res["comparison"], args.out or args.follow))
    else:
        print("capture: no datagrams received")
    return 0 if res["sufficient"] else 1


__all__ = ["capture", "LiveRecording", "add_arguments", "main"]
