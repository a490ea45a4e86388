"""The firmware's src/main.cpp, compiled and run on the host.

main.cpp is built for every PlatformIO environment (its build_flags read from platformio.ini) against
stub headers of the arduino-esp32 2.0.x API (firmware/mpu6050_dmp/test/host/stubs/) with
``-Wall -Wextra -Werror``, linked with test/host/sim_board.cpp: a simulated board (simulated clock,
the raw MPU-6050 at the register level on a fake I2C bus, the DMP chip at the MPU6050 library's API
level, Wi-Fi / Ethernet / serial port).  The real setup() and loop() run on it; what the board emits
is decoded with fusiond.protocol (the serial build's stream through fusiond serial-bridge).
"""

from __future__ import annotations

import configparser
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusiond.protocol.codec import decode
from fusiond.protocol.messages import Dmp, Imu
from fusiond.serial_bridge import SerialBridge
from fusiond.shared import GRAVITY

FW = Path(__file__).resolve().parents[2] / "firmware" / "mpu6050_dmp"
ENVS = {"wifi": "esp32-wifi", "ethernet": "wt32-eth01", "serial": "esp32-serial"}
SYSENV = {"FUSIOND_WIFI_SSID": "lab", "FUSIOND_WIFI_PASS": "secret", "FUSIOND_HOST": "192.168.1.10"}

# the simulated motion (keep in step with test/host/sim_board.cpp)
MOVE_S, OMEGA, AXIS = 3.0, 0.8, np.array([1.0, 2.0, 2.0]) / 3


def orientation(ts_us) -> Rotation:
    """The simulated stylus orientation (body -> world) at the board's time ts_us."""
    th = OMEGA * np.clip(np.asarray(ts_us, float) * 1e-6 - MOVE_S, 0.0, None)
    return Rotation.from_rotvec(np.outer(th, AXIS))


def pio_build_flags(env: str) -> list[str]:
    """The -D flags of a platformio.ini environment, ${env.build_flags} and ${sysenv.X} expanded."""
    ini = configparser.ConfigParser(inline_comment_prefixes=(";",), interpolation=None)
    ini.read(FW / "platformio.ini")
    text = ini[f"env:{env}"]["build_flags"].replace("${env.build_flags}", ini["env"]["build_flags"])
    text = re.sub(r"\$\{sysenv\.(\w+)\}", lambda m: SYSENV[m.group(1)], text)
    flags = [line.strip().strip("'") for line in text.splitlines() if line.strip()]
    return [f for f in flags if f.startswith("-D")]


def compile_board(gxx: str, link: str, out: Path) -> Path:
    exe = out / f"board-{link}"
    # gnu++11: the dialect the arduino-esp32 2.0.x core compiles C++ in
    cmd = [gxx, "-std=gnu++11", "-O1", "-Wall", "-Wextra", "-Werror", *pio_build_flags(ENVS[link]),
           f"-I{FW / 'test' / 'host' / 'stubs'}", f"-I{FW / 'include'}", f"-I{FW / 'lib' / 'fusion_wire' / 'src'}",
           str(FW / "src" / "main.cpp"), str(FW / "test" / "host" / "sim_board.cpp"),
           str(FW / "lib" / "fusion_wire" / "src" / "fusion_wire.cpp"), "-o", str(exe)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, f"main.cpp ({link}) does not build:\n{res.stderr[-4000:]}"
    return exe


class _Sock:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data: bytes, addr) -> None:
        self.sent.append(data)


@dataclass
class Run:
    datagrams: list[bytes] = field(default_factory=list)
    logs: list[str] = field(default_factory=list)
    led: list[tuple[int, int]] = field(default_factory=list)
    bridge: SerialBridge | None = None
    end_us: int = 0

    def msgs(self, kind):
        return [m for m in map(decode, self.datagrams) if type(m) is kind]


@pytest.fixture(scope="module")
def boards(gxx, tmp_path_factory):
    out = tmp_path_factory.mktemp("board")
    cache: dict = {}

    def build(link: str) -> Path:
        if link not in cache:
            cache[link] = compile_board(gxx, link, out)
        return cache[link]

    return build


@pytest.fixture(scope="module")
def run(boards):
    cache: dict = {}

    def _run(link: str, **opts) -> Run:
        key = (link, tuple(sorted(opts.items())))
        if key in cache:
            return cache[key]
        args = [str(boards(link))] + [f"{k}={v}" for k, v in {"seconds": 7.5, **opts}.items()]
        res = subprocess.run(args, capture_output=True, text=True, timeout=120, check=True)
        r = Run()
        serial = bytearray()
        for line in res.stdout.splitlines():
            kind, _, rest = line.partition(" ")
            if kind == "udp":
                ip, port, hexdata = rest.split()
                assert (ip, int(port)) == ("192.168.1.10", 47800)
                r.datagrams.append(bytes.fromhex(hexdata))
            elif kind == "ser":
                serial += bytes.fromhex(rest)
            elif kind == "con":
                r.logs.append(rest)
            elif kind == "led":
                ms, level = rest.split()
                r.led.append((int(ms), int(level)))
            elif kind == "end":
                r.end_us = int(rest)
        if link == "serial":
            sock = _Sock()
            r.bridge = SerialBridge(None, sock, ("127.0.0.1", 47800), on_log=r.logs.append)
            r.bridge.pump(bytes(serial))
            r.datagrams = sock.sent
        cache[key] = r
        return r

    return _run


