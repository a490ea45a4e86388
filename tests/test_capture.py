"""``fusiond capture``: live prompts from the coverage, the simulator as the controllers (briefly)."""

import socket
import subprocess
import sys
import threading
from pathlib import Path

from fusiond.capture import capture
from fusiond.learn.coverage import coverage_of_paths, shipped_coverage

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_capture_records_the_simulated_controllers_and_prompts_for_what_is_missing(tmp_path):
    port = _free_port()
    out = tmp_path / "cap.mcap"
    lines, res = [], {}

    def run():
        res.update(capture(shipped_coverage(), minutes=0.2, every_s=2.0, listen=f"127.0.0.1:{port}", out=str(out),
                           log=lines.append))

    t = threading.Thread(target=run)
    t.start()
    sim = subprocess.run([sys.executable, "-m", "fusiond", "simulate", "--to", f"127.0.0.1:{port}", "--duration", "6",
                          "--seed", "2106", "--warmup", "0"], cwd=ROOT, capture_output=True, timeout=60)
    t.join(timeout=60)
    assert sim.returncode == 0, sim.stderr.decode()[-500:]
    assert res["datagrams"] > 500 and res["seconds"] > 3.0
    assert not res["sufficient"]  # six seconds cannot cover the shipped training data
    assert any(line.startswith("[") and "still missing:" in line for line in lines)
    from fusiond.recording import load_recording

    rec = load_recording(str(out))  # what was received, written as the daemon records it
    assert rec.devs == [0] and len(rec.imu[0]["ts"]) > 500 and len(rec.pos[0]["ts"]) > 20


def test_capture_stops_as_soon_as_the_coverage_is_sufficient(tmp_path):
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    rec = tmp_path / "daemon.mcap"
    write_session(str(rec), simulate(seed=2107, duration_s=10.0))
    lines = []
    res = capture(coverage_of_paths([rec]), minutes=1.0, every_s=0.1, follow=str(rec), min_seconds=0.0,
                  log=lines.append)
    assert res["sufficient"] and "coverage sufficient" in lines[-1]
