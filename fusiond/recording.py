"""Recordings: raw protocol datagrams (and ground truth) in MCAP files.

A recording keeps exactly what reached the daemon, so that a replay sees the
same bytes in the same order, and so that datasets can be rebuilt from it.

File format
-----------
* Container: MCAP (https://mcap.dev), written with ``mcap.writer.Writer``,
  zstd-compressed chunks, with chunk/message indexes and a summary section.
* Profile ``"fusiond"``; library string ``"fusiond <version>"``.
* One channel per stream.  Topics: ``"imu"``, ``"dmp"``, ``"pos"`` (sensor
  datagrams as received), ``"truth"`` (simulator ground truth, see below) and
  ``"pose"`` (poses the daemon published).  Message encoding ``"msgpack"``,
  no schema (schema id 0).  Channel metadata ``{"protocol": "1"}``.
* One MCAP message per datagram; its data is the datagram's exact bytes,
  whether or not they decode (a daemon records rejected datagrams too).
* ``log_time`` = arrival time on the daemon clock, ``publish_time`` = the
  sender's ``ts`` (sampling instant on the sender clock); both are stored in
  nanoseconds (``us * 1000``), as MCAP requires, and read back as integer
  microseconds.  A ``publish_time`` that does not fit (a sender ``ts`` beyond
  year ~2554 in ns) is saturated to the largest value; ``log_time`` must fit.
* MCAP ``sequence`` is a per-channel counter (0, 1, 2, ...), so message order
  within a stream survives tools that sort.
* Messages are written in arrival order; the file order *is* the arrival
  order (:func:`read_datagrams` reads in file order, not by log time).
* File-level metadata are MCAP metadata records of string -> string maps.
  The record ``"fusiond"`` holds ``fusiond_version``, ``protocol_version``
  and every key the writer was given (for simulated sessions: ``seed``,
  ``styluses``, ``duration_s``, ``sim_config`` and ``sim_params`` as JSON).

Truth records (topic ``"truth"``) are MessagePack maps written by the
simulator, one per IMU sampling instant::

    {"t": "truth", "dev": d, "ts": us, "imu_seq": seq,
     "p": [x, y, z] mm, "q": [w, x, y, z], "vel" (or "v"): [vx, vy, vz] mm/s,
     "w": [wx, wy, wz] rad/s body}

(an integer ``"v"`` is the protocol version; an array under ``"v"`` is read as
the velocity when ``"vel"`` is absent).  Their ``log_time`` equals ``ts``.

The format is also described in ``docs/RECORDINGS.md``.
"""

from __future__ import annotations

import heapq
import json
import math
import os
import warnings
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator

import msgpack
import numpy as np

from fusiond import __version__
from fusiond.protocol import (
    DEFAULT_LIMITS,
    PROTOCOL_VERSION,
    Dmp,
    Imu,
    Limits,
    Pos,
    Pose,
    ProtocolError,
    decode,
)
from fusiond.shared import jsonable

STREAMS = ("imu", "dmp", "pos", "truth", "pose")
"""Topics a recording may hold, one MCAP channel each."""

MESSAGE_ENCODING = "msgpack"
PROFILE = "fusiond"
METADATA_NAME = "fusiond"

NS_PER_US = 1000
_UINT64_MAX = 2**64 - 1
_MAX_US = _UINT64_MAX // NS_PER_US  # largest time in us whose ns value fits in uint64
_INT64_MAX = 2**63 - 1

# Reasons load_recording counts besides protocol.REASONS:
LOADER_REASONS = (
    "wrong_stream",  # a valid message of another type on this topic (e.g. a dmp on "imu")
    "int64_overflow",  # a valid uint64 time/seq that does not fit the int64 arrays
    "unknown_stream",  # a message on a topic that is not one of STREAMS (another tool's file)
)

_TYPE_OF_STREAM = {"imu": Imu, "dmp": Dmp, "pos": Pos, "pose": Pose}


# ----------------------------------------------------------------------------
# writing


