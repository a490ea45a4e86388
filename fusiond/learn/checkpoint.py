"""Self-describing checkpoints of OCasLSTM / PCasLSTM and their Markdown model cards.

A checkpoint (``torch.save`` of plain types and tensors, loaded with
``weights_only=True``) holds everything needed to rebuild, judge and
reproduce a model: the model and training configs, the dataset window
config, normalisation stats, the data sources with their sha256, the git
revision of the code that trained it, training history and the test-split
metrics.  ``save_checkpoint`` writes ``NAME.md`` beside ``NAME.pt``.
"""

from __future__ import annotations

import datetime as _dt
import os
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from fusiond.learn.config import ModelConfig, TrainConfig
from fusiond.learn.models import build_model

CKPT_FORMAT = "fusiond-ckpt-1"


def git_revision(repo: str | os.PathLike | None = None) -> str:
    """``git describe --always --dirty`` of the code tree, or ``"unknown"`` outside git."""
    where = Path(repo) if repo else Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"],
            cwd=where, capture_output=True, text=True, timeout=10, check=True,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _plain(x):
    """numpy -> python lists/floats, recursively (weights_only loading accepts only plain types)."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


@dataclass
class Checkpoint:
    """Contents of a checkpoint file.

    Parameters
    ----------
    name : str
        Model name (file stem).
    model : ModelConfig
    train : TrainConfig
    state_dict : dict
        Module weights and normalisation buffers.
    window : dict
        The dataset's WindowConfig as a dict.
    stats : dict
        ``feat_mean``, ``feat_std`` (feature units), ``y_mean``, ``y_std`` (label units) as lists.
    sources : list of dict
        ``path``, ``sha256``, ``samples`` per recording.
    metrics : dict
        Test-split metrics (see ``train.evaluate``).
    history : list of dict
        Per-epoch ``train_loss``, ``val_loss``, ``seconds``.
    git_rev : str
    created : str
        ISO UTC time of the save.
    """

    name: str
    model: ModelConfig
    train: TrainConfig
    state_dict: dict
    window: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    sources: list = field(default_factory=list)
    metrics: dict = field(default_factory=dict)
    history: list = field(default_factory=list)
    git_rev: str = "unknown"
    created: str = ""

    def build(self):
        """The torch model with these weights, in eval mode."""
        model = build_model(self.model)
        model.load_state_dict(self.state_dict)
        return model.eval()


def save_checkpoint(path: str | os.PathLike, ckpt: Checkpoint, card: bool = True) -> Path:
    """Write ``ckpt`` to ``path`` (and the model card ``path`` with ``.md``); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not ckpt.created:
        ckpt.created = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    blob = {
        "format": CKPT_FORMAT,
        "name": ckpt.name,
        "model": ckpt.model.to_dict(),
        "train": ckpt.train.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in ckpt.state_dict.items()},
        "window": _plain(ckpt.window),
        "stats": _plain(ckpt.stats),
        "sources": _plain(ckpt.sources),
        "metrics": _plain(ckpt.metrics),
        "history": _plain(ckpt.history),
        "git_rev": ckpt.git_rev,
        "created": ckpt.created,
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)
    if card:
        path.with_suffix(".md").write_text(model_card(ckpt))
    return path


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}; train one with `fusiond train ... --out {path}`")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path}: not a fusiond checkpoint (format {CKPT_FORMAT!r} expected)")
    return Checkpoint(
        name=blob["name"],
        model=ModelConfig.from_dict(blob["model"]),
        train=TrainConfig.from_dict(blob["train"]),
        state_dict=blob["state_dict"],
        window=blob.get("window", {}),
        stats=blob.get("stats", {}),
        sources=blob.get("sources", []),
        metrics=blob.get("metrics", {}),
        history=blob.get("history", []),
        git_rev=blob.get("git_rev", "unknown"),
        created=blob.get("created", ""),
    )


def _fmt3(v) -> str:
    try:
        return " / ".join(f"{float(x):.4g}" for x in v)
    except (TypeError, ValueError):
        return str(v)


