"""The client libraries against the live daemon: the C example loop and fusiond.client, side by side, receive
(nearly) every pose of a paced 10 s simulated session; the Python client re-subscribes by itself when the
daemon restarts.  Loopback clients are held to the cookie exchange here (``cookie_exempt_loopback = false``)."""

from __future__ import annotations

import asyncio
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

from fusiond.client import AsyncPoseClient, PoseClient
from helpers.live import addr_of, start_daemon, status_or_none, stop_all, wait_for

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
STRICT = "[publish]\ncookie_exempt_loopback = false\n"


def _config(tmp_path) -> str:
    p = tmp_path / "strict.toml"
    p.write_text(STRICT)
    return str(p)


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _send_paced(items, ingest) -> None:
    sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0, start = items[0].log_time_us, time.time_ns() // 1000
    for it in items:
        lag = (it.log_time_us - t0 + start - time.time_ns() // 1000) / 1e6
        if lag > 0:
            time.sleep(lag)
        sensor.sendto(it.data, ingest)
    sensor.close()


class _PyReceiver(threading.Thread):
    def __init__(self, publish) -> None:
        super().__init__(daemon=True)
        self.client = PoseClient(publish)
        self.samples: list = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.samples += self.client.poll(0.05)
        self.client.close()


@pytest.fixture(scope="module")
def example_exe(tmp_path_factory) -> Path:
    if shutil.which("gcc") is None:
        pytest.skip("needs gcc")
    exe = tmp_path_factory.mktemp("c") / "example_haptic"
    subprocess.run(["gcc", "-std=c99", "-O2", "-Wall", "-o", str(exe), str(REPO / "clients/c/example_haptic.c"), "-lm"],
                   check=True)
    return exe


def test_c_and_python_clients_each_receive_99_percent_of_a_live_10_s_session(tmp_path, example_exe, acc):
    from fusiond.sim import simulate

    items = acc.session_items(simulate(seed=4, duration_s=10.0, styluses=1))
    status = str(tmp_path / "status.sock")
    proc, before = start_daemon(["--config", _config(tmp_path)], status, tmp_path,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    py = c = None
    try:
        ingest, publish = addr_of(before["ingest"]), addr_of(before["publish"])
        c = subprocess.Popen([str(example_exe), publish[0], str(publish[1]), "60"], stdout=subprocess.PIPE, text=True)
        py = _PyReceiver(publish)
        py.start()
        wait_for(lambda: (status_or_none(status) or {}).get("subscribers") == 2, 10, "both clients' leases")
        _send_paced(items, ingest)
        n_imu = sum(it.stream == "imu" for it in items)
        doc = wait_for(lambda: (lambda d: d if d and d["sources"]["imu"]["packets"] == n_imu else None)(
            status_or_none(status)), 15, "every datagram handled")
        published = doc["published"]
        try:
            wait_for(lambda: len(py.samples) >= published, 3, "the Python client's poses")
        except AssertionError:
            pass  # counted below
        time.sleep(1.2)  # the C loop prints its count once a second
    finally:
        if py is not None:
            py.stop.set()
            py.join(2)
        if c is not None:
            c.terminate()
            out = c.communicate(timeout=5)[0]
        stop_all(proc)
    # every IMU sample became a pose, or was merged into one when a loaded machine made the daemon fall
    # behind (graceful overload): what the clients must receive is what was published
    assert published + doc["overload"]["merged_imu"] > 0.95 * n_imu, (published, doc["overload"], n_imu)
    c_lines = [ln for ln in out.splitlines() if ln.startswith("t=")]
    assert c_lines, out
    c_poses = max(int(ln.split("poses=")[1].split()[0]) for ln in c_lines if "poses=" in ln)
    # the C loop prints once a second: its last count may miss the final < 1 s of poses (counted from ages)
    assert "age_us=" in c_lines[-1]
    assert len(py.samples) >= 0.99 * published, (len(py.samples), published)
    assert all(s.age_us < 1_000_000 for s in py.samples)
    assert c_poses >= 0.99 * published, (c_poses, published, out[-500:])
    assert doc["cookies"]["validated"] >= 2 and doc["cookies"]["challenged"] >= 2


def test_python_client_resubscribes_when_the_daemon_restarts(tmp_path):
    port = _free_udp_port()
    args = ["--config", _config(tmp_path), "--publish", f"127.0.0.1:{port}"]
    status = str(tmp_path / "status.sock")

    async def receive_some(client, n: int) -> int:
        got = 0
        while got < n:
            await asyncio.wait_for(client.get(), 10)
            got += 1
        return got

    def feed(ingest, stop: threading.Event, dev: int = 0) -> None:
        from fusiond.protocol.codec import encode
        from fusiond.protocol.messages import Dmp, Imu, Pos

        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        k = 0
        while not stop.is_set():  # a stylus at rest: IMU 200 Hz, DMP 100 Hz, stereo 20 Hz
            now = time.time_ns() // 1000
            s.sendto(encode(Imu(dev, k, now, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0))), ingest)
            if k % 2 == 0:
                s.sendto(encode(Dmp(dev, k // 2, now, (1.0, 0.0, 0.0, 0.0))), ingest)
            if k % 10 == 0:
                s.sendto(encode(Pos(dev, k // 10, now, (10.0, 20.0, 30.0))), ingest)
            k += 1
            time.sleep(0.005)
        s.close()

    async def body():
        async with AsyncPoseClient(("127.0.0.1", port)) as client:
            for run in range(2):
                proc, before = start_daemon(args, status, tmp_path, stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL)
                stop = threading.Event()
                t = threading.Thread(target=feed, args=(addr_of(before["ingest"]), stop), daemon=True)
                t.start()
                try:
                    assert await receive_some(client, 50) == 50
                finally:
                    stop.set()
                    t.join(2)
                    stop_all(proc)
            return client.state.acks

    acks = asyncio.run(body())
    assert acks >= 4  # a challenge and a lease from each daemon: the second one's cookie was new