LINKS = list(ENVS)


@pytest.mark.parametrize("link", LINKS)
def test_main_builds_warning_free_for_every_platformio_env(boards, link):
    assert boards(link).exists()


def test_platformio_envs_target_the_real_boards():
    ini = configparser.ConfigParser(inline_comment_prefixes=(";",), interpolation=None)
    ini.read(FW / "platformio.ini")
    assert ini["env"]["platform"].startswith("espressif32@^6.")  # Arduino core 2.0.x, the API the stubs copy
    assert ini["env"]["framework"] == "arduino" and ini["env"]["board"] == "esp32dev"
    assert ini["env:wt32-eth01"]["board"] == "wt32-eth01"
    assert set(ini["platformio"]["default_envs"].split()) <= set(ENVS.values())
    flags = {link: pio_build_flags(env) for link, env in ENVS.items()}
    assert [f"-DFW_LINK={i}" in flags[link] for i, link in enumerate(LINKS, 1)] == [True] * 3
    assert "-DFW_BOARD_WT32_ETH01" in flags["ethernet"] and "-DFW_BOARD_WT32_ETH01" not in flags["wifi"]


def test_the_wired_build_keeps_i2c_off_the_lan8720_pins(run):
    boot = next(line for line in run("ethernet").logs if "boot" in line)
    assert "I2C SDA 33 SCL 32" in boot  # GPIO 21/22 are the LAN8720's TX_EN/TXD1 on the WT32-ETH01
    assert "I2C SDA 21 SCL 22" in next(line for line in run("wifi").logs if "boot" in line)


@pytest.mark.parametrize("link", LINKS)
def test_streams_run_at_200_and_100_hz_on_simulated_time(run, link):
    r = run(link)
    for kind, hz in ((Imu, 200.0), (Dmp, 100.0)):
        ts = np.array([m.ts for m in r.msgs(kind)])
        assert len(ts) > 2 * hz  # more than 2 s of streaming
        assert (len(ts) - 1) / ((ts[-1] - ts[0]) * 1e-6) == pytest.approx(hz, rel=1e-9)
        assert r.end_us - ts[-1] < 2e6 / hz  # still streaming at the end


@pytest.mark.parametrize("link", LINKS)
def test_sequence_numbers_are_contiguous_and_stamps_one_period_apart(run, link):
    r = run(link)
    for kind, period in ((Imu, 5000), (Dmp, 10000)):
        msgs = r.msgs(kind)
        assert np.all(np.diff([m.seq for m in msgs]) == 1)
        assert np.all(np.diff([m.ts for m in msgs]) == period)
        assert all(m.dev == 0 and m.ts <= m.tx for m in msgs)
    if link == "serial":  # no link to wait for: the first sample after the bias window is seq 0
        assert r.msgs(Imu)[0].seq == 0
        assert r.bridge.stats.bad_crc == 0 and not r.bridge.stats.rejected


@pytest.mark.parametrize("link", LINKS)
def test_dmp_quaternions_follow_the_simulated_orientation(run, link):
    msgs = run(link).msgs(Dmp)
    ts = np.array([m.ts for m in msgs])
    assert ts[-1] * 1e-6 - MOVE_S > 2.0  # it turned by more than 90 degrees meanwhile
    got = Rotation.from_quat(np.roll([m.q for m in msgs], -1, axis=1))  # (w,x,y,z) -> (x,y,z,w)
    err = (got * orientation(ts).inv()).magnitude()
    assert err.max() < 1e-6  # float32 of the full Q30 words (the high 16 bits alone: ~1e-4)


@pytest.mark.parametrize("link", LINKS)
def test_imu_samples_are_the_simulated_motion_with_the_gyro_bias_removed(run, link):
    msgs = run(link).msgs(Imu)
    ts = np.array([m.ts for m in msgs])
    a, g = np.array([m.a for m in msgs]), np.array([m.g for m in msgs])
    up = orientation(ts).inv().apply([0.0, 0.0, GRAVITY])  # specific force in the body frame
    np.testing.assert_allclose(a, up, atol=2.5e-3)  # 1 LSB at +-8 g = 2.4e-3 m/s^2
    moving = ts * 1e-6 > MOVE_S
    rate = np.where(moving[:, None], OMEGA * AXIS, 0.0)
    np.testing.assert_allclose(g, rate, atol=6e-4)  # 1 LSB at +-1000 deg/s = 5.3e-4 rad/s


