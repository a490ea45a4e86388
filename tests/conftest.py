"""Fixtures shared across the test tree: small exported cells, the shipped models, malformed datagrams.

Test modules cannot import a conftest in importlib mode, so helpers are handed
out through fixtures (``acc`` is a namespace of the malformed-datagram helpers).
"""

from __future__ import annotations

import math
import os
import types
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import settings

# fixed seeds everywhere: the property tests draw the same examples on every run (a failure is reproducible,
# and a red CI run is not a roll of the dice); HYPOTHESIS_PROFILE=explore draws new ones
settings.register_profile("fixed", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "fixed"))

from fusiond.protocol.codec import decode
from fusiond.protocol.limits import MAX_DATAGRAM, REASONS, UINT32_MAX, ProtocolError

REPO = Path(__file__).resolve().parent.parent
SHIPPED_MODELS = REPO / "models"


def _export_small_cells(d: Path) -> Path:
    """Small, untrained cells exported through the learning API (torch only here).

    The output scale ``y_std = 0.01`` keeps the untrained increments tiny, so the
    track stays close to the fixes and the numbers are stable across runs.
    """
    pytest.importorskip("torch")
    import torch

    from fusiond.learn.checkpoint import Checkpoint
    from fusiond.learn.config import ModelConfig, TrainConfig
    from fusiond.learn.export import export_checkpoint
    from fusiond.learn.models import build_model

    for name, cfg in {
        "orientation": ModelConfig("orientation", m=6, n=2, hidden=8, features="ag_up"),
        "position": ModelConfig("position", m=6, n=3, k=2, hidden=8, features="enu", gamma="uniform_velocity"),
    }.items():
        torch.manual_seed(0)
        model = build_model(cfg).eval()
        f = model.feat_mean.numel()
        model.set_stats(np.zeros(f), np.ones(f), np.zeros(3), np.full(3, 0.01))
        ck = Checkpoint(name=name, model=cfg, train=TrainConfig(), state_dict=model.state_dict(), metrics={})
        export_checkpoint(ck, d / f"{name}.onnx")
    return d


@pytest.fixture(scope="session")
def small_model_dir(tmp_path_factory) -> Path:
    """Directory of small untrained ONNX cells (orientation m=6 n=2, position m=6 n=3 k=2, hidden 8)."""
    return _export_small_cells(tmp_path_factory.mktemp("small-models"))


def shipped_models_present() -> bool:
    """True once ``models/orientation.onnx`` and ``models/position.onnx`` (and sidecars) are in the tree."""
    return all((SHIPPED_MODELS / f).is_file() for f in
               ("orientation.onnx", "orientation.json", "position.onnx", "position.json"))


@pytest.fixture(scope="session")
def shipped_model_dir() -> Path:
    """The shipped ``models/``; the test is skipped until the trained models are committed."""
    if not shipped_models_present():
        pytest.skip("the shipped models (models/orientation.onnx, models/position.onnx) are not committed yet")
    return SHIPPED_MODELS


# ----------------------------------------------------------------------------
# malformed datagrams

_PAYLOAD = {"imu": "a", "dmp": "q", "pos": "p"}


