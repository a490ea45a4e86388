"""``fusiond status``: ask the running daemon for its health over the status socket.

Prints a compact table (``--json``: the raw document).  Exit status 0 when the daemon
answered, 1 when no daemon answers at the socket.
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


def _stylus_rows(styluses) -> list[str]:
    """One line per stylus: state, ticks, the four cases, late fixes placed by rewind, fix ages, drops, re-inits.

    Stereo fixes arrive 20-60 ms after their exposure, so they are almost never "at this tick": they are
    placed in the past by the history rewind and counted there, which the ``late pos/ori`` column shows.
    """
    if not isinstance(styluses, dict) or not styluses:
        return ["styluses: none yet"]
    rows = [f"{'dev':<5}{'state':<18}{'ticks':>8}  {'cases imu/pos/ori/both':<24}{'late pos/ori':<14}"
            f"{'fix age ms imu/dmp/pos':<24}"
            f"{'drops':>6}{'reinit':>7}"]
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
        drops = sum(v for v in (st.get("drops") or {}).values() if isinstance(v, (int, float)))
        rows.append(f"{dev:<5}{state:<18}{_fmt(st.get('ticks')):>8}  {case_txt:<24}{late_txt:<14}{age_txt:<24}"
                    f"{drops:>6}{_fmt(st.get('reinitializations')):>7}")
    return rows


def render(doc: dict) -> str:
    """The human form of a status document: a few lines a lab user reads at a glance."""
    model = doc.get("model") or {}
    sha = str(model.get("sha256") or "")[:12]
    lat = doc.get("tick_latency_us") or {}
    lines = [
        f"fusiond {doc.get('version', '?')} (pid {doc.get('pid', '?')})  state {str(doc.get('state', '?')).upper()}"
        f"  up {_fmt(doc.get('uptime_s'), ' s')}  model {model.get('name') or '-'} {sha}",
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


def main(args: argparse.Namespace) -> int:
    """Print the daemon's status; 1 when it is not running."""
    path = args.socket or default_status_socket(os.environ)
    try:
        doc = query(path)
    except StatusUnavailable as exc:
        print(f"fusiond status: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(doc, indent=2) if args.json else render(doc))
    return 0
