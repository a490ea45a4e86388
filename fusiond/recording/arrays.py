"""A recording decoded into numpy arrays per stream and stylus (:func:`load_recording`), truth records included
(:func:`decode_truth`)."""

from __future__ import annotations

import math
import os
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from fusiond.protocol.codec import decode
from fusiond.protocol.limits import DEFAULT_LIMITS, PROTOCOL_VERSION, Limits, ProtocolError
from fusiond.recording.format import LOADER_REASONS, STREAMS, _INT64_MAX, _TYPE_OF_STREAM
from fusiond.recording.reader import read_datagrams, read_metadata


@dataclass
class Recording:
    """A recording decoded into numpy arrays, per stream and stylus.

    Every array is in file (= arrival) order: duplicates and out-of-order
    datagrams are kept as they arrived (sort by ``ts`` or ``seq`` if needed).
    Integer times are int64 microseconds; vectors are float64.

    Attributes
    ----------
    imu : dict of int to dict
        ``imu[dev]``: ``seq, ts, tx, arrival`` (int64 [K]), ``has_tx`` (bool
        [K]), ``a`` (float64 [K, 3], m/s^2), ``g`` (float64 [K, 3], rad/s).
        Where a message has no ``tx``, ``tx`` holds its ``ts``.
    dmp : dict of int to dict
        ``dmp[dev]``: ``seq, ts, tx, arrival, has_tx``, ``q`` (float64 [K, 4], wxyz).
    pos : dict of int to dict
        ``pos[dev]``: ``seq, ts, tx, arrival, has_tx``, ``p`` (float64 [K, 3] mm,
        NaN rows where the markers were not seen), ``e`` (float64 [K] px, NaN
        when absent), ``n`` (int64 [K], -1 when absent).
    truth : dict of int to dict
        ``truth[dev]``: ``ts, imu_seq`` (int64 [K]), ``p`` [K, 3] mm, ``q`` [K, 4],
        ``v`` [K, 3] mm/s, ``w`` [K, 3] rad/s body.
    pose : dict of int to dict
        ``pose[dev]``: ``seq, ts, imu_seq, arrival, lat`` (int64), ``m`` (int64),
        ``p`` [K, 3], ``q`` [K, 4], ``ypr`` [K, 3] deg.
    metadata : dict of str to str
        File metadata (:func:`read_metadata`).
    rejected : dict of str to int
        Datagrams that did not decode, by reason (protocol reasons and
        :data:`LOADER_REASONS`).
    devs : list of int
        Styluses seen in any stream, sorted.
    rejected_by_stream : dict of str to dict of str to int
        The same counts split by topic.
    counts : dict of str to int
        Messages per topic in the file (valid or not).
    path : str
        The file read.
    """

    imu: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    dmp: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    pos: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    truth: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    pose: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    metadata: dict[str, str] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    rejected_by_stream: dict[str, dict[str, int]] = field(default_factory=dict)
    devs: list[int] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    path: str = ""


_MISSING = object()


def _truth_num(x: Any, key: str) -> float:
    if type(x) is float:
        if x - x != 0.0:
            raise ProtocolError("non_finite", key)
        return x
    if type(x) is int:
        return float(x)
    raise ProtocolError("bad_type", f"{key} must hold numbers")


def _truth_vec(d: dict, key: str, n: int, value: Any = _MISSING) -> tuple:
    x = d.get(key, _MISSING) if value is _MISSING else value
    if x is _MISSING:
        raise ProtocolError("missing_key", key)
    if type(x) is not tuple or len(x) != n:
        raise ProtocolError("bad_type", f"{key} must be an array of {n} numbers")
    return tuple(_truth_num(c, key) for c in x)


def _truth_int(d: dict, key: str) -> int:
    x = d.get(key, _MISSING)
    if x is _MISSING:
        raise ProtocolError("missing_key", key)
    if type(x) is not int:
        raise ProtocolError("bad_type", f"{key} must be an integer")
    return x


def decode_truth(data: bytes) -> dict[str, Any]:
    """Parse one truth record (see the module docstring).

    Returns
    -------
    dict
        ``dev, ts, imu_seq`` (int), ``p, q, v, w`` (tuples of float).

    Raises
    ------
    ProtocolError
        With a reason of :data:`fusiond.protocol.limits.REASONS`.
    """
    try:
        d = msgpack.unpackb(data, raw=False, use_list=False, strict_map_key=False)
    except Exception as exc:
        raise ProtocolError("bad_msgpack", type(exc).__name__) from None
    if type(d) is not dict:
        raise ProtocolError("not_a_map", type(d).__name__)
    ver = d.get("v")
    if type(ver) is int and ver != PROTOCOL_VERSION:
        raise ProtocolError("bad_version", f"v={ver}")
    t = d.get("t", _MISSING)
    if t is _MISSING:
        raise ProtocolError("missing_key", "t")
    if t != "truth":
        raise ProtocolError("unknown_type", repr(t)[:40])
    dev = _truth_int(d, "dev")
    if dev < 0 or dev > 255:
        raise ProtocolError("out_of_range", f"dev={dev}")
    ts = _truth_int(d, "ts")
    imu_seq = _truth_int(d, "imu_seq")
    vel = d.get("vel", _MISSING)
    if vel is _MISSING and type(ver) is tuple:
        vel = ver
    return {
        "dev": dev,
        "ts": ts,
        "imu_seq": imu_seq,
        "p": _truth_vec(d, "p", 3),
        "q": _truth_vec(d, "q", 4),
        "v": _truth_vec(d, "vel", 3, vel),
        "w": _truth_vec(d, "w", 3),
    }


