"""The compiled clock aligner (fusiond/core/_clock.c) against the Python it stands in for (``ClockAlignerPy``).

Both are fed the same streams: drift and offset, random delays, late and reordered packets, bursts after a
stall, sender clocks that jump forward and back, restarts told by the caller (``realign``), sender times near
2^64 (the protocol's largest), several configurations.  After every observation the whole state must be
equal, the floats to the bit, and so must every mapped instant and residual.  Fixed seeds.
"""

from __future__ import annotations

import math
import os
import random

import pytest

from fusiond.core import clock
from fusiond.core.clock import ClockAlignerPy, ClockConfig

needs_build = pytest.mark.skipif(clock._clock is None, reason="fusiond.core._clock is not built")


def test_the_compiled_clock_aligner_is_built_and_used():
    """The venv of `make test` builds it; FUSIOND_PURE_PYTHON marks a deliberate pure run."""
    assert (clock._clock is not None and clock.ClockAligner is clock._clock.ClockAligner) or os.environ.get(
        "FUSIOND_PURE_PYTHON")


def _bits(x: float) -> str:
    return float(x).hex()


def _state_py(al: ClockAlignerPy) -> tuple:
    return (al._ref, list(al._idx), list(al._bt), list(al._bd), (al._count, al._min_t, al._max_t, al._run_sign),
            [tuple(p) for p in al._run], _bits(al._slope), _bits(al._t_a), _bits(al._d_a), al._seen, al._restarts,
            al._last_restart_at, al.ready, al.offset_us, _bits(al.drift_ppm), al.resets)


def _state_c(al) -> tuple:
    idx, bt, bd = al._bins
    return (al._ref, idx, bt, bd, al._counts, al._run, _bits(al._slope), _bits(al._t_a), _bits(al._d_a), al._seen,
            al._restarts, al._last_restart_at, al.ready, al.offset_us, _bits(al.drift_ppm), al.resets)


def _stream(rng: random.Random, n: int, s0: int, a0: int, period_us: int):
    """(op, sender, arrival): a sender clock with drift, delays, reordering, stalls and jumps."""
    drift = rng.uniform(-3e-4, 3e-4)
    s, a_base = s0, a0
    pending = []
    for i in range(n):
        s += period_us
        a_base += int(period_us / (1 + drift))
        r = rng.random()
        if r < 0.004:  # the sender clock jumps (a resync, a restart): forward or back, by up to seconds
            s += rng.choice([1, -1]) * rng.randint(60_000, 5_000_000)
        elif r < 0.006:  # a stall, then the packets come bunched
            a_base += rng.randint(50_000, 400_000)
        delay = int(rng.expovariate(1 / 300)) + (rng.randint(0, 80_000) if rng.random() < 0.01 else 0)
        item = ("update", s, a_base + delay)
        if rng.random() < 0.02:
            pending.append(item)  # reordered: comes later
            continue
        yield item
        if pending and rng.random() < 0.3:
            yield pending.pop(0)
        if rng.random() < 0.002:
            yield ("realign", s + rng.randint(-10**6, 10**6), a_base + delay)


_CONFIGS = [
    ClockConfig(),
    ClockConfig(window_s=0.5, bin_s=0.05, drift_span_s=0.2, jump_us=5_000, jump_count=3, ready_samples=2,
                ready_span_s=0.0),
    ClockConfig(window_s=1.0, bin_s=0.3, drift_span_s=1.0, max_drift_ppm=50.0, jump_us=2_000, jump_count=1),
]


@needs_build
@pytest.mark.parametrize("k", range(len(_CONFIGS)))
def test_compiled_clock_aligner_keeps_the_pythons_state_and_mapping_observation_by_observation(k):
    cfg = _CONFIGS[k]
    rng = random.Random(1000 + k)
    starts = [(1_000_000, 1_797_500_000_000_000, 1000), (0, 1_797_500_000_000_000, 5000),
              (2**64 - 10**9, 1_797_500_000_000_000, 1000),  # a sender clock near the protocol's largest
              (123, 10**12, 50_000)]
    restarts = 0
    for s0, a0, period in starts:
        py, c = ClockAlignerPy(cfg), clock._clock.ClockAligner(cfg)
        assert c.config is cfg
        with pytest.raises(RuntimeError):
            c.to_local(0)
        assert c.residual_us(1, 2) is None and py.residual_us(1, 2) is None
        for op, s, a in _stream(rng, 3000, s0, a0, period):
            getattr(py, op)(s, a)
            getattr(c, op)(s, a)
            assert _state_c(c) == _state_py(py), (op, s, a)
            for q in (s, s - 7_777, s + 123_456):
                assert c.to_local(q) == py.to_local(q)
            assert c.residual_us(s, a) == py.residual_us(s, a)
        restarts += py._restarts
    assert restarts > 5  # the streams did reach the jump and restart paths


@needs_build
def test_compiled_clock_aligner_refuses_integers_it_cannot_hold_rather_than_wrapping():
    c = clock._clock.ClockAligner()
    with pytest.raises(OverflowError):
        c.update(2**121, 0)
    c.update(10, 20)
    py = ClockAlignerPy()
    py.update(10, 20)
    assert c.to_local(10.9) == py.to_local(10.9) == 20  # int() of its argument, as the Python
    assert math.isfinite(c.drift_ppm)