def model_card(ckpt: Checkpoint) -> str:
    """A short Markdown description of the model: what, trained on what, how well."""
    mc, tc = ckpt.model, ckpt.train
    kind = "OCasLSTM (orientation)" if mc.target == "orientation" else "PCasLSTM (position)"
    unit = "deg, [dyaw, dpitch, droll]" if mc.target == "orientation" else "mm, [dx, dy, dz] ENU"
    lines = [
        f"# {ckpt.name}: {kind}",
        "",
        f"- created {ckpt.created} from code revision `{ckpt.git_rev}`",
        f"- shape: m={mc.m} IMU samples per cell, ratio n={mc.n}, k={mc.k} unit(s), hidden {mc.hidden} x "
        f"{mc.layers} layer(s), features `{mc.features}`"
        + (f", initialization `{mc.gamma}`" if mc.target == "position" else ""),
        f"- output: increment over one IMU step, {unit}",
        f"- training: Adam lr {tc.lr}, batch {tc.batch}, up to {tc.epochs} epochs (patience {tc.patience}), "
        f"seed {tc.seed}, stride {tc.stride}, loss weighting `{tc.loss_weighting}`, schedule `{tc.lr_schedule}`"
        + (f" (to {tc.lr_final:g} lr)" if tc.lr_schedule == "cosine" else ""),
    ]
    init = (ckpt.metrics or {}).get("fine_tuned_from")
    if init:
        lines.append(f"- fine-tuned from `{init.get('name')}` (code revision `{init.get('git_rev')}`), normalisation "
                     f"{'refitted' if tc.init_stats == 'refit' else 'kept'}")
        extra = [f"rehearsal {tc.rehearsal:g} x the training windows"
                 + (f" (at most {tc.rehearsal_max})" if tc.rehearsal_max else "")
                 + ", drawn afresh each epoch from the init's own training data" if tc.rehearsal > 0 else "", f"L2-SP {tc.l2sp:g}" if tc.l2sp > 0 else "",
                 f"weight average (decay {tc.ema:g} per step)" if tc.ema > 0 else "",
                 "half the training windows mirrored afresh each epoch" if getattr(tc, "augment", "none") == "mirror"
                 else "",
                 f"weights interpolated to {tc.wise:g} of the way from the init's" if tc.wise < 1 else ""]
        if any(extra):
            lines.append("- fine-tune: " + "; ".join(e for e in extra if e))
    if ckpt.history:
        best = min(ckpt.history, key=lambda h: h["val_loss"])
        secs = sum(h.get("seconds", 0.0) for h in ckpt.history)
        lines.append(
            f"- {len(ckpt.history)} epochs in {secs:.0f} s; best validation loss {best['val_loss']:.4g} "
            f"at epoch {best['epoch']}"
        )
    lines += ["", "## Data", ""]
    if ckpt.window:
        lines.append(f"- windows: {ckpt.window}")
    for s in ckpt.sources:
        lines.append(f"- `{s.get('path')}` sha256 `{str(s.get('sha256', ''))[:16]}...`, {s.get('samples')} samples")
    if not ckpt.sources:
        lines.append("- (no recorded sources: synthetic data)")
    m = ckpt.metrics
    if m:
        lines += ["", "## Test split", "", f"- windows: {m.get('windows')}"]
        lines.append(f"- MAE vs labels over n steps ({unit.split(',')[0]}): {_fmt3(m.get('mae_label', []))}")
        lines.append(f"- MAE vs truth over n steps: {_fmt3(m.get('mae_truth', []))}")
        if "mae_label_step" in m:
            lines.append(f"- MAE vs labels per IMU step (n-step MAE / n): {_fmt3(m['mae_label_step'])}")
        for i, u in enumerate(m.get("per_unit", []), 1):
            lines.append(f"- unit {i}: MAE vs labels {_fmt3(u.get('mae_label'))}, vs truth {_fmt3(u.get('mae_truth'))}")
        if "baseline_mae_label" in m:
            lines.append(f"- baseline ({m.get('baseline')}) MAE vs labels: {_fmt3(m['baseline_mae_label'])}")
    lines += [
        "",
        "## Use",
        "",
        f"`fusiond export {ckpt.name}.pt --out {ckpt.name}.onnx` writes the per-tick cell"
        + (" and the `-init` graph" if mc.target == "position" else "")
        + " with normalisation folded in, for `fusiond.core.cells`.",
        "",
    ]
    return "\n".join(lines)
