"""Shared helpers for the simulator tests: decoded streams of a session."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from fusiond.protocol.codec import decode


def decode_streams(session, dev: int = 0, unique: bool = True) -> dict:
    """Numpy arrays per stream of one stylus: imu/dmp/pos (seq, ts, tx, arrival, values) and truth.

    With ``unique`` each stream is sorted by seq and duplicates are dropped; otherwise arrival order.
    """
    out = {"imu": [], "dmp": [], "pos": [], "truth": []}
    for d in session.datagrams:
        m = decode(d.data)
        if m.dev != dev:
            continue
        out[d.stream].append((d, m))
    if unique:
        for k in ("imu", "dmp", "pos"):
            first = {}
            for d, m in out[k]:
                first.setdefault(m.seq, (d, m))
            out[k] = [first[q] for q in sorted(first)]
    res = {}
    imu = out["imu"]
    res["imu"] = {"seq": np.array([m.seq for _, m in imu]), "ts": np.array([m.ts for _, m in imu]),
                  "tx": np.array([m.tx for _, m in imu]), "arrival": np.array([d.arrival_us for d, _ in imu]),
                  "a": np.array([m.a for _, m in imu]), "g": np.array([m.g for _, m in imu])}
    dmp = out["dmp"]
    res["dmp"] = {"seq": np.array([m.seq for _, m in dmp]), "ts": np.array([m.ts for _, m in dmp]),
                  "tx": np.array([m.tx for _, m in dmp]), "arrival": np.array([d.arrival_us for d, _ in dmp]),
                  "q": np.array([m.q for _, m in dmp])}
    pos = out["pos"]
    res["pos"] = {"seq": np.array([m.seq for _, m in pos]), "ts": np.array([m.ts for _, m in pos]),
                  "tx": np.array([m.tx for _, m in pos]), "arrival": np.array([d.arrival_us for d, _ in pos]),
                  "p": np.array([m.p if m.p is not None else (np.nan,) * 3 for _, m in pos]),
                  "msgs": [m for _, m in pos]}
    tr = [msgpack.unpackb(d.data) for d in session.truth if d.dev == dev]
    res["truth"] = {k: np.array([r[k] for r in tr]) for k in ("ts", "imu_seq", "p", "q", "vel", "w")}
    return res


@pytest.fixture
def streams():
    return decode_streams
