"""Behaviour of the lower-envelope clock aligner (online and offline), with explicit times."""

from __future__ import annotations

import numpy as np
import pytest

from fusiond.core import clock
from fusiond.core.clock import ClockAligner, ClockConfig
from fusiond.core.clock_fit import fit_clock

T0 = 1_700_000_000_000_000  # daemon clock at the start, us
MIN_DELAY = 300  # us, constant part of the latency (not separable from the offset)


def sender_series(
    seconds: float,
    rate_hz: float,
    offset_us: int,
    drift_ppm: float,
    jitter_mean_us: float = 500.0,
    seed: int = 0,
    t_start: int = T0,
):
    """True instants, sender clock readings and arrivals of a periodic sender.

    sender(T) = T - offset + drift * (T - T0)   (the sender clock runs fast for drift > 0)
    arrival   = T + MIN_DELAY + Exp(jitter_mean)
    """
    rng = np.random.default_rng(seed)
    n = int(seconds * rate_hz)
    true = t_start + np.round(np.arange(n) * 1e6 / rate_hz).astype(np.int64)
    sender = true - offset_us + np.round(drift_ppm * 1e-6 * (true - T0)).astype(np.int64)
    arrival = true + MIN_DELAY + np.round(rng.exponential(jitter_mean_us, n)).astype(np.int64)
    return true, sender, arrival


def feed(al: ClockAligner, sender, arrival):
    for s, a in zip(sender.tolist(), arrival.tolist()):
        al.update(s, a)


def test_converges_to_offset_and_drift_under_jitter():
    true, sender, arrival = sender_series(10.0, 200.0, offset_us=-123_456_789, drift_ppm=80.0)
    al = ClockAligner()
    feed(al, sender, arrival)
    assert al.ready
    # mapping error of the last 2 s of samples: true instant + constant minimum latency
    err = np.array([al.to_local(s) for s in sender[-400:].tolist()]) - (true[-400:] + MIN_DELAY)
    assert np.max(np.abs(err)) < 100, np.max(np.abs(err))
    assert abs(al.drift_ppm - 80.0) < 20.0, al.drift_ppm
    # offset = daemon - sender at the newest sample = offset - drift * elapsed + min latency
    expected = -123_456_789 - 80.0e-6 * (true[-1] - T0) + MIN_DELAY
    assert abs(al.offset_us - expected) < 100
    assert al.resets == 0


def test_not_ready_before_enough_samples_and_to_local_raises_without_data():
    al = ClockAligner()
    assert not al.ready
    with pytest.raises(RuntimeError, match="before any update"):
        al.to_local(T0)
    al.update(T0, T0 + 500)
    assert not al.ready
    assert al.to_local(T0 + 10) == T0 + 510


def test_one_second_late_packet_does_not_move_the_estimate():
    true, sender, arrival = sender_series(5.0, 200.0, offset_us=5_000_000, drift_ppm=-30.0, seed=1)
    al = ClockAligner()
    feed(al, sender[:800], arrival[:800])
    before = (al.offset_us, al.drift_ppm, al.to_local(int(sender[799])))
    # a packet sampled 1 s ago that only arrives now
    al.update(int(sender[600]), int(arrival[799]) + 1)
    al.update(int(sender[799]) + 1000, int(arrival[799]) + 1_000_000)  # and a fresh one 1 s late
    after = (al.offset_us, al.drift_ppm, al.to_local(int(sender[799])))
    assert after == before
    feed(al, sender[800:], arrival[800:])
    err = al.to_local(int(sender[-1])) - (true[-1] + MIN_DELAY)
    assert abs(err) < 100 and al.resets == 0


def test_burst_after_network_stall_is_not_a_clock_jump():
    true, sender, arrival = sender_series(6.0, 200.0, offset_us=0, drift_ppm=0.0, seed=2)
    arrival = arrival.copy()
    # packets sampled during 0.3 s are held and released together at the end of the stall
    stall = slice(600, 660)
    arrival[stall] = arrival[660] - 100 + np.arange(60)
    order = np.argsort(arrival, kind="stable")
    al = ClockAligner()
    feed(al, sender[order], arrival[order])
    assert al.resets == 0
    assert abs(al.to_local(int(sender[-1])) - (true[-1] + MIN_DELAY)) < 100


