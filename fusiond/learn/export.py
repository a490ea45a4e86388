"""``fusiond export CKPT --out models/NAME.onnx``: a checkpoint to the daemon's ONNX graphs.

Writes, beside each other:

* ``NAME.onnx``: the per-tick cell, raw features in, physical one-step
  increment out (normalisation folded in).  Inputs ``x [B, m, F]`` (and, for
  position, ``aux [B, m, 3]`` mm), output ``dy [B, 3]``.
* ``NAME-init.onnx`` (position): the whole PCasLSTM, inputs ``x [B, N, F]``,
  ``gamma [B, N, 3]``, output ``aux [B, m, 3]`` (see ``fusiond/learn/models.py``).
* ``NAME.json``: the sidecar read by :func:`fusiond.core.cells.load_cells`.

The batch dimension is free.  The TorchScript exporter (``dynamo=False``) is
used: the dynamo exporter fixed the batch size to 1 for the LSTM here.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import torch

from fusiond.core.cells import SIDECAR_FORMAT, sha256_file
from fusiond.core.features import feature_names, feature_size
from fusiond.learn.checkpoint import Checkpoint, load_checkpoint
from fusiond.learn.models import CellGraph, PCasInit, PCasLSTM

OPSET = 17


def _export(module: torch.nn.Module, args: tuple, names: list[str], out_name: str, path: Path) -> None:
    dyn = {nm: {0: "batch"} for nm in names + [out_name]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and LSTM batch-first notes
        torch.onnx.export(
            module, args, str(path), input_names=names, output_names=[out_name],
            dynamic_axes=dyn, opset_version=OPSET, dynamo=False, do_constant_folding=True,
        )


def export_checkpoint(ckpt: Checkpoint | str | os.PathLike, out: str | os.PathLike) -> dict:
    """Export ``ckpt`` to ``out`` (``NAME.onnx``), its init graph and sidecar; returns the sidecar dict."""
    if not isinstance(ckpt, Checkpoint):
        ckpt = load_checkpoint(ckpt)
    out = Path(out)
    if out.suffix != ".onnx":
        raise ValueError(f"--out must name a .onnx file, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    name = out.stem
    cfg = ckpt.model
    model = ckpt.build()
    f = feature_size(cfg.features)
    m, big_n = cfg.m, cfg.window
    g = torch.Generator().manual_seed(0)
    files = {"cell": out.name}
    with torch.no_grad():
        if isinstance(model, PCasLSTM):
            _export(CellGraph(model).eval(), (torch.randn(2, m, f, generator=g), torch.randn(2, m, 3, generator=g)),
                    ["x", "aux"], "dy", out)
            init_path = out.with_name(f"{name}-init.onnx")
            _export(PCasInit(model).eval(), (torch.randn(2, big_n, f, generator=g), torch.randn(2, big_n, 3, generator=g)),
                    ["x", "gamma"], "aux", init_path)
            files["init"] = init_path.name
        else:
            _export(CellGraph(model).eval(), (torch.randn(2, m, f, generator=g),), ["x"], "dy", out)
    meta = {
        "format": SIDECAR_FORMAT,
        "kind": cfg.target,
        "name": name,
        "m": cfg.m,
        "n": cfg.n,
        "k": cfg.k,
        "N": big_n,
        "gamma": cfg.gamma if cfg.target == "position" else None,
        "hidden": cfg.hidden,
        "layers": cfg.layers,
        "features": {"layout": cfg.features, "size": f, "names": list(feature_names(cfg.features))},
        "output": "deg [dyaw, dpitch, droll] per IMU step" if cfg.target == "orientation"
        else "mm [dx, dy, dz] ENU per IMU step",
        "imu_rate_hz": training_imu_rate(ckpt.sources),
        "files": files,
        "sha256": {k: sha256_file(out.parent / v) for k, v in files.items()},
        "metrics": ckpt.metrics,
        # the full recipe: shape, optimiser, and the windows / label kinds (dmp_lag, pos_spline) the cell learned;
        # the daemon checks the label kinds and the rate against its FusionConfig (fusiond.core.recipe_check)
        "recipe": {"model": cfg.to_dict(), "train": ckpt.train.to_dict(), "window": dict(ckpt.window or {})},
        "checkpoint": {"name": ckpt.name, "git_rev": ckpt.git_rev, "created": ckpt.created,
                       "sources": ckpt.sources},
    }
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
    return meta


def training_imu_rate(sources) -> float | None:
    """Median IMU rate (Hz) of the training recordings, or None when a source does not say."""
    rates = [s.get("imu_rate_hz") for s in sources or []]
    if not rates or any(r is None for r in rates):
        return None
    return float(np.median(rates))


def _json_default(x):
    if isinstance(x, (np.ndarray, np.generic)):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def add_arguments(parser) -> None:
    parser.add_argument("checkpoint", help="checkpoint written by `fusiond train` (.pt)")
    parser.add_argument("--out", required=True, help="the per-tick graph to write, models/NAME.onnx")


def main(args) -> int:
    meta = export_checkpoint(args.checkpoint, args.out)
    for key, fname in meta["files"].items():
        print(f"{key:>5}: {Path(args.out).parent / fname}  sha256 {meta['sha256'][key][:16]}")
    print(f"sidecar: {Path(args.out).with_suffix('.json')}")
    return 0
