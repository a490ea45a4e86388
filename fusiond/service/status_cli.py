"""``fusiond status``: ask the running daemon for its health over the status socket.

Prints a compact table (``--json``: the raw document; ``--explain``: the table, then one line
per figure saying what it means and what to do when it is bad).  Exit status 0 when the daemon
answered, 1 when no daemon answers at the socket (``--explain`` still prints the explanations).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys

from fusiond.service.config import default_status_socket

TIMEOUT_S = 2.0


class StatusUnavailable(RuntimeError):
    """No daemon answered at the status socket (the message says why and what to do)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``fusiond status``."""
    parser.add_argument("--socket", metavar="PATH",
                        help="status socket (default $RUNTIME_DIRECTORY/status.sock, else /run/fusiond/status.sock)")
    parser.add_argument("--json", action="store_true", help="print the status document as JSON")
    parser.add_argument("--explain", action="store_true",
                        help="after the table, one line per figure: what it means and what to do when it is bad")


def query(path: str, timeout_s: float = TIMEOUT_S) -> dict:
    """Connect to the status socket, read the JSON document until the daemon closes.

    Raises
    ------
    StatusUnavailable
        When nothing listens there, access is denied, or the answer is not JSON.
    """
    hint = "is the daemon running? start it with 'fusiond run' or 'systemctl start fusiond'"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout_s)
    try:
        try:
            s.connect(path)
        except FileNotFoundError:
            raise StatusUnavailable(f"no status socket at {path}: {hint}") from None
        except ConnectionRefusedError:
            raise StatusUnavailable(f"nothing answers at {path} (a stale socket?): {hint}") from None
        except PermissionError:
            raise StatusUnavailable(f"permission denied on {path}: run as a member of the daemon's group") from None
        except OSError as exc:
            raise StatusUnavailable(f"cannot connect to {path}: {exc.strerror or exc}") from None
        chunks = []
        try:
            while True:
                b = s.recv(65536)
                if not b:
                    break
                chunks.append(b)
        except socket.timeout:
            raise StatusUnavailable(f"the daemon at {path} did not answer within {timeout_s:g} s") from None
    finally:
        s.close()
    try:
        doc = json.loads(b"".join(chunks))
    except ValueError:
        raise StatusUnavailable(f"{path} answered something that is not a JSON status document") from None
    if not isinstance(doc, dict):
        raise StatusUnavailable(f"{path} answered a JSON {type(doc).__name__}, not a status document")
    return doc


def _fmt(x, unit: str = "") -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.1f}{unit}"
    return f"{x}{unit}"


def _counts(d: dict | None) -> str:
    nz = [(k, v) for k, v in (d or {}).items() if v]
    return ", ".join(f"{k} {v}" for k, v in sorted(nz, key=lambda kv: -kv[1])) or "none"


# drops counters: (label, really dropped?) -- bridged samples, time fix-ups and occluded frames are not losses
DROP_LABELS = {
    "imu_duplicate": ("IMU duplicates", True),
    "imu_out_of_order": ("IMU late, out of order", True),
    "imu_missing": ("IMU samples lost on the way", True),
    "dmp_duplicate": ("DMP duplicates", True),
    "pos_duplicate": ("stereo duplicates", True),
    "fix_too_old": ("fixes older than the history", True),
    "fix_too_far_ahead": ("fixes too far ahead", True),
    "imu_bridged": ("IMU gaps bridged by interpolation", False),
    "imu_time_fixups": ("IMU times replaced by the expected time", False),
    "pos_nil": ("stereo frames without the marker (occluded)", False),
}


def _drops(st: dict) -> tuple[int, str]:
    """The total of what was really dropped, and every non-zero counter named (dropped first)."""
    d = {k: v for k, v in (st.get("drops") or {}).items() if isinstance(v, (int, float))}
    total = sum(v for k, v in d.items() if DROP_LABELS.get(k, (k, True))[1])
    parts = []
    for really in (True, False):
        items = [(k, v) for k, v in d.items() if v and DROP_LABELS.get(k, (k, True))[1] == really]
        if items:
            txt = ", ".join(f"{DROP_LABELS.get(k, (k,))[0]} {v}" for k, v in sorted(items, key=lambda kv: -kv[1]))
            parts.append(("dropped: " if really else "not dropped: ") + txt)
    return total, "; ".join(parts)


def _stylus_rows(styluses) -> list[str]:
    """One line per stylus: state, ticks, the four cases, late fixes among them, fix ages, drops, re-inits, restarts.

    ``cases`` counts the published poses by the fix flags they carry.  Stereo fixes arrive
    20-60 ms after their exposure, so they take effect by the history rewind: such a late fix
    is in the cases at the pose that followed it, and also counted in ``late pos/ori``.  Below
    the table, a line per stylus names its drops (and what is counted beside them).
    """
    if not isinstance(styluses, dict) or not styluses:
        return ["styluses: none yet"]
    rows = [f"{'dev':<5}{'state':<26}{'ticks':>8}  {'cases imu/pos/ori/both':<24}{'late pos/ori':<14}"
            f"{'fix age ms imu/dmp/pos':<24}"
            f"{'drops':>6}{'reinit':>7}{'restarts':>9}"]
    notes = []
    for dev, st in sorted(styluses.items(), key=lambda kv: str(kv[0])):
        if not isinstance(st, dict):
            rows.append(f"{dev:<5}{st}")
            continue
        state = str(st.get("state", "?"))
        if st.get("degraded"):
            state += "(" + ",".join(map(str, st["degraded"])) + ")"
        cases = st.get("cases") or {}
        case_txt = "/".join(_fmt(cases.get(k)) for k in ("imu_only", "pos_fix", "ori_fix", "both"))
        rw = st.get("rewinds") or {}
        late_txt = "/".join(_fmt(rw.get(k)) for k in ("pos", "ori"))
        ages = st.get("last_fix_age_ms") or {}
        age_txt = "/".join(_fmt(None if ages.get(k) is None else round(ages[k])) for k in ("imu", "dmp", "pos"))
        drops, named = _drops(st)
        rs = st.get("restarts")
        rs_txt = "-" if not isinstance(rs, dict) else str(sum(v for v in rs.values() if isinstance(v, int)))
        rows.append(f"{dev:<5}{state:<26}{_fmt(st.get('ticks')):>8}  {case_txt:<24}{late_txt:<14}{age_txt:<24}"
                    f"{drops:>6}{_fmt(st.get('reinitializations')):>7}{rs_txt:>9}")
        if named:
            notes.append(f"  dev {dev} {named}")
        if isinstance(rs, dict) and any(rs.values()):
            notes.append(f"  dev {dev} controller restarts: " + ", ".join(f"{k} {v}" for k, v in rs.items() if v))
    rows.append("  (cases: published poses by the fix flags they carry; a late fix counts at the pose it "
                "reached, and under late)")
    return rows + notes


def render(doc: dict) -> str:
    """The human form of a status document: a few lines a lab user reads at a glance."""
    model = doc.get("model") or {}
    sha = str(model.get("sha256") or "")[:12]
    lat = doc.get("tick_latency_us") or {}
    reason = doc.get("state_reason")
    lines = [
        f"fusiond {doc.get('version', '?')} (pid {doc.get('pid', '?')})  state {str(doc.get('state', '?')).upper()}"
        + (f" ({reason})" if reason else "")
        + f"  up {_fmt(doc.get('uptime_s'), ' s')}  model {model.get('name') or '-'} {sha}",
        f"ticks {doc.get('ticks', 0)}  published {doc.get('published', 0)}  subscribers {doc.get('subscribers', 0)}"
        f"  tick latency p50 {_fmt(lat.get('p50'))} / p99 {_fmt(lat.get('p99'))} / max {_fmt(lat.get('max'))} us",
        f"{'source':<7}{'packets':>10}{'rate Hz':>10}{'last ms':>10}",
    ]
    for name, src in (doc.get("sources") or {}).items():
        lines.append(f"{name:<7}{_fmt(src.get('packets')):>10}{_fmt(src.get('rate_hz')):>10}"
                     f"{_fmt(src.get('last_age_ms')):>10}")
    lines += _stylus_rows(doc.get("styluses"))
    lines.append(f"rejected: {_counts(doc.get('rejected'))}")
    for w in doc.get("warnings") or ():
        lines.append(f"WARNING: {w}")
    ov = doc.get("overload") or {}
    if ov.get("merged_imu"):
        lines.append(f"overload: {ov.get('merged_imu')} IMU samples merged in {ov.get('events')} wakeups "
                     f"(largest backlog {ov.get('backlog_max')} datagrams): {ov.get('reason')}")
    if any((doc.get("send_errors") or {}).values()):
        lines.append(f"send errors: {_counts(doc.get('send_errors'))}")
    rec = doc.get("record")
    if rec:
        lines.append(f"recording: {rec.get('path')} ({rec.get('written')} written, {rec.get('errors')} errors)")
    return "\n".join(lines)


# one line per figure of the table: (name, what it means, what to do when it is bad)
EXPLAIN = (
    ("state", "TRACKING: every stylus tracks; INITIALIZING: a stylus waits for its first IMU samples, DMP "
     "orientation and stereo fix; DEGRADED: a stream is missing or stale (the reason is in brackets)",
     "check the named stream's controller and cable; 'no sensor data' means every sender stopped"),
    ("up / model", "seconds since start; the model set (the default filter: 'filter' and a digest of its settings)",
     "a model that is not the one you trained: fix [model] dir in the config and restart"),
    ("ticks / published", "IMU samples processed; poses sent to subscribers",
     "published far below ticks: nobody subscribed, or send errors (see below)"),
    ("subscribers", "live leases plus static destinations", "0 while a client runs: it does not renew its sub"),
    ("tick latency", "processing time per IMU datagram, p50 / p99 / max, us",
     "p99 above a few ms: the machine is loaded; see overload, move other work off its cores"),
    ("source packets / rate Hz / last ms", "datagrams per stream, their rate over the last second, the newest's age",
     "a rate off its nominal (imu 200, dmp 100, pos 20 Hz) or a large last ms: that sender or its link"),
    ("stylus state", "tracking, initializing, or degraded(reasons: vision / dmp / imu = no such data lately)",
     "degraded(vision): marker occluded or camera stopped; (dmp) or (imu): the inertial controller"),
    ("ticks (stylus)", "IMU samples this stylus's tracker processed", "not growing: its IMU stream stopped"),
    ("cases imu/pos/ori/both", "published poses by the fix flags they carry: none, a stereo fix, a DMP fix, both "
     "took effect since the previous pose (late fixes count where they took effect)",
     "pos/both far below 20 per second: stereo fixes are lost, occluded or gated (see drops)"),
    ("late pos/ori", "fixes placed at their past sample instant by the history rewind (inside the cases)",
     "informational: nearly every stereo fix is late (20-60 ms)"),
    ("fix age ms imu/dmp/pos", "now minus the newest sample instant per stream on the daemon clock, ms",
     "imu above ~20, dmp above ~50 or pos above ~150 while streaming: that sender lags or its clock is off"),
    ("drops", "samples and fixes really lost (duplicates, late or missing IMU samples, fixes too old); the line "
     "below the table names each, and what is counted beside them (bridged gaps, occluded frames)",
     "growing imu_missing: packet loss on the LAN (raise [ingest] rcvbuf_bytes, check the link)"),
    ("reinit", "times a stylus's track started over (IMU gap, stopped stream, controller restart)",
     "growing without reboots: IMU gaps longer than max_bridge_samples; check the link"),
    ("restarts", "controller restarts detected (its seq started again), per stylus, named below the table",
     "unexpected restarts: the controller is rebooting (power, watchdog): check it"),
    ("rejected", "ingest datagrams refused, per reason (malformed, out of range, not allowed)",
     "not_allowed: add the sender to [ingest.allow]; others: the sender's firmware or version"),
    ("overload", "IMU samples merged because the core fell behind", "free CPU, or lower the IMU rate"),
    ("send errors", "pose datagrams the kernel refused, per reason", "a subscriber went away or the network is down"),
)


def explain(doc: dict | None = None) -> str:
    """One line per figure: its name, what it means, what to do when it is bad."""
    width = max(len(n) for n, _, _ in EXPLAIN)
    return "\n".join(f"{n:<{width}}  {what}. When bad: {todo}." for n, what, todo in EXPLAIN)


def main(args: argparse.Namespace) -> int:
    """Print the daemon's status; 1 when it is not running."""
    path = args.socket or default_status_socket(os.environ)
    want_explain = getattr(args, "explain", False)
    try:
        doc = query(path)
    except StatusUnavailable as exc:
        print(f"fusiond status: {exc}", file=sys.stderr)
        if want_explain:
            print(explain())
        return 1
    print(json.dumps(doc, indent=2) if args.json else render(doc))
    if want_explain:
        print("\n" + explain(doc))
    return 0
