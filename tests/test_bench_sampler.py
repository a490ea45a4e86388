"""bench/sampler.py: a module run under it writes its CPU time by Python function (the --profile of bench/daemon.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_module_run_under_the_sampler_writes_its_busy_function_at_the_top(tmp_path):
    mod = tmp_path / "busy_target.py"
    mod.write_text(
        "import sys, time\n"
        "def spin_here():\n"
        "    t = time.process_time() + 0.4\n"  # 0.4 s of CPU, however loaded the machine
        "    while time.process_time() < t:\n"
        "        pass\n"
        "def idle_here():\n"
        "    time.sleep(0.05)\n"
        "if __name__ == '__main__':\n"
        "    assert sys.argv[1:] == ['--flag', 'x'], sys.argv\n"
        "    idle_here()\n"
        "    spin_here()\n"
        "    sys.exit(3)\n")
    out = tmp_path / "prof" / "p.txt"
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "sampler.py"), str(out), "busy_target", "--flag", "x"],
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stderr  # the module's own exit status, its arguments passed through
    text = out.read_text()
    n = int(text.splitlines()[0].split()[1])
    assert n >= 20, text  # ~800 signals fell due; merged ones count once
    leaf = text.split("== leaf")[1].split("== inclusive")[0].splitlines()[1:]
    top = leaf[0].split()
    assert top[2] == "busy_target.py:spin_here" and float(top[1].rstrip("%")) > 50, text
    assert "busy_target.py:<module>" in text.split("== inclusive")[1]  # the stack counted, not only the leaf


def test_the_sampler_without_a_module_says_how_to_run_it():
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "sampler.py")], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "usage: python bench/sampler.py OUT MODULE" in r.stderr
