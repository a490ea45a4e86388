"""Reading recordings: the file checks (:func:`inspect_recording`), the datagrams in file order
(:func:`read_datagrams`) and the metadata (:func:`read_metadata`), a truncated file up to its cut."""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Any, Iterable, Iterator

from fusiond.recording.format import MCAP_MAGIC, METADATA_NAME, NS_PER_US, SENSOR_STREAMS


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
