"""Contract: the firmware's portable code (lib/fusion_wire) against fusiond.protocol.

A host program (firmware/mpu6050_dmp/test/host/contract_main.cpp) is compiled
with g++ and fed commands; its datagrams are decoded with the project codec
and every value is checked against an independent Python computation.
"""

import math
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusiond.protocol.codec import decode
from fusiond.protocol.limits import MAX_DATAGRAM
from fusiond.protocol.messages import Dmp, Imu
from fusiond.serial_bridge import SerialBridge, SlipDecoder, serial_frame, serial_log_frame, slip_encode
from fusiond.shared import GRAVITY

FW = Path(__file__).resolve().parents[2] / "firmware" / "mpu6050_dmp"
ACCEL_LSB = [16384.0, 8192.0, 4096.0, 2048.0]  # LSB/g per AFS_SEL
GYRO_LSB = [131.0, 65.5, 32.8, 16.4]  # LSB/(deg/s) per FS_SEL


def f32(x):
    """Round to IEEE float32 as the firmware sends it."""
    return struct.unpack(">f", struct.pack(">f", x))[0]


class Host:
    def __init__(self, exe: Path) -> None:
        self.proc = subprocess.Popen([str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def __call__(self, line: str) -> str:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return self.proc.stdout.readline().strip()

    def datagram(self, line: str) -> bytes:
        out = self(line)
        assert not out.startswith(("overflow", "unknown", "reject")), out
        return bytes.fromhex(out)


@pytest.fixture(scope="module")
def host(tmp_path_factory, gxx):
    exe = tmp_path_factory.mktemp("fw") / "contract"
    src = FW / "lib" / "fusion_wire" / "src"
    subprocess.run(
        [gxx, "-std=c++11", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", f"-I{src}",
         str(src / "fusion_wire.cpp"), str(FW / "test" / "host" / "contract_main.cpp"), "-o", str(exe)],
        check=True, capture_output=True, text=True,
    )
    h = Host(exe)
    yield h
    h.proc.stdin.close()
    h.proc.wait(timeout=10)


HEADERS = [(0, 0, 0, 0), (1, 127, 128, 255), (7, 128, 65535, 65536), (255, 2**32 - 1, 2**40 + 3, 2**64 - 1)]


@pytest.mark.parametrize("dev, seq, ts, tx", HEADERS)
def test_imu_datagram_carries_every_value(host, dev, seq, ts, tx):
    a, g = (0.5, -9.80665, 120.25), (0.1, -0.2, 34.5)
    data = host.datagram(f"imu {dev} {seq} {ts} {tx} {' '.join(map(repr, a + g))}")
    msg = decode(data)
    assert type(msg) is Imu
    assert (msg.dev, msg.seq, msg.ts, msg.tx) == (dev, seq, ts, tx)
    assert msg.a == tuple(f32(x) for x in a)
    assert msg.g == tuple(f32(x) for x in g)
    assert len(data) <= 100 < MAX_DATAGRAM


@pytest.mark.parametrize("afs", range(4))
@pytest.mark.parametrize("fs", range(4))
def test_raw_registers_convert_to_si_units(host, afs, fs):
    rng = np.random.default_rng(10 * afs + fs)
    for _ in range(5):
        raw = rng.integers(-32768, 32768, size=7).astype(np.int16)
        bias = rng.uniform(-300, 300, size=3).round(2)
        regs = raw.astype(">i2").tobytes().hex()  # 0x3B..0x48, big-endian
        msg = decode(host.datagram(f"raw {afs} {fs} {bias[0]} {bias[1]} {bias[2]} 2 9 1000 1100 {regs}"))
        accel, gyro = raw[:3].astype(float), raw[4:].astype(float)
        for i in range(3):
            want_a = accel[i] / ACCEL_LSB[afs] * GRAVITY  # m/s^2
            want_g = math.radians((gyro[i] - f32(bias[i])) / GYRO_LSB[fs])  # rad/s
            assert msg.a[i] == pytest.approx(want_a, rel=1e-6, abs=1e-6)
            assert msg.g[i] == pytest.approx(want_g, rel=1e-6, abs=1e-7)
        assert (msg.dev, msg.seq, msg.ts, msg.tx) == (2, 9, 1000, 1100)


def test_level_sensor_at_rest_reads_plus_one_g_up(host):
    regs = np.array([0, 0, 4096, 0, 0, 0, 0], dtype=">i2").tobytes().hex()  # +1 g on z at +-8 g
    msg = decode(host.datagram(f"raw 2 1 0 0 0 0 0 0 0 {regs}"))
    assert msg.a == pytest.approx((0.0, 0.0, GRAVITY), abs=1e-5)
    assert msg.g == (0.0, 0.0, 0.0)


def test_full_scale_samples_are_accepted_by_the_decoder(host):
    # saturated readings at the largest ranges must stay inside the daemon's limits
    regs = np.array([-32768, 32767, -32768, 0, -32768, 32767, -32768], dtype=">i2").tobytes().hex()
    msg = decode(host.datagram(f"raw 3 3 0 0 0 0 0 0 0 {regs}"))
    assert min(msg.a) == pytest.approx(-16 * GRAVITY, rel=1e-6)
    assert max(abs(x) for x in msg.g) == pytest.approx(math.radians(32768 / 16.4), rel=1e-6)


def test_die_temperature(host):
    assert float(host("temp -521")) == pytest.approx(-521 / 340 + 36.53, abs=1e-4)


def _fifo_packet(q, rng) -> bytes:
    q30 = np.round(np.asarray(q) * 2**30).astype(np.int64).clip(-(2**31), 2**31 - 1)
    tail = rng.integers(-(2**31), 2**31, size=6)  # gyro and accel words, then 2 footer bytes
    return struct.pack(">4i", *q30) + struct.pack(">6i", *tail) + b"\x00\x00"


def test_fifo_quaternion_uses_the_full_q30_words(host):
    rng = np.random.default_rng(4)
    for k, q_xyzw in enumerate(Rotation.random(25, random_state=5).as_quat()):
        q = np.roll(q_xyzw, 1)  # (w, x, y, z)
        pkt = _fifo_packet(q, rng)
        assert len(pkt) == 42
        msg = decode(host.datagram(f"fifo 3 {k} {10_000 * k} {10_000 * k + 800} {pkt.hex()}"))
        assert type(msg) is Dmp and (msg.dev, msg.seq, msg.ts, msg.tx) == (3, k, 10_000 * k, 10_000 * k + 800)
        q30 = np.array(struct.unpack(">4i", pkt[:16]), float) / 2**30  # int32 / 2^30
        want = q30 / np.linalg.norm(q30)
        np.testing.assert_allclose(msg.q, want, atol=1e-7)  # float32 rounding only
        np.testing.assert_allclose(msg.q, q, atol=1e-7)
        assert abs(np.linalg.norm(msg.q) - 1.0) < 1e-6


# Known MotionApps 2.0 packets, written out by hand: the quaternion's four big-endian Q30 words, then
# gyro/accel words and the 2-byte footer (zero here; the conversion reads only bytes 0-15).
KNOWN_PACKETS = [
    ("40000000" "00000000" "00000000" "00000000", (1.0, 0.0, 0.0, 0.0)),  # identity: 2^30 = 1.0
    ("2d413ccd" "00000000" "00000000" "2d413ccd", (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))),  # 90 deg about z
    ("c0000000" "00000000" "00000000" "00000000", (-1.0, 0.0, 0.0, 0.0)),  # the same rotation, -q
    ("20000000" "e0000000" "20000000" "e0000000", (0.5, -0.5, 0.5, -0.5)),  # 120 deg about (-1, 1, -1)
    # a 0.51 deg roll, x = 0.0044721: the low 16 bits hold 0xd60f and 0x4559; the high 16 bits alone lose
    # them (x = 0x0049 / 2^14 = 0.0044556, 3.7e-3 relative error)
    ("3fffd60f" "00494559" "00000000" "00000000", (math.sqrt(1 - 0.0044721**2), 0.0044721, 0.0, 0.0)),
]


@pytest.mark.parametrize("words, want", KNOWN_PACKETS)
def test_known_dmp_packets_convert_to_their_quaternion(host, words, want):
    pkt = bytes.fromhex(words) + bytes(26)
    got = np.array(host(f"q30 {pkt.hex()}").split(), float)
    np.testing.assert_allclose(got, np.array(want) / np.linalg.norm(want), atol=2e-7)


def test_full_q30_is_finer_than_the_high_16_bits(host):
    pkt = bytes.fromhex(KNOWN_PACKETS[-1][0]) + bytes(26)
    want = np.array(KNOWN_PACKETS[-1][1])
    full = np.array(host(f"q30 {pkt.hex()}").split(), float)
    hi16 = np.array(host(f"hi16 {pkt.hex()}").split(), float)
    assert np.abs(full - want).max() < 2e-7
    assert np.abs(hi16 - want).max() > 1e-5  # what the previous conversion threw away


def test_simulator_reads_the_dmp_quaternion_as_the_firmware_does(host):
    from fusiond.sim.dmp import q30_read, q30_words

    for q_xyzw in Rotation.random(25, random_state=7).as_quat():
        q = np.roll(q_xyzw, 1)  # (w, x, y, z)
        pkt = struct.pack(">4i", *q30_words(q).tolist()) + bytes(26)
        firmware = np.array(host(f"q30 {pkt.hex()}").split(), float)
        np.testing.assert_allclose(q30_read(q), firmware, rtol=0, atol=2e-7)  # the firmware's float32


@pytest.mark.parametrize("packet", [bytes(42), bytes(range(42)), bytes([0x7F, 0xFF, 0, 0]) * 4 + bytes(26)])
def test_misaligned_fifo_packet_is_rejected(host, packet):
    assert host(f"fifo 0 0 0 0 {packet.hex()}") == "reject"


def test_raw_configuration_for_200_hz(host):
    out = host("cfg 200 3 2 2").split()
    assert out[0] == "8" and out[-1] == "rate=200.000000"
    writes = dict(w.split("=") for w in out[1:-1])
    assert writes == {
        "6B": "01",  # wake, PLL on X gyro
        "1A": "03",  # DLPF_CFG 3: 44/42 Hz
        "19": "04",  # 1 kHz / (1 + 4) = 200 Hz
        "1B": "10",  # FS_SEL 2 (+-1000 deg/s) << 3
        "1C": "10",  # AFS_SEL 2 (+-8 g) << 3
        "6A": "00",
        "37": "10",  # INT active high, push-pull, cleared by any read
        "38": "01",  # DATA_RDY_EN
    }
    assert out[1] == "6B=01"  # wake first
    assert host("cfg 1000 0 0 0").split()[3] == "19=07"  # DLPF off: 8 kHz / (1 + 7)
    assert host("cfg 300 3 0 0") == "0"  # 1 kHz / 300 is not an integer divider


def test_axis_remap_permutes_and_flips(host):
    assert host("remap 2 -1 3 1.5 2.5 3.5") == "2.5 -1.5 3.5"
    assert host("remap 0 1 2 1 2 3") == "bad"


def test_gyro_bias_is_the_mean_of_the_first_samples(host):
    rows = [np.array([0, 0, 0, 0, 100 + k, -50 - 2 * k, 7], dtype=">i2").tobytes().hex() for k in range(6)]
    bx, by, bz, ready = host(f"bias 4 {' '.join(rows)}").split()
    assert (float(bx), float(by), float(bz), ready) == (101.5, -53.0, 7.0, "1")
    assert host(f"bias 10 {' '.join(rows)}").split()[3] == "0"


@pytest.mark.parametrize("payload", [b"", b"\x01\x02", b"\xc0", b"\xdb", b"\xdb\xdc\xc0\xdd", bytes(range(256))])
def test_slip_framing_matches_the_serial_bridge(host, payload):
    framed = bytes.fromhex(host(f"slip {payload.hex() or '-'}".replace(" -", " ")))
    assert framed == slip_encode(payload)
    if payload:
        assert SlipDecoder().feed(framed) == [payload]
        assert host(f"unslip 1200 {framed.hex()}") == f"frames {payload.hex()}"


def test_firmware_deframer_drops_oversize_frames_and_resyncs(host):
    stream = slip_encode(bytes(50)) + slip_encode(b"\x01\x02\x03")
    assert host(f"unslip 16 {stream.hex()}") == "frames 010203"


def test_imu_and_dmp_datagrams_survive_the_serial_path(host):
    imu = host.datagram("imu 1 5 123456 123999 0 0 9.80665 0.01 0.02 0.03")
    rng = np.random.default_rng(8)
    dmp = host.datagram(f"fifo 1 6 123460 124001 {_fifo_packet([1.0, 0, 0, 0], rng).hex()}")
    stream = bytes.fromhex(host(f"slip {imu.hex()}")) + bytes.fromhex(host(f"slip {dmp.hex()}"))
    frames = SlipDecoder().feed(stream)
    assert frames == [imu, dmp]
    assert decode(frames[1]).q == (1.0, 0.0, 0.0, 0.0)


# --- serial frames: SLIP(body + CRC-16/CCITT-FALSE) --------------------------------------------------


def test_firmware_crc_is_ccitt_false(host):
    assert host(f"crc {b'123456789'.hex()}") == "29b1"
    assert host("crc ") == "ffff"


def test_serial_frames_match_the_bridge(host):
    imu = host.datagram("imu 1 5 123456 123999 0 0 9.80665 0.01 0.02 0.03")
    assert bytes.fromhex(host(f"frame {imu.hex()}")) == serial_frame(imu)
    assert bytes.fromhex(host("logframe fusiond-fw: gyro bias done")) == serial_log_frame("fusiond-fw: gyro bias done")


def _flip_az(framed: bytes) -> bytes:
    """The serial frame of an imu datagram with one bit of a_z flipped: 9.807 -> 9.307 m/s^2."""
    az = struct.pack(">f", 9.807)
    i = framed.index(b"\xca" + az, framed.index(b"\xa1a"))
    flipped = struct.pack(">f", struct.unpack(">f", az)[0] - 0.5)  # mantissa bit of 2^-1 at exponent 2^3
    assert bin(int.from_bytes(az, "big") ^ int.from_bytes(flipped, "big")).count("1") == 1
    return framed[:i + 1] + flipped + framed[i + 5:]


def test_a_flipped_bit_is_dropped_and_counted_and_good_frames_pass(host, tmp_path):
    import socket

    imu = host.datagram("imu 1 5 123456 123999 0.01 -0.02 9.807 0.01 0.02 0.03")
    good = bytes.fromhex(host(f"frame {imu.hex()}"))
    bad = _flip_az(good)
    # without the CRC the corrupted datagram would be a perfectly valid imu message
    body = SlipDecoder().feed(bad)[0][:-2]
    assert decode(body).a[2] == pytest.approx(9.307, abs=1e-6)
    # the firmware's own de-framer and the bridge both refuse it
    assert host(f"unframe {(good + bad + good).hex()}") == f"frames {imu.hex()} badcrc {imu.hex()}"
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        bridge = SerialBridge(None, tx, rx.getsockname())
        assert bridge.pump(good + bad + good) == 2
        assert [rx.recv(2048), rx.recv(2048)] == [imu, imu]
        assert bridge.stats.bad_crc == 1 and bridge.stats.forwarded == 2 and not bridge.stats.rejected
        assert "bad_crc 1" in bridge.stats.line()
    finally:
        rx.close()
        tx.close()


def test_dmp_seq_counts_packets_lost_to_a_stall(host):
    assert host("seqafter 10 100000 110000 10000") == "11"
    assert host("seqafter 10 100000 110400 10000") == "11"  # jitter rounds away
    assert host("seqafter 10 100000 170000 10000") == "17"  # 60 ms without packets: 5 lost
    assert host("seqafter 10 100000 100000 10000") == "11"  # never stands still
    assert host(f"seqafter {2**32 - 1} 0 10000 10000") == "0"  # wraps


@pytest.mark.parametrize("mode, code, on_ms, period_ms", [(0, 0, 100, 200), (1, 0, 500, 1000), (2, 0, 900, 1000),
                                                          (3, 1, 200, 3000), (3, 3, 600, 3000)])
def test_status_led_patterns(host, mode, code, on_ms, period_ms):
    levels = [int(host(f"led {mode} {code} {t}")) for t in range(0, period_ms, 50)]
    assert sum(levels) * 50 == on_ms
    if mode == 3:  # `code` separate flashes
        assert sum(1 for a, b in zip([0] + levels, levels) if b and not a) == code