def test_a_35_ms_stall_shows_as_an_imu_seq_gap_of_7(run):
    msgs = run("serial", stall_at_ms=4000, stall_ms=35).msgs(Imu)
    dseq, dts = np.diff([m.seq for m in msgs]), np.diff([m.ts for m in msgs])
    assert sorted(set(dseq)) == [1, 7] and list(dseq).count(7) == 1
    assert dts[list(dseq).index(7)] == 7 * 5000  # the stamp of the newest sample taken
    assert np.all(dts == 5000 * dseq)
    # the DMP FIFO kept its packets through the stall: none lost, the backlog stamped back in time
    dmp = run("serial", stall_at_ms=4000, stall_ms=35).msgs(Dmp)
    assert np.all(np.diff([m.seq for m in dmp]) == 1) and np.all(np.diff([m.ts for m in dmp]) == 10000)


def test_a_stall_longer_than_the_dmp_fifo_shows_as_a_dmp_seq_gap(run):
    r = run("serial", stall_at_ms=4000, stall_ms=400)  # 40 packets > 1024 / 42: the FIFO overflows
    dmp = r.msgs(Dmp)
    dseq, dts = np.diff([m.seq for m in dmp]), np.diff([m.ts for m in dmp])
    assert dseq.max() > 1 and np.all(dts == 10000 * dseq)
    assert np.all(np.diff([m.seq for m in r.msgs(Imu)]) >= 1)
    assert any("fifo_oflow 1" in line for line in r.logs)  # counted in the health line
    assert not any("ERROR" in line for line in r.logs)  # a stall is not a sensor fault


@pytest.mark.parametrize("link, up", [("wifi", "Wi-Fi up"), ("ethernet", "Ethernet up"),
                                      ("serial", "streaming on the serial link")])
def test_boot_messages_put_the_gyro_bias_window_before_the_link(run, link, up):
    logs = run(link).logs

    def at(text):
        return next(i for i, line in enumerate(logs) if text in line)

    assert at("boot") < at("raw MPU-6050 at 0x68 ready") < at("keep the stylus still") < at("gyro bias done")
    assert at("gyro bias done") < at(up) < at("running")
    assert "40.0 -25.0 12.0 LSB from 400 samples" in logs[at("gyro bias done")]  # the simulated zero-rate offset


def test_serial_build_sends_its_text_as_log_frames_beside_the_datagrams(run):
    r = run("serial", seconds=11)
    assert r.bridge.stats.logs == len(r.logs) >= 8
    assert any(line.startswith("fusiond-fw: imu ") and "missed 0" in line for line in r.logs)  # health, every 5 s
    assert r.bridge.stats.bad_crc == 0 and not r.bridge.stats.rejected and r.bridge.stats.oversize == 0


def test_wifi_connection_times_out_and_retries_with_messages(run):
    r = run("wifi", wifi_fail=2, seconds=36)
    tries = [line for line in r.logs if "connecting to Wi-Fi 'lab'" in line]
    assert [t.split("(attempt ")[1][0] for t in tries] == ["1", "2", "3"]
    assert sum("not connected after 15 s" in line for line in r.logs) == 2
    assert any("Wi-Fi up" in line for line in r.logs) and r.msgs(Imu)


def test_a_lost_wifi_link_is_reported_and_its_samples_show_as_a_seq_gap(run):
    r = run("wifi", wifi_drop_at_ms=5000, wifi_drop_ms=1000, seconds=8)
    assert any("wifi link lost" in line for line in r.logs) and any("wifi link back" in line for line in r.logs)
    imu = r.msgs(Imu)
    dseq, dts = np.diff([m.seq for m in imu]), np.diff([m.ts for m in imu])
    assert np.all(dts == 5000 * dseq)  # every sample taken advanced seq, sent or not
    assert 150 <= dseq.max() <= 250  # about 1 s at 200 Hz not sent (the link is polled every 0.5 s)
    assert np.count_nonzero(dseq > 1) == 1


def test_a_missing_raw_sensor_is_reported_and_retried_not_waited_on_silently(run):
    r = run("ethernet", raw_absent_ms=5000, seconds=12)
    errors = [line for line in r.logs if "ERROR raw MPU-6050 at 0x68 not answering" in line]
    assert len(errors) >= 2
    assert any("raw MPU-6050 at 0x68 ready" in line for line in r.logs) and r.msgs(Imu)
    # the LED flashes fault code 1 meanwhile: one 200 ms flash per 3 s
    on = [ms for ms, level in r.led if level == 1 and 100 < ms < 4500]
    assert len(on) >= 1 and all(b - a >= 2900 for a, b in zip(on, on[1:]))


def test_status_led_shows_calibration_then_link_wait_then_heartbeat(run):
    r = run("wifi")
    ups = [ms for ms, level in r.led if level == 1]
    gaps = np.diff(ups)
    assert 200 in gaps  # 5 Hz while calibrating
    assert 1000 in gaps  # 1 Hz while connecting, then the running heartbeat (1 s)
    downs = [ms for ms, level in r.led if level == 0]
    last_down = downs[-1]
    assert any(ms - last_down == 100 for ms in ups)  # running: dark for 100 ms once a second


def test_a_missing_dmp_chip_leaves_the_imu_stream_running(run):
    r = run("serial", no_dmp=1)
    assert any("DMP MPU-6050 at 0x69 failed to start" in line for line in r.logs)
    assert not r.msgs(Dmp) and len(r.msgs(Imu)) > 400
