"""Status counters: stream rates and latency percentiles with explicit times."""

from fusiond.service.stats import LatencyWindow, SourceStats, new_reason_counts


def test_rate_is_measured_over_a_window_and_falls_to_zero_when_the_stream_stops():
    s = SourceStats(window_us=1_000_000)
    for k in range(401):  # 200 Hz for 2 s
        s.add(k * 5_000)
    assert s.packets == 401
    assert abs(s.rate_hz(2_000_000) - 200.0) < 1.0
    assert s.to_dict(2_010_000)["last_age_ms"] == 10.0
    assert s.rate_hz(4_500_000) == 0.0


def test_latency_window_reports_percentiles_of_the_last_values_only():
    w = LatencyWindow(size=100)
    for v in [10_000] * 100 + list(range(1, 101)):
        w.add(v)
    s = w.summary()
    assert s["n"] == 100 and s["max"] == 100 and s["p50"] in (50, 51) and 98 <= s["p99"] <= 100


def test_reason_counts_cover_codec_and_service_reasons():
    r = new_reason_counts()
    assert {"bad_msgpack", "out_of_range", "not_allowed", "too_many_subscribers"} <= set(r)
    assert not any(r.values())


def test_latency_percentiles_are_numpy_percentiles_rounded_on_any_window():
    import numpy as np

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 10, 99, 100, 101, 4096):
        w = LatencyWindow(size=4096)
        vals = rng.integers(50, 20_000, size=n)
        if n == 10:
            vals[:] = 700  # all equal
        for v in vals:
            w.add(int(v))
        s = w.summary()
        p50, p99 = np.percentile(vals, [50, 99])
        assert (s["p50"], s["p99"], s["max"], s["n"]) == (int(round(p50)), int(round(p99)), int(vals.max()), n)
