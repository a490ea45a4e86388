"""The recorder: ``--record``'s MCAP file written from a background thread, fed batches by the event loop."""

from __future__ import annotations

import queue
import threading

import msgpack

from fusiond.protocol.messages import SENSOR_TYPES


class Recorder:
    """Writes datagrams to an MCAP file from a background thread.

    The event loop appends ``(stream, data, log_time_us, publish_time_us)`` tuples to a
    list (:attr:`add`, no locking, no wake-up) and :meth:`handoff` passes the batch to
    the writer thread every :data:`HOUSEKEEPING_S`, so the tick path never waits for
    serialisation or compression.
    """

    def __init__(self, path: str, metadata: dict[str, str]) -> None:
        from fusiond.recording import RecordingWriter

        self.path = path
        self.writer = RecordingWriter(path, metadata)
        self.batch: list[tuple] = []
        self.add = self.batch.append
        self.written = 0
        self.errors = 0
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="fusiond-recorder", daemon=True)
        self._thread.start()

    def handoff(self) -> None:
        """Pass the pending batch to the writer thread."""
        if self.batch:
            self._q.put(self.batch)
            self.batch = []
            self.add = self.batch.append

    def _run(self) -> None:
        write = self.writer.write
        while True:
            batch = self._q.get()
            if batch is None:
                break
            for item in batch:
                try:
                    write(*item)
                    self.written += 1
                except Exception:  # a bad record must not stop the others
                    self.errors += 1
        self.writer.close()

    def close(self, timeout_s: float = 0.8) -> bool:
        """Hand off the last batch, finish writing, close the file; True when done in time."""
        self.handoff()
        self._q.put(None)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()


def _peek(data: bytes) -> tuple[str, int | None]:
    """Topic and ``ts`` of a rejected datagram, as far as they can be read.

    A recording has one topic per sensor stream and no topic for garbage; a datagram
    whose type cannot be read is filed under ``"imu"`` (the bulk of the ingest
    traffic), where a replay's decode rejects it for the same reason the daemon did.
    """
    try:
        d = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:
        return "imu", None
    if not isinstance(d, dict):
        return "imu", None
    t, ts = d.get("t"), d.get("ts")
    topic = t if t in SENSOR_TYPES else "imu"
    return topic, ts if type(ts) is int and 0 <= ts < 2**63 else None