@pytest.mark.parametrize("jump_us", [400_000, -400_000, -3_000_000_000, 60_000])
def test_sender_clock_jump_reconverges_within_one_second(jump_us):
    # 20 Hz sender (the slowest stream) with 50 ppm drift; its clock jumps by jump_us at 5 s
    true, sender, arrival = sender_series(8.0, 20.0, offset_us=77_000, drift_ppm=50.0, seed=3)
    sender = sender.copy()
    k = 100  # 5 s at 20 Hz
    sender[k:] += jump_us
    if jump_us < -T0 // 2:
        sender[k:] = np.maximum(sender[k:], 0)
    al = ClockAligner()
    errs = []
    for i, (s, a) in enumerate(zip(sender.tolist(), arrival.tolist())):
        al.update(s, a)
        errs.append(al.to_local(s) - (int(true[i]) + MIN_DELAY))
    errs = np.array(errs)
    assert np.max(np.abs(errs[k - 40:k])) < 200  # converged before the jump
    assert np.max(np.abs(errs[k + 20:])) < 300, errs[k:k + 30]  # within 1 s (20 packets) after it
    assert al.resets == 1
    assert abs(al.drift_ppm - 50.0) < 40.0  # the drift estimate survives the jump


def test_backwards_clock_jump_at_200_hz_with_tx_stamps():
    true, sender, arrival = sender_series(6.0, 200.0, offset_us=10_000, drift_ppm=0.0, seed=4)
    sender = sender.copy()
    k = 600
    sender[k:] -= 2_000_000  # the sender resynchronised its clock 2 s backwards
    al = ClockAligner()
    feed(al, sender[:k + 200], arrival[:k + 200])  # 1 s after the jump
    assert al.resets == 1 and al.ready
    assert abs(al.to_local(int(sender[k + 199])) - (true[k + 199] + MIN_DELAY)) < 200


def test_to_local_is_monotone_in_its_input():
    true, sender, arrival = sender_series(3.0, 200.0, offset_us=1234, drift_ppm=900.0, seed=5)
    al = ClockAligner()
    feed(al, sender, arrival)
    base = int(sender[-1])
    xs = np.arange(base - 5_000_000, base + 5_000_000, 997)
    ys = np.array([al.to_local(int(x)) for x in xs])
    assert np.all(np.diff(ys) >= 0)
    # and one microsecond at a time over a stretch where rounding could bite
    ys1 = np.array([al.to_local(base + i) for i in range(5000)])
    assert np.all(np.diff(ys1) >= 0)


def test_bad_config_names_the_key():
    with pytest.raises(ValueError, match="jump_count"):
        ClockConfig(jump_count=0)
    with pytest.raises(ValueError, match="window_s"):
        ClockConfig(window_s=0.1, bin_s=0.1)


def test_fit_clock_recovers_offset_and_drift_of_a_recording():
    true, sender, arrival = sender_series(120.0, 100.0, offset_us=-42_000, drift_ppm=-60.0, seed=6)
    fit = fit_clock(sender, arrival)
    err = fit.to_local(sender) - (true + MIN_DELAY)
    assert fit.resets == 0
    assert np.max(np.abs(err)) < 60, np.max(np.abs(err))
    assert abs(fit.drift_ppm + 60.0) < 2.0
    assert fit.to_local(sender).dtype == np.int64


def test_fit_clock_follows_a_slowly_changing_drift():
    # drift ramps from 0 to 40 ppm over 3 minutes: offset error of a single line would be ~0.9 ms
    rng = np.random.default_rng(7)
    n = 180 * 50
    true = T0 + np.arange(n, dtype=np.int64) * 20_000
    tt = (true - T0) / 1e6
    sender = true - np.round(0.5 * 40e-6 / 180.0 * tt**2 * 1e6).astype(np.int64)
    arrival = true + MIN_DELAY + np.round(rng.exponential(400.0, n)).astype(np.int64)
    fit = fit_clock(sender, arrival)
    err = fit.to_local(sender) - (true + MIN_DELAY)
    assert np.max(np.abs(err)) < 150, np.max(np.abs(err))


def test_fit_clock_splits_at_a_clock_jump():
    true, sender, arrival = sender_series(40.0, 200.0, offset_us=0, drift_ppm=20.0, seed=8)
    sender = sender.copy()
    k = 4000
    sender[k:] -= 5_000_000
    fit = fit_clock(sender, arrival)
    assert fit.resets == 1
    assert fit.segments[1].start == k
    err = fit.to_local(sender, index=np.arange(sender.size)) - (true + MIN_DELAY)
    assert np.max(np.abs(err)) < 100
    with pytest.raises(ValueError, match="equal-length"):
        fit_clock(sender[:3], arrival[:2])