def _fits(*xs: int | None) -> bool:
    for x in xs:
        if x is not None and (x > _INT64_MAX or x < -_INT64_MAX - 1):
            return False
    return True


def _arrays(rows: list[tuple], spec: tuple[tuple[str, Any, tuple], ...]) -> dict[str, np.ndarray]:
    cols = list(zip(*rows)) if rows else [() for _ in spec]
    out = {}
    for (name, dtype, shape), col in zip(spec, cols):
        out[name] = np.array(col, dtype=dtype).reshape((len(rows),) + shape)
    return out


_SENSOR_HEAD = (("seq", np.int64, ()), ("ts", np.int64, ()), ("tx", np.int64, ()), ("arrival", np.int64, ()), ("has_tx", bool, ()))
_SPECS = {
    "imu": _SENSOR_HEAD + (("a", np.float64, (3,)), ("g", np.float64, (3,))),
    "dmp": _SENSOR_HEAD + (("q", np.float64, (4,)),),
    "pos": _SENSOR_HEAD + (("p", np.float64, (3,)), ("e", np.float64, ()), ("n", np.int64, ())),
    "truth": (
        ("ts", np.int64, ()),
        ("imu_seq", np.int64, ()),
        ("p", np.float64, (3,)),
        ("q", np.float64, (4,)),
        ("v", np.float64, (3,)),
        ("w", np.float64, (3,)),
    ),
    "pose": (
        ("seq", np.int64, ()),
        ("ts", np.int64, ()),
        ("imu_seq", np.int64, ()),
        ("arrival", np.int64, ()),
        ("lat", np.int64, ()),
        ("m", np.int64, ()),
        ("p", np.float64, (3,)),
        ("q", np.float64, (4,)),
        ("ypr", np.float64, (3,)),
    ),
}
_NAN3 = (math.nan, math.nan, math.nan)


def load_recording(path: str | os.PathLike, limits: Limits = DEFAULT_LIMITS) -> Recording:
    """Decode a recording into per-stream, per-stylus numpy arrays.

    Every datagram goes through :func:`fusiond.protocol.codec.decode` (truth through
    :func:`decode_truth`); one that does not decode, or that is a valid message
    of another type than its topic, is skipped and counted in
    ``Recording.rejected`` under its reason.

    Parameters
    ----------
    path : str or os.PathLike
        MCAP recording.
    limits : Limits
        Physical ranges for :func:`fusiond.protocol.codec.decode`.

    Returns
    -------
    Recording
    """
    path = os.fspath(path)
    rows: dict[str, dict[int, list[tuple]]] = {s: {} for s in STREAMS}
    rejected: dict[str, Counter[str]] = defaultdict(Counter)
    counts: Counter[str] = Counter()
    for dg in read_datagrams(path):
        stream = dg.stream
        counts[stream] += 1
        bad = rejected[stream]
        if stream not in rows:
            bad["unknown_stream"] += 1
            continue
        try:
            if stream == "truth":
                r = decode_truth(dg.data)
                if not _fits(r["ts"], r["imu_seq"]):
                    bad["int64_overflow"] += 1
                    continue
                rows[stream].setdefault(r["dev"], []).append(
                    (r["ts"], r["imu_seq"], r["p"], r["q"], r["v"], r["w"])
                )
                continue
            msg = decode(dg.data, limits)
        except ProtocolError as exc:
            bad[exc.reason] += 1
            continue
        if type(msg) is not _TYPE_OF_STREAM.get(stream):
            bad["wrong_stream"] += 1
            continue
        arrival = dg.log_time_us
        if stream == "pose":
            if not _fits(msg.ts, msg.tx):
                bad["int64_overflow"] += 1
                continue
            row = (msg.seq, msg.ts, msg.imu_seq, arrival, msg.lat, msg.m, msg.p, msg.q, msg.ypr)
        else:
            if not _fits(msg.ts, msg.tx):
                bad["int64_overflow"] += 1
                continue
            head = (msg.seq, msg.ts, msg.ts if msg.tx is None else msg.tx, arrival, msg.tx is not None)
            if stream == "imu":
                row = head + (msg.a, msg.g)
            elif stream == "dmp":
                row = head + (msg.q,)
            else:
                row = head + (
                    _NAN3 if msg.p is None else msg.p,
                    math.nan if msg.e is None else msg.e,
                    -1 if msg.n is None else msg.n,
                )
        rows[stream].setdefault(msg.dev, []).append(row)

    total: Counter[str] = Counter()
    for c in rejected.values():
        total.update(c)
    rec = Recording(
        path=path,
        metadata=read_metadata(path),
        rejected=dict(total),
        rejected_by_stream={s: dict(c) for s, c in rejected.items() if c},
        counts=dict(counts),
    )
    devs: set[int] = set()
    for stream in STREAMS:
        per_dev = {dev: _arrays(r, _SPECS[stream]) for dev, r in sorted(rows[stream].items())}
        setattr(rec, stream, per_dev)
        devs.update(per_dev)
    rec.devs = sorted(devs)
    return rec
