"""``fusiond serial-bridge``: an inertial controller's serial link -> the daemon's UDP ingest port.

Boards without networking send each protocol datagram SLIP-framed (RFC 1055:
``END`` = 0xC0 delimits frames, ``ESC`` = 0xDB escapes 0xC0 as ``DB DC`` and
0xDB as ``DB DD``) over a serial port.  Each frame is a body followed by its
CRC-16/CCITT-FALSE (2 bytes, big-endian, over the body): the body is one protocol
datagram, or a log line (``0x00`` + text: the firmware's boot messages, errors
and health lines, which never reach the daemon).  The bridge splits the byte
stream into frames and checks the CRC first: a frame whose CRC is wrong (a
flipped bit on the wire, line noise, a frame cut off by a reset) is dropped and
counted under ``bad_crc``.  It then validates each datagram with
:func:`fusiond.protocol.codec.decode` and forwards the valid ones *unchanged* (same
bytes, without the CRC) to the ingest port; invalid ones are counted under the
protocol's rejection reason and dropped, unless ``--forward-invalid`` asks to
let the daemon count them instead.  pyserial is imported only when the command
runs.
"""

from __future__ import annotations

import argparse
import binascii
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

from fusiond.protocol.codec import decode
from fusiond.protocol.limits import DEFAULT_LIMITS, MAX_DATAGRAM, Limits, ProtocolError
from fusiond.validate import hostport_arg

LOG_FRAME = 0x00  # first body byte of a log line (a datagram starts with a MessagePack fixmap, 0x80-0x8F)
CRC_SIZE = 2

END, ESC, ESC_END, ESC_ESC = 0xC0, 0xDB, 0xDC, 0xDD
_END_B = bytes([END])
_ESC_END_B, _ESC_ESC_B = bytes([ESC, ESC_END]), bytes([ESC, ESC_ESC])


def slip_encode(payload: bytes) -> bytes:
    """Frame one datagram: ``END + escape(payload) + END`` (the leading END flushes line noise)."""
    body = payload.replace(bytes([ESC]), _ESC_ESC_B).replace(_END_B, _ESC_END_B)  # ESC first, then END
    return _END_B + body + _END_B


def crc16_ccitt(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor), as the firmware's."""
    return binascii.crc_hqx(data, 0xFFFF)


def serial_frame(body: bytes) -> bytes:
    """Frame one body as the firmware does: ``slip_encode(body + CRC16 big-endian)``."""
    return slip_encode(body + crc16_ccitt(body).to_bytes(CRC_SIZE, "big"))


def serial_log_frame(text: str) -> bytes:
    """A firmware log line as it appears on the serial link."""
    return serial_frame(bytes([LOG_FRAME]) + text.encode())


def check_frame(frame: bytes) -> bytes | None:
    """The body of a de-framed ``body + CRC``, or None when the CRC does not match."""
    if len(frame) <= CRC_SIZE:
        return None
    body, crc = frame[:-CRC_SIZE], int.from_bytes(frame[-CRC_SIZE:], "big")
    return body if crc16_ccitt(body) == crc else None


class SlipDecoder:
    """Incremental SLIP de-framer.

    Parameters
    ----------
    max_frame : int
        Largest accepted decoded frame, bytes; longer ones are dropped and counted in ``oversize``.
    """

    def __init__(self, max_frame: int = MAX_DATAGRAM + CRC_SIZE) -> None:
        self.max_frame = max_frame
        self._buf = bytearray()
        self._skip = False  # inside an oversize frame: drop until the next END
        self.oversize = 0

    def feed(self, chunk: bytes) -> list[bytes]:
        """Add received bytes; return the complete non-empty frames, unescaped."""
        self._buf += chunk
        *frames, rest = bytes(self._buf).split(_END_B)
        self._buf = bytearray(rest)
        out = []
        for i, raw in enumerate(frames):
            if i == 0 and self._skip:
                self._skip = False
                continue
            if not raw:
                continue
            # token-aligned: a DB always starts an escape, so these replacements cannot overlap wrongly
            frame = raw.replace(_ESC_END_B, _END_B).replace(_ESC_ESC_B, bytes([ESC]))
            if len(frame) > self.max_frame:
                self.oversize += 1
                continue
            out.append(frame)
        if len(self._buf) > 2 * self.max_frame + 2:  # no END in sight: resynchronise at the next one
            self._buf.clear()
            if not self._skip:
                self.oversize += 1
            self._skip = True
        return out


