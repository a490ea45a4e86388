"""The shipped systemd unit passes ``systemd-analyze verify`` and carries the agreed settings."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[2] / "deploy" / "systemd" / "fusiond.service"


def _service_section() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    section = None
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]":
            k, _, v = line.partition("=")
            out.setdefault(k, []).append(v)
    return out


def test_unit_is_a_hardened_notify_service_with_watchdog():
    s = _service_section()
    assert s["Type"] == ["notify"] and s["WatchdogSec"] and s["Restart"] == ["on-failure"]
    assert s["RuntimeDirectory"] == ["fusiond"] and s["User"] == ["fusiond"]
    for key, value in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                       ("PrivateTmp", "yes")):
        assert s[key] == [value], key
    assert s["RestrictAddressFamilies"] == ["AF_INET AF_INET6 AF_UNIX"]
    assert "2" in s["RestartPreventExitStatus"][0].split()  # a bad config is not restarted in a loop


def test_unit_asks_for_a_modest_real_time_priority_that_the_daemon_cannot_raise_or_pass_on():
    s = _service_section()
    # measured to bound lat p99 with a hog on every core where Nice=-10 did not (docs/DEPLOY.md, Scheduling)
    assert s["CPUSchedulingPolicy"] == ["fifo"] and 1 <= int(s["CPUSchedulingPriority"][0]) <= 20
    assert s["CPUSchedulingResetOnFork"] == ["yes"]  # the live view's process starts at the normal policy
    assert s["RestrictRealtime"] == ["yes"] and s["CapabilityBoundingSet"] == [""]  # the daemon cannot raise it
    assert "Nice" not in s  # a fair-scheduler weight means nothing to a real-time task


def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd)")
    exe = Path(sys.executable).with_name("fusiond")
    if not exe.exists():
        pytest.skip(f"{exe} is not installed (pip install -e .)")
    # verify checks that ExecStart exists: point it at this checkout's entry point
    text = UNIT.read_text().replace("/opt/fusiond/.venv/bin/fusiond", str(exe))
    unit = tmp_path / "fusiond.service"
    unit.write_text(text)
    r = subprocess.run([tool, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "fusiond.service" not in r.stderr, r.stderr  # no warnings about our unit
