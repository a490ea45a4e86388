"""``bench/daemon.py --config``: one file for both daemons (the floor runs the same shell settings as fusiond), and a
bad file refused by name before any session is simulated (the runs themselves stubbed)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def bench(monkeypatch):
    spec = importlib.util.spec_from_file_location("bench_daemon_cfg", ROOT / "bench" / "daemon.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    monkeypatch.setattr(mod, "_compile_bytecode", lambda: None)
    monkeypatch.setattr(mod, "_realtime", lambda priority: False)  # this test process stays at its policy
    monkeypatch.setattr(mod, "simulate", lambda seed, *a: seed)
    return mod


def _run(cpu: float) -> dict:
    return {"cpu_main_pct": cpu, "cpu_threads_pct": cpu, "cpu_pct": cpu, "cpu_sys_pct": 0.5, "lat_p50_us": 300.0,
            "lat_p99_us": 600.0, "lat_max_us": 900.0, "age_p50_ms": 1.0, "age_p99_ms": 2.0, "age_max_ms": 3.0,
            "pub_age_p50_ms": 1.0, "pub_age_p99_ms": 2.0, "pub_age_max_ms": 3.0, "rss_peak_mb": 45.0, "startup_s": 0.3,
            "poses": 1000, "imu_sent": 1000, "lost_ticks": 0, "kernel_drops": 0, "merged_imu": 0, "pos_err_mm": 0.6,
            "late_p99_us": 100.0, "valid": True, "overload_reason": None, "warnings": {}}


def test_the_config_file_reaches_the_floor_and_fusiond_alike(bench, monkeypatch, tmp_path, capsys):
    cfg = tmp_path / "shell.toml"
    cfg.write_text("[ingest]\ncoalesce_us = 700\n[fusion]\nrewind_dmp = false\n")
    calls = []

    def run_once(core, session, styluses, config, *rest, **kw):
        calls.append((core, config))
        return _run(5.0 if core == "hold" else 9.0)

    monkeypatch.setattr(bench, "run_once", run_once)
    monkeypatch.setattr(sys, "argv", ["daemon.py", "--only", "1x200", "--runs", "2", "--duration", "1",
                                      "--config", str(cfg)])
    bench.main()
    assert sorted(calls) == [("fusion", str(cfg))] * 2 + [("hold", str(cfg))] * 2
    assert "1.80x" in capsys.readouterr().out  # the side-by-side ratio of the two


def test_a_bad_config_file_is_refused_by_key_before_any_run(bench, monkeypatch, tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[ingest]\ncoalesce_us = -5\n")
    monkeypatch.setattr(bench, "run_once", lambda *a, **k: pytest.fail("a run started with a bad config"))
    monkeypatch.setattr(bench, "simulate", lambda *a: pytest.fail("a session was simulated with a bad config"))
    monkeypatch.setattr(sys, "argv", ["daemon.py", "--only", "1x200", "--config", str(cfg)])
    with pytest.raises(SystemExit) as exc:
        bench.main()
    msg = str(exc.value)
    assert "bad configuration" in msg and "ingest.coalesce_us" in msg and ">= 0" in msg
