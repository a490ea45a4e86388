"""fusiond serial-bridge: SLIP frames (body + CRC) from a serial port -> unchanged UDP datagrams (no hardware)."""

import os
import socket
import time

import pytest

from fusiond.cli import main
from fusiond.protocol.codec import encode
from fusiond.protocol.messages import Dmp, Imu
from fusiond.serial_bridge import (SerialBridge, SlipDecoder, check_frame, crc16_ccitt, serial_frame,
                                   serial_log_frame, slip_encode)

serial = pytest.importorskip("serial")

IMU = encode(Imu(dev=1, seq=7, ts=1_000_000, a=(0.0, 0.0, 9.81), g=(0.01, 0.0, -0.02), tx=1_000_300))
DMP = encode(Dmp(dev=1, seq=3, ts=1_000_100, q=(1.0, 0.0, 0.0, 0.0)))
BAD_VERSION = encode(Imu(dev=1, seq=8, ts=5, a=(0.0, 0.0, 0.0), g=(0.0, 0.0, 0.0))).replace(b"\xa1v\x01", b"\xa1v\x02")


@pytest.fixture
def udp_rx():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield rx, tx
    rx.close()
    tx.close()


def _run_until(bridge, frames, timeout_s=5.0):
    t_end = time.monotonic() + timeout_s
    return bridge.run(lambda: bridge.stats.frames >= frames or time.monotonic() > t_end)


def test_decoder_reassembles_frames_split_byte_by_byte():
    stream = slip_encode(IMU) + slip_encode(b"\xc0\xdb\x00") + slip_encode(DMP)
    dec = SlipDecoder()
    frames = [f for b in stream for f in dec.feed(bytes([b]))]
    assert frames == [IMU, b"\xc0\xdb\x00", DMP]


def test_decoder_drops_an_oversize_frame_and_resynchronises():
    dec = SlipDecoder(max_frame=200)
    assert dec.feed(b"\x55" * 1000) == []  # no END for far longer than a datagram
    assert dec.feed(b"\x55" * 10 + slip_encode(IMU)) == [IMU]
    assert dec.oversize == 1
    assert dec.feed(slip_encode(bytes(300))) == [] and dec.oversize == 2
    assert dec.feed(slip_encode(DMP)) == [DMP]


def test_bridge_forwards_valid_datagrams_unchanged_over_a_loop_port(udp_rx):
    rx, tx = udp_rx
    port = serial.serial_for_url("loop://", timeout=0.05)
    port.write(b"\x13\x37noise" + serial_frame(IMU) + serial_frame(b"\x92\x01\x02") + serial_frame(BAD_VERSION)
               + serial_frame(b"\xff\xff") + serial_frame(DMP))
    bridge = SerialBridge(port, tx, rx.getsockname())
    stats = _run_until(bridge, frames=6)
    port.close()
    got = [rx.recv(2048), rx.recv(2048)]
    assert got == [IMU, DMP]
    assert stats.forwarded == 2
    # line noise before the first END is a frame of its own, and fails its CRC
    assert stats.bad_crc == 1
    assert stats.rejected == {"bad_msgpack": 1, "not_a_map": 1, "bad_version": 1}
    assert stats.frames == 6


def test_forward_invalid_passes_rejects_on_but_still_counts_them(udp_rx):
    rx, tx = udp_rx
    bridge = SerialBridge(None, tx, rx.getsockname(), forward_invalid=True)
    assert bridge.pump(serial_frame(b"\xff\xff")) == 1
    assert rx.recv(2048) == b"\xff\xff"
    assert bridge.stats.rejected["bad_msgpack"] == 1


def test_bridge_reads_a_pty_like_a_usb_serial_port(udp_rx):
    rx, tx = udp_rx
    master, slave = os.openpty()
    try:
        port = serial.Serial(os.ttyname(slave), 921600, timeout=0.05)
        os.write(master, serial_frame(DMP) + serial_frame(IMU))
        bridge = SerialBridge(port, tx, rx.getsockname())
        _run_until(bridge, frames=2)
        port.close()
    finally:
        os.close(master)
        os.close(slave)
    assert [rx.recv(2048), rx.recv(2048)] == [DMP, IMU]


def test_command_runs_for_the_requested_time_and_reports(capsys, udp_rx):
    rx, _ = udp_rx
    host, p = rx.getsockname()
    assert main(["serial-bridge", "--port", "loop://", "--to", f"{host}:{p}", "--seconds", "0.2", "--stats-s", "0"]) == 0
    out = capsys.readouterr().out
    assert "bridging loop://" in out and "forwarded 0" in out


def test_command_names_a_port_it_cannot_open(capsys):
    assert main(["serial-bridge", "--port", "/dev/does-not-exist-fusiond", "--seconds", "0.1"]) == 2
    assert "cannot open '/dev/does-not-exist-fusiond'" in capsys.readouterr().err


def test_crc_is_ccitt_false():
    assert crc16_ccitt(b"123456789") == 0x29B1  # the catalogue check value of CRC-16/CCITT-FALSE
    assert check_frame(serial_frame(IMU)[1:-1]) == IMU


def test_frame_with_a_flipped_bit_is_dropped_and_counted(udp_rx):
    rx, tx = udp_rx
    rx.settimeout(0.2)
    good = serial_frame(IMU)
    i = good.index(b"\xa1a") + 4  # inside the first number of "a"
    assert not {good[i], good[i] ^ 0x01} & {0xC0, 0xDB, 0xDC, 0xDD}  # the flip leaves the framing alone
    bad = bytearray(good)
    bad[i] ^= 0x01
    bridge = SerialBridge(None, tx, rx.getsockname(), forward_invalid=True)
    assert bridge.pump(bytes(bad)) == 0  # a bad CRC is dropped even with forward_invalid
    assert bridge.stats.bad_crc == 1 and not bridge.stats.rejected
    assert "bad_crc 1" in bridge.stats.line()
    assert bridge.pump(good) == 1 and rx.recv(2048) == IMU


def test_log_frames_reach_the_log_callback_not_the_daemon(udp_rx):
    rx, tx = udp_rx
    lines = []
    bridge = SerialBridge(None, tx, rx.getsockname(), on_log=lines.append)
    assert bridge.pump(serial_log_frame("fusiond-fw: gyro bias done") + serial_frame(DMP)) == 1
    assert rx.recv(2048) == DMP
    assert lines == ["fusiond-fw: gyro bias done"]
    assert bridge.stats.logs == 1 and bridge.stats.forwarded == 1 and not bridge.stats.rejected
