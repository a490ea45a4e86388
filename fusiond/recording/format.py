"""The recording file format's constants: topics, encoding, profile, time units, the loader's extra reasons
(the format itself: the package docstring, docs/RECORDINGS.md)."""

from __future__ import annotations

from fusiond.protocol.messages import Dmp, Imu, Pos, Pose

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

MCAP_MAGIC = b"\x89MCAP0\r\n"
SENSOR_STREAMS = ("imu", "dmp", "pos")
EXIT_BAD_RECORDING = 2
"""Exit status of every command that reads a recording and cannot (replay, summarize, ...)."""