def test_aligner_maps_simulated_controller_traffic_to_true_sample_instants():
    # the simulator's LAN model (base delay + exponential jitter, loss, duplicates) and clocks
    import msgpack

    from fusiond.protocol.codec import decode
    from fusiond.sim import simulate

    s = simulate(21, 6.0)
    truth_ts = {}
    for d in s.truth:
        r = msgpack.unpackb(d.data)
        truth_ts[r["imu_seq"]] = r["ts"]
    base = s.params[0]["inertial_net"]["base_delay_us"]
    al = ClockAligner()
    errs = []
    for d in s.datagrams:
        if d.stream != "imu":
            continue
        m = decode(d.data)
        al.update(m.tx if m.tx is not None else m.ts, d.arrival_us)
        if al.ready and (d.arrival_us - s.t0_us) > 3e6:
            errs.append(al.to_local(m.ts) - truth_ts[m.seq])
    errs = np.array(errs)
    # to_local(ts) = true sampling instant + the LAN's minimum delay (+ the sim's time-stamp jitter)
    assert errs.size > 400
    assert abs(np.median(errs) - base) < 150, (np.median(errs), base)
    assert np.percentile(np.abs(errs - np.median(errs)), 99) < 400
    assert abs(al.drift_ppm - s.params[0]["inertial_clock"]["drift_ppm"]) < 25
    assert al.resets == 0


def test_realign_maps_a_restarted_clock_at_once_and_keeps_the_drift():
    true, sender, arrival = sender_series(4.0, 200.0, offset_us=-5_000_000, drift_ppm=40.0)
    al = ClockAligner()
    feed(al, sender, arrival)
    drift = al.drift_ppm
    # the sender reboots: its clock starts again at 0.1 s, 0.5 s of true time later
    t_new = int(true[-1]) + 500_000
    s_new, a_new = 100_000, t_new + MIN_DELAY + 50
    assert al.residual_us(s_new, a_new) > 1_000_000  # far outside the old envelope
    al.realign(s_new, a_new)
    assert abs(al.to_local(s_new + 5000) - (t_new + 5000 + MIN_DELAY)) < 200  # mapped at once, not after a run
    assert al.resets == 1 and al.drift_ppm == drift
    assert abs(al.residual_us(s_new + 5000, t_new + 5000 + MIN_DELAY + 60)) < 100


# ---------------------------------------------------------------------------
# the compiled envelope fit (fusiond/core/_envelope.c) against the Python reference


def _envelope_points(rng, n: int, spread_us: int, slope: float, jitter_us: int, base: int = 0):
    ts = sorted(int(x) for x in rng.choice(spread_us, size=n, replace=False)) if n else []
    ds = [base + int(round(slope * t)) + int(rng.integers(0, jitter_us + 1)) for t in ts]
    return [base + t for t in ts], ds


@pytest.mark.skipif(clock._envelope_c is None, reason="the compiled envelope fit is not built")
@pytest.mark.parametrize("seed", range(12))
def test_compiled_envelope_fit_is_bit_identical_to_the_python(seed):
    rng = np.random.default_rng(seed)
    for n in (1, 2, 3, 5, 40, 41, 200):
        for slope in (0.0, 3e-5, -4e-5, 5e-3):  # the last beyond max_slope: clipped
            ts, ds = _envelope_points(rng, n, 4_000_000, slope, 500, base=int(rng.integers(-10**12, 10**12)))
            for prior, min_span in ((0.0, 1e6), (1e-5, 0.0), (2e-5, 1e12)):  # hull, hull from any span, prior slope
                want = clock.envelope_line(ts, ds, prior, 2e-3, min_span)
                got = clock._envelope_c(ts, ds, prior, 2e-3, min_span)
                assert got == want, (n, slope, prior, min_span)
                assert [type(x) for x in got] == [float, float, float]


@pytest.mark.skipif(clock._envelope_c is None, reason="the compiled envelope fit is not built")
def test_compiled_envelope_fit_declines_what_it_cannot_take_exactly_and_the_python_answers():
    big = 2 ** 60  # beyond 2^53: not exact as a double; the Python's integers are
    ts, ds = [0, 1_000_000, 2_000_000], [big, big + 10, big + 30]
    assert clock._envelope_c(ts, ds, 0.0, 2e-3, 1e6) is None
    assert clock._envelope_c([0.0, 1e6], [1.0, 2.0], 0.0, 2e-3, 1e6) is None  # floats: not the aligner's points
    assert clock._envelope_c([], [], 0.0, 2e-3, 1e6) is None
    assert clock._refit(ts, ds, 0.0, 2e-3, 1e6) == clock.envelope_line(ts, ds, 0.0, 2e-3, 1e6)