def corrupt(data: bytes, reason: str, dev: int | None = None, seq_step: int = 1) -> bytes:
    """A malformed variant of a valid sensor datagram, rejected by the codec with exactly ``reason``.

    The header is kept realistic: same type and stylus (or ``dev`` when given),
    the *next* ``seq`` (``seq + seq_step``) and a later ``ts``, so that if the
    daemon ever let it through it would displace the genuine next sample and
    change the poses.

    Parameters
    ----------
    data : bytes
        A valid imu / dmp / pos datagram.
    reason : str
        One of :data:`fusiond.protocol.limits.REASONS`.
    dev : int, optional
        Stylus id to claim (default: the original's).
    seq_step : int
        Added to ``seq`` (mod 2^32).

    Returns
    -------
    bytes
        The malformed datagram; checked against :func:`fusiond.protocol.codec.decode`.
    """
    d = msgpack.unpackb(data, raw=False, strict_map_key=False)
    t = d["t"]
    key = _PAYLOAD[t]
    if dev is not None:
        d["dev"] = dev
    d["seq"] = (d["seq"] + seq_step) & UINT32_MAX
    d["ts"] = d["ts"] + 5_000  # us
    good = list(d[key]) if d.get(key) is not None else [0.0, 0.0, 0.0]
    if reason == "bad_msgpack":
        out = msgpack.packb(d)[:-3]  # cut inside the last value: incomplete input
    elif reason == "not_a_map":
        out = msgpack.packb(list(d.values()))
    elif reason == "bad_version":
        out = msgpack.packb({**d, "v": 2})
    elif reason == "unknown_type":
        out = msgpack.packb({**d, "t": t + "2"})
    elif reason == "missing_key":
        out = msgpack.packb({k: v for k, v in d.items() if k != key})
    elif reason == "bad_type":
        out = msgpack.packb({**d, key: "fast"})
    elif reason == "non_finite":
        out = msgpack.packb({**d, key: [math.nan] + good[1:]})
    elif reason == "out_of_range":
        bad = {"imu": [1.0e4, 0.0, 0.0], "dmp": [2.0, 0.0, 0.0, 0.0], "pos": [5.0e3, 0.0, 0.0]}[t]
        out = msgpack.packb({**d, key: bad})
    elif reason == "too_large":
        out = msgpack.packb({**d, "pad": "x" * (MAX_DATAGRAM + 100)})
    else:
        raise ValueError(f"unknown rejection reason {reason!r}; expected one of {REASONS}")
    try:
        decode(out)
    except ProtocolError as exc:
        assert exc.reason == reason, f"corrupt({reason!r}) made a {exc.reason!r} datagram"
        return out
    raise AssertionError(f"corrupt({reason!r}) made a datagram that decodes")


@dataclass(frozen=True)
class Item:
    """One datagram of a stream: topic, arrival on the daemon clock (us), sender ts (us), bytes."""

    stream: str
    log_time_us: int
    publish_time_us: int
    data: bytes


def interleave_malformed(items, fraction: float = 0.1, seed: int = 0, dev: int | None = None,
                         from_dev: int | None = None):
    """Insert malformed copies after randomly chosen sensor datagrams, every reason in turn.

    Parameters
    ----------
    items : list of Item-like (``stream``, ``log_time_us``, ``publish_time_us``, ``data``)
        The clean stream in arrival order.
    fraction : float
        Malformed datagrams added per clean sensor datagram (0.1: 10 %).
    seed : int
        Seed of the choice of positions.
    dev : int, optional
        Stylus id the malformed ones claim (default: their source's).
    from_dev : int, optional
        Only corrupt datagrams of this stylus.

    Returns
    -------
    (list of Item, dict of str to int)
        The interleaved stream (each malformed one right after its source, at
        the same arrival time) and how many were injected per reason.
    """
    items = list(items)
    rng = np.random.default_rng(seed)
    idx = [i for i, it in enumerate(items) if it.stream in _PAYLOAD
           and (from_dev is None or msgpack.unpackb(it.data, raw=False)["dev"] == from_dev)]
    n_bad = int(round(fraction * sum(1 for it in items if it.stream in _PAYLOAD)))
    chosen = sorted(rng.choice(idx, size=n_bad, replace=False).tolist())
    counts = dict.fromkeys(REASONS, 0)
    out: list[Item] = []
    j = 0
    for i, it in enumerate(items):
        out.append(it)
        while j < len(chosen) and chosen[j] == i:
            reason = REASONS[j % len(REASONS)]
            counts[reason] += 1
            out.append(Item(it.stream, it.log_time_us, it.publish_time_us, corrupt(it.data, reason, dev)))
            j += 1
    return out, counts


def session_items(session) -> list[Item]:
    """A simulated session's sensor datagrams and truth records as Items, in the order the recorder writes them."""
    return [Item(d.stream, d.arrival_us, d.ts, d.data) for d in session.datagrams]


def write_items(path, items, metadata: dict | None = None) -> Path:
    """Write Items to an MCAP recording (sensor topics as given)."""
    from fusiond.recording import RecordingWriter

    with RecordingWriter(path, metadata or {}) as w:
        for it in items:
            w.write(it.stream, it.data, it.log_time_us, it.publish_time_us)
    return Path(path)


@pytest.fixture(scope="session")
def acc():
    """The malformed-datagram helpers above as one namespace."""
    return types.SimpleNamespace(corrupt=corrupt, interleave_malformed=interleave_malformed, Item=Item,
                                 session_items=session_items, write_items=write_items,
                                 shipped_models_present=shipped_models_present)