class RecordingWriter:
    """Write datagrams to an MCAP recording, in arrival order.

    Parameters
    ----------
    path : str or os.PathLike
        Output file (created or truncated).
    metadata : dict of str to str, optional
        File-level metadata, stored in the MCAP metadata record ``"fusiond"``
        next to ``fusiond_version`` and ``protocol_version``.  Values that are
        not strings are stored as JSON.
    chunk_size : int
        Uncompressed bytes per MCAP chunk.  Smaller chunks lose less when the
        writer dies without :meth:`close` (the file is still readable up to the
        last complete chunk).

    Examples
    --------
    >>> with RecordingWriter("session.mcap", {"site": "lab"}) as w:  # doctest: +SKIP
    ...     w.write("imu", datagram, log_time_us=arrival, publish_time_us=msg.ts)
    """

    def __init__(
        self,
        path: str | os.PathLike,
        metadata: dict[str, str] | None = None,
        *,
        chunk_size: int = 256 * 1024,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = os.fspath(path)
        self._file = open(self.path, "wb")
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            self._writer.start(profile=PROFILE, library=f"fusiond {__version__}")
            meta = {"fusiond_version": __version__, "protocol_version": str(PROTOCOL_VERSION)}
            for k, v in (metadata or {}).items():
                meta[str(k)] = v if isinstance(v, str) else json.dumps(jsonable(v), sort_keys=True)
            self._writer.add_metadata(METADATA_NAME, meta)
        except BaseException:
            self._file.close()
            raise
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._closed = False
        self.count = 0  # messages written

    def _channel(self, stream: str) -> int:
        cid = self._channels.get(stream)
        if cid is None:
            if stream not in STREAMS:
                raise ValueError(f"unknown stream {stream!r}: a recording holds only {', '.join(STREAMS)}")
            cid = self._writer.register_channel(
                topic=stream, message_encoding=MESSAGE_ENCODING, schema_id=0, metadata={"protocol": str(PROTOCOL_VERSION)}
            )
            self._channels[stream] = cid
            self._sequence[stream] = 0
        return cid

    def write(self, stream: str, data: bytes, log_time_us: int, publish_time_us: int) -> None:
        """Append one datagram.

        Parameters
        ----------
        stream : str
            Topic, one of :data:`STREAMS`.
        data : bytes
            The datagram's exact bytes (valid or not).
        log_time_us : int
            Arrival on the daemon clock, UNIX epoch microseconds; must lie in
            ``[0, 2**64 / 1000)``.
        publish_time_us : int
            The sender's ``ts``, microseconds (sender clock).  For a datagram
            that does not decode, pass its arrival time.  Saturated into the
            range MCAP can hold.

        Raises
        ------
        ValueError
            Unknown stream, closed writer, or a log time out of range.
        """
        if self._closed:
            raise ValueError(f"recording {self.path} is closed")
        cid = self._channel(stream)
        lt = int(log_time_us)
        if lt < 0 or lt > _MAX_US:
            raise ValueError(f"log_time_us={lt} out of range [0, {_MAX_US}]")
        pt = min(max(int(publish_time_us), 0), _MAX_US)
        seq = self._sequence[stream]
        self._sequence[stream] = (seq + 1) & 0xFFFFFFFF
        self._writer.add_message(
            channel_id=cid, log_time=lt * NS_PER_US, data=bytes(data), publish_time=pt * NS_PER_US, sequence=seq
        )
        self.count += 1

    def close(self) -> None:
        """Write the summary section and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def session_metadata(session: Any) -> dict[str, str]:
    """File metadata describing a simulated session (seed, config, drawn parameters).

    Reads what the :class:`fusiond.sim.SimSession` offers (``config``,
    ``params``, and ``seed`` / ``duration_s`` / ``styluses`` when present).
    """
    meta: dict[str, str] = {"source": "fusiond.sim"}
    for key in ("seed", "duration_s", "styluses", "t0_us"):
        if hasattr(session, key):
            meta[key] = json.dumps(jsonable(getattr(session, key)))
    if hasattr(session, "config"):
        meta["sim_config"] = json.dumps(jsonable(session.config), sort_keys=True)
    if hasattr(session, "params"):
        meta["sim_params"] = json.dumps(jsonable(session.params), sort_keys=True)
    return meta


def write_session(path: str | os.PathLike, session: Any, metadata: dict[str, str] | None = None) -> int:
    """Write a simulated session (sensor datagrams and truth) to ``path``.

    Sensor datagrams (``session.datagrams``, sorted by arrival) and truth
    records (``session.truth``, whose arrival equals their ``ts``) are merged
    by arrival time; at equal times sensor datagrams come first, so the order
    is a pure function of the session.

    Parameters
    ----------
    path : str or os.PathLike
        Output MCAP file.
    session : fusiond.sim.SimSession
        The session; each item has ``arrival_us``, ``stream``, ``ts``, ``data``.
    metadata : dict, optional
        Extra metadata, merged over :func:`session_metadata`.

    Returns
    -------
    int
        Number of messages written.
    """
    meta = session_metadata(session)
    meta.update(metadata or {})
    sensor = ((d.arrival_us, 0, i, d) for i, d in enumerate(session.datagrams))
    truth = ((d.arrival_us, 1, i, d) for i, d in enumerate(getattr(session, "truth", ()) or ()))
    with RecordingWriter(path, meta) as w:
        for _, _, _, d in heapq.merge(sensor, truth, key=lambda r: (r[0], r[1], r[2])):
            w.write(d.stream, d.data, d.arrival_us, d.ts)
        return w.count


# ----------------------------------------------------------------------------
# reading


@dataclass(frozen=True, slots=True)
class RecordedDatagram:
    """One recorded datagram.

    Attributes
    ----------
    stream : str
        Topic (``"imu"``, ``"dmp"``, ``"pos"``, ``"truth"``, ``"pose"``).
    log_time_us : int
        Arrival on the daemon clock, microseconds.
    publish_time_us : int
        Sender ``ts``, microseconds.
    data : bytes
        The exact datagram bytes.
    """

    stream: str
    log_time_us: int
    publish_time_us: int
    data: bytes


class RecordingError(ValueError):
    """The file is not a readable MCAP recording (the message names the file)."""


class TruncatedRecordingWarning(UserWarning):
    """A recording ends in the middle of a record (its writer did not close it)."""


MCAP_MAGIC = b"\x89MCAP0\r\n"
SENSOR_STREAMS = ("imu", "dmp", "pos")
EXIT_BAD_RECORDING = 2
"""Exit status of every command that reads a recording and cannot (replay, summarize, ...)."""


def _iter_mcap(path: str, scan: dict | None = None) -> Iterator[tuple[Any, Any]]:
    """Yield ``(channel, message)`` in file order, reading linearly.

    Linear reading needs no summary section, so a recording whose writer died
    is read up to its last complete record.  ``scan``, when given, receives
    ``end`` (byte offset just past the last complete record), ``truncated``
    (bool) and ``error`` (the reader's exception name) as the file is read.
    """
    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    channels: dict[int, Any] = {}
    records = 0
    yielded = 0
    with open(path, "rb") as f:
        try:
            reader = StreamReader(f, record_size_limit=1 << 30)
            for record in reader.records:
                records += 1
                if isinstance(record, Chunk):
                    inner = breakup_chunk(record)
                else:
                    inner = (record,)
                if scan is not None:
                    scan["end"] = f.tell()  # the reader reads the file itself: past this record
                for r in inner:
                    if isinstance(r, Channel):
                        channels[r.id] = r
                    elif isinstance(r, Message):
                        ch = channels.get(r.channel_id)
                        if ch is not None:
                            yielded += 1
                            yield ch, r
        except Exception as exc:  # mcap raises EndOfFile, struct.error, zstd errors... on a cut file
            if not records:  # not even a header: this is no MCAP file
                raise RecordingError(f"{path}: not a readable MCAP recording ({type(exc).__name__}: {exc})") from exc
            # truncated tail (the writer died): keep what was read, and say so
            if scan is not None:
                scan.update(truncated=True, error=type(exc).__name__)
                return
            warnings.warn(
                f"{path}: recording is truncated ({type(exc).__name__}); read {yielded} messages, "
                "up to the last complete record",
                TruncatedRecordingWarning,
                stacklevel=3,
            )


@dataclass(frozen=True)
class RecordingInfo:
    """What :func:`inspect_recording` found out about a recording before it is read.

    Attributes
    ----------
    path : str
        The file.
    size_bytes : int
        Its size.
    truncated : bool
        True when the file has no summary section and ends inside a record (its writer died).
    messages : int
        Messages in the file (from its summary) or, when truncated, the ones before the cut.
    sensor_datagrams : int or None
        Truncated files only: the recovered ``imu``/``dmp``/``pos`` datagrams.
    sensor_span_s : float or None
        Truncated files only: first to last arrival of those datagrams, s.
    cut_at_byte : int or None
        Truncated files only: the offset just past the last complete record.
    """

    path: str
    size_bytes: int
    truncated: bool
    messages: int
    sensor_datagrams: int | None = None
    sensor_span_s: float | None = None
    cut_at_byte: int | None = None

    def truncation_note(self) -> str | None:
        """One line saying how much of a truncated recording is readable (None when it is whole)."""
        if not self.truncated:
            return None
        others = self.messages - (self.sensor_datagrams or 0)
        extra = f" and {others} truth/pose records" if others else ""
        return (f"{self.path}: truncated; recovered {self.sensor_datagrams} datagrams ({self.sensor_span_s:.1f} s)"
                f"{extra} before byte {self.cut_at_byte} of {self.size_bytes}")


def inspect_recording(path: str | os.PathLike) -> RecordingInfo:
    """Check that ``path`` is an MCAP recording with something in it, before any command reads it.

    The one gate of every command that reads a recording (``fusiond replay``, ``fusiond
    summarize``, ...), so that the same bad file gets the same message from each.  A
    closed file is checked from its summary section (a few seeks); a file without one
    (its writer died) is read through to find where it was cut.

    Parameters
    ----------
    path : str or os.PathLike
        The file.

    Returns
    -------
    RecordingInfo

    Raises
    ------
    RecordingError
        Naming the file: it does not exist, is a directory, cannot be read, is not MCAP
        (no magic bytes), or is truncated before its first complete message.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise RecordingError(f"{path}: no such file (record one with `fusiond run --record FILE.mcap` "
                             "or simulate one with `fusiond simulate --out FILE.mcap`)")
    if os.path.isdir(path):
        raise RecordingError(f"{path}: is a directory, not an MCAP recording")
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(MCAP_MAGIC))
            size = os.fstat(fh.fileno()).st_size
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP recording (it does not start with the MCAP magic bytes)")
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # no summary section, or a cut file
        summary = None
    if summary is not None and summary.statistics is not None:
        return RecordingInfo(path, size, False, int(summary.statistics.message_count))
    scan: dict[str, Any] = {"end": len(MCAP_MAGIC), "truncated": False}
    messages = sensor = 0
    first = last = None
    for ch, msg in _iter_mcap(path, scan):
        messages += 1
        if ch.topic in SENSOR_STREAMS:
            sensor += 1
            t = msg.log_time // NS_PER_US
            first = t if first is None else min(first, t)
            last = t if last is None else max(last, t)
    if not scan["truncated"]:  # whole, though written without a summary section
        return RecordingInfo(path, size, truncated=False, messages=messages)
    if messages == 0:
        raise RecordingError(f"{path}: truncated at byte {scan['end']} of {size} before its first complete "
                             "message: nothing to read")
    span = 0.0 if first is None else (last - first) / 1e6
    return RecordingInfo(path, size, truncated=True, messages=messages, sensor_datagrams=sensor, sensor_span_s=span,
                         cut_at_byte=scan["end"])


def read_datagrams(path: str | os.PathLike, streams: Iterable[str] | None = None) -> Iterator[RecordedDatagram]:
    """Iterate over a recording's datagrams in file (= arrival) order.

    Parameters
    ----------
    path : str or os.PathLike
        MCAP recording.
    streams : iterable of str, optional
        Only these topics (default: all).

    Yields
    ------
    RecordedDatagram
    """
    wanted = None if streams is None else frozenset(streams)
    for ch, msg in _iter_mcap(os.fspath(path)):
        if wanted is not None and ch.topic not in wanted:
            continue
        yield RecordedDatagram(ch.topic, msg.log_time // NS_PER_US, msg.publish_time // NS_PER_US, msg.data)


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    """File-level metadata of a recording.

    Keys of the ``"fusiond"`` record are returned as they are; keys of other
    metadata records as ``"<record name>.<key>"``.
    """
    from mcap.reader import SeekingReader
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    path = os.fspath(path)

    def add(record: Any, out: dict[str, str]) -> None:
        for k, v in record.metadata.items():
            out[k if record.name == METADATA_NAME else f"{record.name}.{k}"] = v

    out: dict[str, str] = {}
    with open(path, "rb") as f:
        try:  # closed file: the summary's metadata index, a few seeks
            for record in SeekingReader(f).iter_metadata():
                add(record, out)
            return out
        except Exception:
            out = {}
        f.seek(0)
        try:  # no summary (the writer died): scan the file
            for record in StreamReader(f, emit_chunks=True, record_size_limit=1 << 30).records:
                if isinstance(record, Metadata):
                    add(record, out)
        except Exception as exc:
            if not out and not _has_magic(path):
                raise RecordingError(f"{path}: not a readable MCAP recording ({type(exc).__name__}: {exc})") from exc
    return out


def _has_magic(path: str | os.PathLike) -> bool:
    with open(os.fspath(path), "rb") as f:
        return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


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
        With a reason of :data:`fusiond.protocol.REASONS`.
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

    Every datagram goes through :func:`fusiond.protocol.decode` (truth through
    :func:`decode_truth`); one that does not decode, or that is a valid message
    of another type than its topic, is skipped and counted in
    ``Recording.rejected`` under its reason.

    Parameters
    ----------
    path : str or os.PathLike
        MCAP recording.
    limits : Limits
        Physical ranges for :func:`fusiond.protocol.decode`.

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
