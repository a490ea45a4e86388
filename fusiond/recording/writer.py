"""Writing recordings: :class:`RecordingWriter` (datagrams in arrival order), a simulated session's metadata and
the session itself (:func:`write_session`)."""

from __future__ import annotations

import heapq
import json
import os
from typing import Any

from fusiond import __version__
from fusiond.protocol.codec import decode
from fusiond.protocol.limits import PROTOCOL_VERSION
from fusiond.recording.format import MESSAGE_ENCODING, METADATA_NAME, NS_PER_US, PROFILE, STREAMS, _MAX_US
from fusiond.shared import jsonable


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
