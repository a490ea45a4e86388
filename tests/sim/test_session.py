"""Sessions: determinism, decodability, ordering, drops and duplicates."""

from __future__ import annotations

from dataclasses import replace
from itertools import islice

import numpy as np
import pytest

from fusiond.protocol.codec import decode
from fusiond.protocol.limits import MAX_DATAGRAM
from fusiond.protocol.messages import Dmp, Imu, Pos
from fusiond.sim import SimConfig, iter_datagrams, simulate
from fusiond.sim.config import ConfigError, Range


def test_same_seed_gives_byte_identical_datagrams():
    a = simulate(5, 3.0, styluses=2)
    b = simulate(5, 3.0, styluses=2)
    assert [(d.arrival_us, d.stream, d.dev, d.ts, d.data) for d in a.datagrams] == \
           [(d.arrival_us, d.stream, d.dev, d.ts, d.data) for d in b.datagrams]
    assert [d.data for d in a.truth] == [d.data for d in b.truth]
    assert a.params == b.params


def test_other_seed_gives_other_session():
    a = simulate(5, 2.0)
    b = simulate(6, 2.0)
    assert {d.data for d in a.datagrams}.isdisjoint({d.data for d in b.datagrams})
    assert a.params != b.params


def test_shorter_session_is_a_prefix_and_styluses_are_independent():
    short = simulate(3, 2.0)
    long = simulate(3, 4.0, styluses=3)
    long0 = {d.data for d in long.datagrams if d.dev == 0}
    assert {d.data for d in short.datagrams} <= long0
    assert {d.data for d in short.truth} <= {d.data for d in long.truth}
    assert short.params[0] == long.params[0]


def test_every_datagram_decodes_and_is_in_arrival_order():
    s = simulate(8, 5.0, styluses=2, config=SimConfig(imu_rate_hz=1000.0))
    arrivals = [d.arrival_us for d in s.datagrams]
    assert arrivals == sorted(arrivals)
    assert [d.ts for d in s.truth] == sorted(d.ts for d in s.truth)
    kinds = {"imu": Imu, "dmp": Dmp, "pos": Pos}
    for d in s.datagrams:
        m = decode(d.data)
        assert isinstance(m, kinds[d.stream]) and m.dev == d.dev and m.ts == d.ts
        assert m.tx is not None and m.tx >= m.ts
        assert len(d.data) <= MAX_DATAGRAM


def test_iter_datagrams_matches_simulate_and_merges_truth():
    s = simulate(4, 3.0)
    it = list(iter_datagrams(4, duration_s=3.0))
    assert [d for d in it if d.stream != "truth"] == s.datagrams
    assert sorted((d.ts, d.data) for d in it if d.stream == "truth") == [(d.ts, d.data) for d in s.truth]
    assert [d.arrival_us for d in it] == sorted(d.arrival_us for d in it)


def test_endless_iterator_keeps_going_in_bounded_chunks():
    gen = iter_datagrams(2, styluses=1, duration_s=None)
    items = list(islice(gen, 40_000))  # ~1.3 min of data
    assert items[-1].arrival_us - items[0].arrival_us > 60e6
    arr = [d.arrival_us for d in items]
    assert arr == sorted(arr)


def test_one_truth_record_per_imu_instant_including_dropped_samples(streams):
    cfg = SimConfig()
    cfg = replace(cfg, inertial_net=replace(cfg.inertial_net, loss=Range(0.05, 0.05, 0.05)))
    s = simulate(9, 4.0, config=cfg)
    st = streams(s)
    imu_seq, truth_seq = st["imu"]["seq"], st["truth"]["imu_seq"]
    assert len(truth_seq) == 800 and np.all(np.diff(truth_seq) == 1)
    assert set(imu_seq) < set(truth_seq)
    assert 0.02 < 1 - len(imu_seq) / len(truth_seq) < 0.09  # drops leave visible seq gaps
    assert np.any(np.diff(imu_seq) > 1)


def test_duplicates_are_exact_copies_arriving_later(streams):
    cfg = SimConfig()
    cfg = replace(cfg, inertial_net=replace(cfg.inertial_net, duplicate=Range(0.02, 0.02, 0.02)))
    s = simulate(9, 4.0, config=cfg)
    raw = streams(s, unique=False)["imu"]
    seqs, counts = np.unique(raw["seq"], return_counts=True)
    assert counts.max() == 2 and (counts == 2).sum() > 5
    dup = seqs[counts == 2][0]
    copies = [d for d in s.datagrams if d.stream == "imu" and decode(d.data).seq == dup]
    assert copies[0].data == copies[1].data and copies[0].arrival_us <= copies[1].arrival_us


def test_bad_configuration_names_the_key():
    with pytest.raises(ConfigError, match="imu_rate_hz"):
        SimConfig(imu_rate_hz=300.0)
    with pytest.raises(ConfigError, match="dmp_rate_hz"):
        SimConfig(dmp_rate_hz=30.0)
    with pytest.raises(ConfigError, match=r"imu\.lever_arm_mm"):
        SimConfig(imu=replace(SimConfig().imu, lever_arm_mm=Range(90.0, 120.0, 60.0)))
    with pytest.raises(ValueError, match="seed"):
        simulate(-1, 1.0)


def test_imu_rate_up_to_one_kilohertz(streams):
    s = simulate(1, 2.0, config=SimConfig(imu_rate_hz=1000.0))
    st = streams(s)
    assert abs(len(st["imu"]["seq"]) - 2000) < 10
    assert np.median(np.diff(st["imu"]["ts"])) == pytest.approx(1000, abs=2)
