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

Modules: :mod:`.format` (the constants above), :mod:`.writer` (:class:`RecordingWriter`,
:func:`write_session`), :mod:`.reader` (the file checks, :func:`read_datagrams`, :func:`read_metadata`) and
:mod:`.arrays` (:func:`load_recording`, numpy arrays per stream); every name is importable from
``fusiond.recording`` as before.
"""


from __future__ import annotations

from fusiond.recording.format import (  # noqa: F401
    _INT64_MAX,
    _MAX_US,
    _TYPE_OF_STREAM,
    _UINT64_MAX,
    EXIT_BAD_RECORDING,
    LOADER_REASONS,
    MCAP_MAGIC,
    MESSAGE_ENCODING,
    METADATA_NAME,
    NS_PER_US,
    PROFILE,
    SENSOR_STREAMS,
    STREAMS,
)
from fusiond.recording.writer import RecordingWriter, session_metadata, write_session
from fusiond.recording.reader import (  # noqa: F401
    _has_magic,
    _iter_mcap,
    RecordedDatagram,
    RecordingError,
    RecordingInfo,
    TruncatedRecordingWarning,
    inspect_recording,
    read_datagrams,
    read_metadata,
)
from fusiond.recording.arrays import (  # noqa: F401
    _MISSING,
    _NAN3,
    _SENSOR_HEAD,
    _SPECS,
    _arrays,
    _fits,
    _truth_int,
    _truth_num,
    _truth_vec,
    Recording,
    decode_truth,
    load_recording,
)

__all__ = ["STREAMS", "SENSOR_STREAMS", "MESSAGE_ENCODING", "PROFILE", "METADATA_NAME", "NS_PER_US", "LOADER_REASONS",
           "MCAP_MAGIC", "EXIT_BAD_RECORDING", "RecordingWriter", "session_metadata", "write_session",
           "RecordedDatagram", "RecordingError", "RecordingInfo", "TruncatedRecordingWarning", "inspect_recording",
           "read_datagrams", "read_metadata", "Recording", "decode_truth", "load_recording"]