@dataclass
class BridgeStats:
    """Counters of a bridge run."""

    bytes_in: int = 0
    frames: int = 0
    forwarded: int = 0
    rejected: Counter = field(default_factory=Counter)
    oversize: int = 0
    bad_crc: int = 0  # frames dropped because their CRC did not match
    logs: int = 0  # firmware log lines received

    def line(self) -> str:
        rej = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items())) or "none"
        return (f"bytes {self.bytes_in} frames {self.frames} forwarded {self.forwarded} "
                f"bad_crc {self.bad_crc} logs {self.logs} oversize {self.oversize} rejected: {rej}")


class SerialBridge:
    """Pump bytes from a serial port into UDP datagrams.

    Parameters
    ----------
    port
        An open pyserial port (or anything with ``read(n)`` and ``in_waiting``).
    sock : socket.socket
        UDP socket.
    addr : (str, int)
        The daemon's ingest address.
    limits : Limits
        Validation ranges passed to :func:`fusiond.protocol.codec.decode`.
    forward_invalid : bool
        Forward datagrams that fail validation too (still counted); a bad CRC is always dropped.
    on_log : callable, optional
        Called with each firmware log line (text); default: ignore them (they are still counted).
    """

    def __init__(self, port, sock: socket.socket, addr: tuple[str, int], limits: Limits = DEFAULT_LIMITS,
                 forward_invalid: bool = False, on_log: Callable[[str], None] | None = None) -> None:
        self.port, self.sock, self.addr = port, sock, addr
        self.limits = limits
        self.forward_invalid = forward_invalid
        self.on_log = on_log
        self.decoder = SlipDecoder()
        self.stats = BridgeStats()

    def pump(self, data: bytes) -> int:
        """Process received bytes; returns how many datagrams were forwarded."""
        self.stats.bytes_in += len(data)
        sent = 0
        for raw in self.decoder.feed(data):
            self.stats.frames += 1
            frame = check_frame(raw)
            if frame is None:
                self.stats.bad_crc += 1
                continue
            if frame[0] == LOG_FRAME:
                self.stats.logs += 1
                if self.on_log is not None:
                    self.on_log(frame[1:].decode("utf-8", "replace"))
                continue
            try:
                decode(frame, self.limits)
            except ProtocolError as exc:
                self.stats.rejected[exc.reason] += 1
                if not self.forward_invalid:
                    continue
            self.sock.sendto(frame, self.addr)  # unchanged bytes
            sent += 1
        self.stats.forwarded += sent
        self.stats.oversize = self.decoder.oversize
        return sent

    def run(self, should_stop: Callable[[], bool] = lambda: False, stats_every_s: float = 0.0,
            report: Callable[[str], None] = print) -> BridgeStats:
        """Read until ``should_stop()``; print a stats line every ``stats_every_s`` (0: never)."""
        last = time.monotonic()
        while not should_stop():
            data = self.port.read(max(1, self.port.in_waiting))  # blocks up to the port's timeout
            if data:
                self.pump(data)
            if stats_every_s > 0 and time.monotonic() - last >= stats_every_s:
                last = time.monotonic()
                report(self.stats.line())
        return self.stats


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", required=True, help="serial device (/dev/ttyUSB0, COM3) or pyserial URL (loop://)")
    parser.add_argument("--baud", type=int, default=921600, help="baud rate (firmware default 921600)")
    parser.add_argument("--to", type=hostport_arg, default="127.0.0.1:47800", help="daemon ingest HOST:PORT")
    parser.add_argument("--forward-invalid", action="store_true", help="forward frames that fail validation too")
    parser.add_argument("--stats-s", type=float, default=5.0, help="print counters every this many s (0: never)")
    parser.add_argument("--seconds", type=float, default=None, help="stop after this long (default: run until Ctrl-C)")


def main(args: argparse.Namespace) -> int:
    try:
        import serial  # pyserial, only needed here
    except ImportError:
        print("fusiond serial-bridge: pyserial is missing; install it with pip install 'fusiond[serial]'",
              file=sys.stderr)
        return 2
    try:
        port = serial.serial_for_url(args.port, baudrate=args.baud, timeout=0.05)
    except (serial.SerialException, ValueError) as exc:
        print(f"fusiond serial-bridge: cannot open {args.port!r}: {exc}", file=sys.stderr)
        return 2
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bridge = SerialBridge(port, sock, args.to, forward_invalid=args.forward_invalid,
                          on_log=lambda text: print(f"firmware: {text}", flush=True))
    t_end = None if args.seconds is None else time.monotonic() + args.seconds
    print(f"bridging {args.port} @ {args.baud} baud -> {args.to[0]}:{args.to[1]}")
    try:
        bridge.run(lambda: t_end is not None and time.monotonic() >= t_end, args.stats_s)
    except KeyboardInterrupt:
        pass
    except serial.SerialException as exc:
        print(f"fusiond serial-bridge: {args.port}: {exc}", file=sys.stderr)
        return 1
    finally:
        port.close()
        sock.close()
    print(bridge.stats.line())
    return 0
