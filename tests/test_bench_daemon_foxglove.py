"""``bench/daemon.py --foxglove``: the live view off / on in pairs of runs, the order alternating, per-pair ratios and
their medians against issue 14's 5 % targets (the runs themselves stubbed: what the bench makes of them)."""

from __future__ import annotations

import importlib.util
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def bench():
    spec = importlib.util.spec_from_file_location("bench_daemon", ROOT / "bench" / "daemon.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(main_pct: float, p99_us: float, valid: bool = True) -> dict:
    return {"cpu_main_pct": main_pct, "cpu_threads_pct": main_pct + 0.1, "cpu_pct": main_pct + 0.1, "cpu_sys_pct": 0.5,
            "lat_p50_us": 300.0, "lat_p99_us": p99_us, "lat_max_us": p99_us, "age_p50_ms": 1.0, "age_p99_ms": 2.0,
            "age_max_ms": 3.0, "pub_age_p50_ms": 1.0, "pub_age_p99_ms": 2.0, "pub_age_max_ms": 3.0, "rss_peak_mb": 45.0,
            "startup_s": 0.3, "poses": 1000, "imu_sent": 1000, "lost_ticks": 0, "kernel_drops": 0, "merged_imu": 0,
            "pos_err_mm": 0.6, "late_p99_us": 100.0 if valid else 2000.0, "valid": valid, "view_cpu_pct": 1.5,
            "client_cpu_pct": 1.0, "feed_cpu_pct": 0.2, "view_frames": 400, "view_dropped": 0, "view_messages": 1700, "settled_s": 2.0}


def _compare(bench, monkeypatch, capsys, results: dict, pairs: int):
    """Run main_foxglove over stubbed runs: ``results[(pair, side)]`` -> a run's figures; the calls' order and the
    printed lines."""
    calls = []

    def run_once(core, session, styluses, config, slow, hog, sched, foxglove=False, settle_s=0.0):
        calls.append((session, "on" if foxglove else "off"))
        return results[calls[-1]]

    monkeypatch.setattr(bench, "run_once", run_once)
    monkeypatch.setattr(bench, "simulate", lambda seed, *a: seed - 101)  # the pair's session: its number
    args = types.SimpleNamespace(only=["1x200"], runs=pairs, duration=1.0, config=None, sched=None, seed=101)
    rc = bench.main_foxglove(args)
    return rc, calls, capsys.readouterr().out.splitlines()


def test_pairs_alternate_the_order_on_the_same_session_and_the_targets_are_the_median_pair_ratios(bench, monkeypatch,
                                                                                                    capsys):
    off = {(i, "off"): _run(10.0, 1000.0) for i in range(4)}
    on_main, on_p99 = [10.2, 10.9, 10.3, 10.1], [1200.0, 1000.0, 1040.0, 900.0]  # main ratios 1.02 1.09 1.03 1.01
    on = {(i, "on"): _run(on_main[i], on_p99[i]) for i in range(4)}
    rc, calls, out = _compare(bench, monkeypatch, capsys, {**off, **on}, 4)
    assert calls == [(0, "off"), (0, "on"), (1, "on"), (1, "off"), (2, "off"), (2, "on"), (3, "on"), (3, "off")]
    (cpu,) = [ln for ln in out if "the tick path's CPU" in ln]
    (lat,) = [ln for ln in out if "MET" in ln and "lat p99" in ln]
    assert cpu.strip().startswith("MET ") and "median of 4 pairs 1.025x" in cpu and "spread 1.010-1.090" in cpu
    assert "1 of 4 pairs above 1.05: not resolved" in cpu
    assert lat.strip().startswith("MET ") and "median of 4 pairs 1.020x" in lat and "spread 0.900-1.200" in lat
    assert "1 of 4 pairs above 1.05: not resolved" in lat
    assert rc == 0


def test_a_pair_with_an_invalid_run_is_dropped_and_named_and_an_unmet_target_fails(bench, monkeypatch, capsys):
    results = {(0, "off"): _run(10.0, 1000.0), (0, "on"): _run(12.0, 1000.0, valid=False),
               (1, "on"): _run(11.0, 1300.0), (1, "off"): _run(10.0, 1000.0)}
    rc, _, out = _compare(bench, monkeypatch, capsys, results, 2)
    assert any("pair 1 DROPPED" in ln and "view-on run" in ln for ln in out)
    assert any("1 of 2 pair(s) kept" in ln for ln in out)
    (cpu,) = [ln for ln in out if "the tick path's CPU" in ln]
    assert cpu.strip().startswith("NOT MET") and "median of 1 pairs 1.100x" in cpu  # the dropped pair's 1.2 unused
    assert "one pair: nothing resolved" in cpu
    assert rc == 1


def test_a_target_is_resolved_only_when_every_pair_lies_on_one_side_of_the_bound(bench):
    line, ok = bench._verdict([1.01, 1.02, 1.00, 1.03, 0.99, 1.04], "x")
    assert ok and line.startswith("MET ") and "met, resolved at 97 %" in line  # 1 - 2 / 2**6
    line, ok = bench._verdict([1.06, 1.10, 1.07, 1.20, 1.09, 1.08], "x")
    assert not ok and line.startswith("NOT MET") and "not met, resolved at 97 %" in line
    line, ok = bench._verdict([1.01, 1.02, 1.00, 1.03, 0.99, 1.30], "x")
    assert ok and "1 of 6 pairs above 1.05: not resolved" in line


def test_with_more_pairs_the_median_interval_resolves_a_target_a_stray_pair_would_not(bench):
    # 12 pairs: the 3rd smallest and 3rd largest bound the median at 1 - 2 P(B(12, 1/2) <= 2) = 96 %
    assert bench._median_interval(12) == (3, pytest.approx(100.0 * (1.0 - 2.0 * (1 + 12 + 66) / 4096)))
    assert bench._median_interval(6)[0] == 1 and bench._median_interval(9)[0] == 2
    values = [1.01, 1.02, 1.00, 1.03, 0.99, 1.04, 1.06, 1.02, 1.03, 1.01, 1.08, 1.00]  # two pairs above 1.05
    line, ok = bench._verdict(values, "x")
    assert ok and "[1.000-1.040]" in line and "met, resolved at 96 %" in line
    line, ok = bench._verdict(values[:-3] + [1.07, 1.09, 1.06], "x")  # now the 3rd largest is above the bound
    assert ok and "not resolved" in line
    line, ok = bench._verdict([v + 0.1 for v in values], "x")
    assert not ok and "not met, resolved at 96 %" in line
