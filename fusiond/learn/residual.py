"""Training data and training of the filter's residual cells (theta-increment learning of what strapdown misses).

For every recording the daemon's own core runs with the filter engine (no cells) and, tick by
tick in its forward pass, records the rows the residual cells will see at run time
(:func:`fusiond.core.residual.residual_row`: ENU acceleration and rate after the filter's
corrections, and the tick's strapdown increment).  The labels come from the sensors, not the
truth: the position label is the tip of the Rauch-Tung-Striebel smoother over the stylus's own
IMU, DMP and stereo (``WindowConfig(pos_spline="kalman")``), the orientation label the DMP
quaternion with its stamps moved back by the DMP's lag (``dmp_lag="estimate"``), both taken at
the filter's state instant (the tick minus the gyro's filter delay).  A window of N = m + n - 1
ticks is labelled with the residual of its last n steps::

    position:     (L(t_end) - L(t_end - n)) - sum of the n strapdown tip increments        (mm)
    orientation:  Log(Q(t_end - n)^-1 Q(t_end)) - sum of the n strapdown rotation vectors   (deg, body)

and a :class:`~fusiond.learn.models.ResidualCasLSTM` (n cells sharing one LSTM, summed) is
trained against it, as the paper trains OCasLSTM.  ``tools/train_residual.py`` holds the recipe.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from fusiond.learn.config import ModelConfig, TrainConfig

__all__ = ["capture", "residual_windows", "fit_residual", "ResidualSet"]


@dataclass
class ResidualSet:
    """Windows of one target: rows ``x [W, N, 9]`` and n-step residual labels ``y [W, 3]``, per split."""

    x: dict
    y: dict
    strapdown: dict  # the n-step strapdown increment of each window [W, 3] (the label minus the residual)


def capture(path, config=None) -> dict:
    """Run the filter core over a recording; per stylus the forward-pass rows at every tick.

    Returns
    -------
    dict
        ``{dev: {"t": int64 [K] tick instants (us), "o": float32 [K, 9], "p": float32 [K, 9]}}``.
    """
    from fusiond.core.fusion import Fusion, FusionConfig
    from fusiond.protocol.codec import decode
    from fusiond.protocol.limits import ProtocolError
    from fusiond.recording import read_datagrams

    class _NoCells:
        orientation = position = residual = None

    fusion = Fusion(config or FusionConfig(), _NoCells())
    logs: dict[int, list] = {}
    for d in read_datagrams(path, ("imu", "dmp", "pos")):
        try:
            msg = decode(d.data)
        except ProtocolError:
            continue
        dev = getattr(msg, "dev", None)
        if dev is not None and dev not in logs:
            logs[dev] = []
            fusion.tracker(dev).engine.capture = logs[dev]
        fusion.ingest(msg, d.log_time_us)
        fusion.settle()
    out = {}
    for dev, rows in logs.items():
        if rows:
            out[dev] = {"t": np.array([r[0] for r in rows], dtype=np.int64),
                        "o": np.stack([r[1] for r in rows]), "p": np.stack([r[2] for r in rows])}
    return out


def _labels(rec, dev: int, t_state: np.ndarray, target: str) -> np.ndarray:
    """Sensor labels at the filter's state instants: tip mm [K, 3] or orientation wxyz [K, 4] (NaN where undefined).

    ``rec``'s DMP stamps must already be at their motion instants (:func:`fusiond.learn.lag.shift_dmp_stamps`).
    """
    from fusiond.learn.labels import stylus_series
    from fusiond.learn.windows import WindowConfig

    cfg = WindowConfig(target="position" if target == "position" else "orientation", m=2, n=1, samples=None,
                       pos_spline="kalman", dmp_lag="estimate")
    s = stylus_series(rec, dev, cfg)
    if s is None:
        return np.full((t_state.size, 3 if target == "position" else 4), np.nan)
    if target == "position":
        return np.stack([np.interp(t_state, s.t, s.label[:, i], left=np.nan, right=np.nan) for i in range(3)], axis=1)
    from scipy.spatial.transform import Rotation, Slerp

    ok = np.all(np.isfinite(s.q), axis=1)
    out = np.full((t_state.size, 4), np.nan)
    if ok.sum() < 2:
        return out
    tq, qq = s.t[ok].astype(float), s.q[ok]
    inside = (t_state >= tq[0]) & (t_state <= tq[-1])
    slerp = Slerp(tq, Rotation.from_quat(qq[:, [1, 2, 3, 0]]))
    out[inside] = slerp(t_state[inside].astype(float)).as_quat()[:, [3, 0, 1, 2]]
    return out


def residual_windows(paths, target: str, m: int, n: int, delay_us: int, split=(8, 1, 1), stride: int = 1,
                     progress: bool = True, log=print, cache: dict | None = None) -> ResidualSet:
    """Windows and n-step residual labels of ``target`` from recordings (see the module docstring).

    ``cache`` (a dict) keeps each recording's :func:`capture` for the next target.
    """
    from fusiond.learn.lag import shift_dmp_stamps
    from fusiond.recording import load_recording

    big_n = m + n - 1
    parts = {k: ([], [], []) for k in ("train", "val", "test")}
    it = paths
    if progress:
        from tqdm import tqdm

        it = tqdm(paths, desc=f"residual {target}", unit="rec")
    for path in it:
        t0 = time.monotonic()
        cap = cache.get(str(path)) if cache is not None else None
        if cap is None:
            cap = capture(path)
            if cache is not None:
                cache[str(path)] = cap
        rec = load_recording(path)
        shift_dmp_stamps(rec)  # once per recording: the DMP stamps at the instants of the motion they show
        for dev, c in cap.items():
            t, rows = c["t"], c["o" if target == "orientation" else "p"]
            lab = _labels(rec, dev, t - delay_us, target)
            K = t.size
            if K < big_n + 1:
                continue
            ends = np.arange(big_n, K)  # window rows ends-N+1 .. ends; the last n steps end at ends
            if target == "position":
                inc = lab[ends] - lab[ends - n]  # L(t_end) - L(t_end - n)
            else:
                from scipy.spatial.transform import Rotation

                good = np.all(np.isfinite(lab[ends]), axis=1) & np.all(np.isfinite(lab[ends - n]), axis=1)
                inc = np.full((ends.size, 3), np.nan)
                r0 = Rotation.from_quat(lab[ends - n][good][:, [1, 2, 3, 0]])
                r1 = Rotation.from_quat(lab[ends][good][:, [1, 2, 3, 0]])
                inc[good] = np.degrees((r0.inv() * r1).as_rotvec())  # Log(Q0^-1 Q1), body, deg
            csum = np.cumsum(np.concatenate([np.zeros((1, 3)), rows[:, 6:].astype(np.float64)]), axis=0)
            sd = csum[ends + 1] - csum[ends + 1 - n]  # the n strapdown increments of steps ends-n+1 .. ends
            y = inc - sd
            dt = np.diff(t)
            gap = np.concatenate([[True], (dt > 1.5 * np.median(dt)) | (dt <= 0)])
            gcs = np.cumsum(gap)
            ok = np.all(np.isfinite(y), axis=1) & (gcs[ends] - gcs[ends - big_n + 1] == 0)
            ok &= np.all(np.abs(y) < (5.0 if target == "position" else 2.0), axis=1)  # a smoother edge, not a residual
            bounds = np.cumsum([0] + list(split)) / sum(split) * ends.size
            for name, lo, hi in zip(("train", "val", "test"), bounds[:-1], bounds[1:]):
                sel = np.flatnonzero(ok[int(lo):int(hi)]) + int(lo)
                if name == "train":
                    sel = sel[::stride]
                idx = ends[sel][:, None] - np.arange(big_n - 1, -1, -1)[None, :]  # rows of each window, oldest first
                parts[name][0].append(rows[idx].astype(np.float32))
                parts[name][1].append(y[sel].astype(np.float32))
                parts[name][2].append(sd[sel].astype(np.float32))
        log(f"  {path.name if hasattr(path, 'name') else path}: captured in {time.monotonic() - t0:.1f} s")
    cat = {k: [np.concatenate(v) if v else np.zeros((0,) + s, np.float32)
               for v, s in zip(parts[k], ((big_n, 9), (3,), (3,)))] for k in parts}
    return ResidualSet(x={k: cat[k][0] for k in cat}, y={k: cat[k][1] for k in cat},
                       strapdown={k: cat[k][2] for k in cat})


def fit_residual(data: ResidualSet, mcfg: ModelConfig, tcfg: TrainConfig, progress: bool = True, log=print):
    """Train a :class:`~fusiond.learn.models.ResidualCasLSTM` (Adam, MSE of normalised n-step residuals,
    validation early stopping, best weights restored).  Returns ``(model, history, stats, metrics)``.

    ``metrics`` on the test split: ``mae_residual`` (how far the residual is from zero: the strapdown's
    own error against the labels), ``mae_model`` (after the model's correction), per axis.
    """
    from fusiond.learn.models import build_model, unit_losses

    torch.manual_seed(tcfg.seed)
    torch.set_num_threads(tcfg.threads)
    x = {k: torch.from_numpy(v) for k, v in data.x.items()}
    y = {k: torch.from_numpy(v) for k, v in data.y.items()}
    if len(y["train"]) == 0 or len(y["val"]) == 0:
        raise ValueError(f"need training and validation windows, got {len(y['train'])} and {len(y['val'])}")
    flat = data.x["train"].reshape(-1, 9).astype(np.float64)
    stats = {"feat_mean": flat.mean(axis=0), "feat_std": flat.std(axis=0) + 1e-6,
             "y_mean": data.y["train"].astype(np.float64).mean(axis=0),
             "y_std": data.y["train"].astype(np.float64).std(axis=0) + 1e-9}
    model = build_model(mcfg)
    model.set_stats(stats["feat_mean"], stats["feat_std"], stats["y_mean"], stats["y_std"])
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
    gen = torch.Generator().manual_seed(tcfg.seed)
    yn = model.norm_y(y["train"])
    best, history = (math.inf, None, 0), []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=tcfg.epochs, desc=f"residual {mcfg.target}", unit="epoch")

    @torch.no_grad()
    def predict(split):
        model.eval()
        return torch.cat([model.increment(model(x[split][i:i + 4096])[0]) for i in range(0, len(x[split]), 4096)])

    for epoch in range(1, tcfg.epochs + 1):
        for group in opt.param_groups:
            group["lr"] = tcfg.lr_at(epoch)
        model.train()
        tot = 0.0
        for idx in torch.randperm(len(yn), generator=gen).split(tcfg.batch):
            loss = unit_losses(model(x["train"][idx]), yn[idx])[0]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
        val = float(((model.norm_y(predict("val")) - model.norm_y(y["val"])) ** 2).mean())
        history.append({"epoch": epoch, "train_loss": tot / len(yn), "val_loss": val, "lr": tcfg.lr_at(epoch)})
        if val < best[0]:
            best = (val, {k: v.detach().clone() for k, v in model.state_dict().items()}, epoch)
        if bar is not None:
            bar.set_postfix(val=f"{val:.4f}", best=f"{best[0]:.4f}@{best[2]}")
            bar.update(1)
        if epoch - best[2] >= tcfg.patience:
            log(f"early stop at epoch {epoch}")
            break
    if bar is not None:
        bar.close()
    model.load_state_dict(best[1])
    model.eval()
    yt = data.y["test"].astype(np.float64)
    metrics = {"windows": {k: int(len(v)) for k, v in data.y.items()},
               "mae_residual": np.abs(yt).mean(axis=0).tolist() if len(yt) else None,
               "mae_model": np.abs(yt - predict("test").numpy()).mean(axis=0).tolist() if len(yt) else None,
               "best_epoch": best[2]}
    return model, history, stats, metrics
