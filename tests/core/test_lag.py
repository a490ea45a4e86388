"""DmpLagEstimator: the DMP's lag behind the gyro, recovered from rotations alone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusiond.core.dmplag import DmpLagEstimator


def _rotation_session(lag_us: float, seconds: float = 4.0, seed: int = 0):
    """Body rate w(t) (rad/s, a few sines per axis), 200 Hz gyro ticks and 100 Hz DMP quaternions lagging by lag_us."""
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.3, 3.0, (3, 3))
    a = rng.uniform(0.1, 0.6, (3, 3))
    ph = rng.uniform(0, 2 * math.pi, (3, 3))

    def w(t):
        return np.array([np.sum(a[i] * np.sin(2 * math.pi * f[i] * t + ph[i])) for i in range(3)])

    dt = 2.5e-4  # fine integration of the true orientation
    ts = np.arange(0.0, seconds, dt)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    qs = np.empty((ts.size, 4))
    for k, t in enumerate(ts):
        qs[k] = q
        wx, wy, wz = w(t) * dt * 0.5
        dq = np.array([1.0, wx, wy, wz])
        q = np.array([q[0] * dq[0] - q[1] * dq[1] - q[2] * dq[2] - q[3] * dq[3],
                      q[0] * dq[1] + q[1] * dq[0] + q[2] * dq[3] - q[3] * dq[2],
                      q[0] * dq[2] - q[1] * dq[3] + q[2] * dq[0] + q[3] * dq[1],
                      q[0] * dq[3] + q[1] * dq[2] - q[2] * dq[1] + q[3] * dq[0]])
        q /= np.linalg.norm(q)
    gyro_t = np.arange(0.0, seconds, 0.005)
    dmp_t = np.arange(0.1, seconds, 0.010)
    events = [(int(t * 1e6), 0, w(t)) for t in gyro_t]
    for t in dmp_t:
        k = int(round((t - lag_us * 1e-6) / dt))  # nearest fine step (0.25 ms)
        events.append((int(t * 1e6) + 1, 1, tuple(qs[k])))
    return sorted(events, key=lambda e: (e[0], e[1]))


@pytest.mark.parametrize("lag_ms", [2.0, 7.5, 14.0])
def test_lag_estimator_recovers_a_known_dmp_lag(lag_ms):
    est = DmpLagEstimator(prior_us=0.0)
    for t, kind, v in _rotation_session(lag_ms * 1e3):
        if kind == 0:
            est.gyro(t, v)
        else:
            est.dmp(t, v)
    assert est.ready
    assert est.lag_us == pytest.approx(lag_ms * 1e3, abs=700)


def test_lag_estimator_keeps_its_prior_until_ready():
    est = DmpLagEstimator(prior_us=5000.0, min_updates=10_000)
    for t, kind, v in _rotation_session(9000.0, seconds=2.0):
        (est.gyro if kind == 0 else est.dmp)(t, v)
    assert not est.ready and est.lag_us == 5000.0


def test_lag_comparisons_over_the_neighbouring_samples_equal_those_over_the_whole_gyro_ring(monkeypatch):
    import numpy

    from fusiond.core import dmplag

    class WholeRing:  # np.interp over every kept sample, as before the window was narrowed: the reference
        @staticmethod
        def bisect_right(t, x, lo, hi):
            return lo + 1

        @staticmethod
        def bisect_left(t, x, lo, hi):
            return hi - 1

    monkeypatch.setattr(dmplag, "_compare_c", None)  # the numpy reference's window (the compiled one: below)
    events = _rotation_session(8000.0, seconds=6.0, seed=4)
    runs = []
    for patch in (False, True):
        if patch:
            monkeypatch.setattr(dmplag, "bisect", WholeRing)
        est = DmpLagEstimator(prior_us=0.0)
        for t, kind, v in events:
            (est.gyro if kind == 0 else est.dmp)(t, v)
        runs.append((est.S.copy(), est.lag_us, est.updates))
    (s_new, lag_new, n_new), (s_ref, lag_ref, n_ref) = runs
    assert n_new == n_ref > 100 and numpy.array_equal(s_new, s_ref) and lag_new == lag_ref


@pytest.mark.parametrize("lag_ms, seed", [(3.0, 1), (11.0, 2)])
def test_compiled_lag_comparison_gives_the_numpy_reference_bit_for_bit(monkeypatch, lag_ms, seed):
    from fusiond.core import dmplag

    if dmplag._compare_c is None:
        pytest.skip("fusiond.core._dmplag is not built (setup.py)")
    events = _rotation_session(lag_ms * 1e3, seconds=5.0, seed=seed)
    ests = [DmpLagEstimator(prior_us=0.0, min_updates=5), DmpLagEstimator(prior_us=0.0, min_updates=5)]
    compared = 0
    for t, kind, v in events:
        for i, est in enumerate(ests):
            if i == 1:
                monkeypatch.setattr(dmplag, "_compare_c", None)  # the reference
            (est.gyro if kind == 0 else est.dmp)(t, v)
            monkeypatch.undo()
        c, r = ests
        assert c.updates == r.updates and c.lag_us == r.lag_us
        assert c.S.tobytes() == r.S.tobytes()  # every sum, bit for bit
        compared += kind
    assert compared > 400 and ests[0].updates > 80 and ests[0].ready
    assert type(ests[0].lag_us) is float


def test_compiled_lag_comparison_leaves_the_sums_alone_when_the_gyro_does_not_cover_the_interval():
    from fusiond.core import dmplag

    if dmplag._compare_c is None:
        pytest.skip("fusiond.core._dmplag is not built (setup.py)")
    est = DmpLagEstimator()
    t = [float(i * 5000) for i in range(2 * est.size)]  # the ring: 0 .. 0.635 s, the newest 128 at p = 0
    G = [[0.0] * (2 * est.size) for _ in range(3)]
    before = est.S.tobytes()
    # an interval that ends after the newest gyro sample for the smallest lag (-5 ms)
    assert dmplag._compare_c(t, *G, 0, est.size, 600_000, 640_000, 0.1, 0.0, 0.0, est.cands, est.S, 0.998) is None
    assert est.S.tobytes() == before
    assert dmplag._compare_c(t, *G, 0, est.size, 100_000, 200_000, 0.1, 0.0, 0.0, est.cands, est.S, 0.998) == -5000.0
    assert est.S[0] == pytest.approx(0.01) and est.S.tobytes() != before  # covered: r^2 added to every candidate
    with pytest.raises(TypeError, match="float64"):
        dmplag._compare_c(t, *G, 0, est.size, 100_000, 200_000, 0.1, 0.0, 0.0, est.cands, bytearray(8), 0.998)
