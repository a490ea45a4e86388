"""Runtime cascade-LSTM cells: the exported ONNX graphs run with ONNX Runtime (no torch).

A model directory holds, per model ``NAME`` (written by ``fusiond export``):

* ``NAME.onnx``: the single cell that runs per IMU tick (OCasLSTM's shared
  cell, or PCasLSTM's last unit's cell), normalisation folded in;
* ``NAME-init.onnx`` (position only): the whole PCasLSTM, for ``initialize``;
* ``NAME.json``: the sidecar (kind, m, n, k, gamma, feature layout, sha256 of
  each graph, training metrics).

What the caller (the tracker) keeps between ticks, per stylus (see
``fusiond/learn/models.py`` for why):

* orientation: a rolling window of the last m feature rows ``[m, F_o]``;
* position: a rolling window of the last m feature rows ``[m, F_p]`` and a
  rolling window of the last m one-step position increments ``[m, 3]`` (mm),
  the auxiliary input.  ``initialize`` fills the latter once from the last
  N = m + n - 1 feature rows and Gamma; afterwards each tick is
  ``dy = predict(feat, aux)``, then ``aux`` drops its oldest row and appends
  ``dy`` (:class:`fusiond.core.buffers.Ring` does this without allocating).

The cells are stateless: the same cell serves every stylus, and a batch
``[B, ...]`` computes B styluses in one ORT call.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusiond.core.features import feature_row, feature_size
from fusiond.shared import GAMMA_ALIASES, GAMMA_KINDS, sha256_file  # noqa: F401  (re-exported: cells' names)

SIDECAR_FORMAT = "fusiond-cells-1"

_TRAIN_HINT = (
    "train and export one: `fusiond train {kind} --data REC.mcap --ratio {n} --out {dir}/{kind}.pt` "
    "then `fusiond export {dir}/{kind}.pt --out {dir}/{kind}.onnx`"
)


class ModelNotFoundError(FileNotFoundError):
    """No usable model of a kind in the model directory; the message says how to make one."""


# ----------------------------------------------------------------------------
# Gamma


def gamma_steps(kind: str, y_prev: np.ndarray, n: int, N: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """Per-step position increments from the initialization Gamma, aligned as PCasLSTM's auxiliary input.

    The window has N = m + n - 1 IMU samples 0..N-1; "step e" is the IMU step
    ending at sample e.  The label covers the last n steps (m-1 .. N-1);
    ``y_prev[:, 1]`` is the increment over the n steps before them
    (m-1-n .. m-2) and ``y_prev[:, 0]`` over the n steps before those.
    Entry ``j`` of the result is Gamma's estimate of step j-1 (the step before
    sample j), which is what the auxiliary input holds at sample j.

    Parameters
    ----------
    kind : str
        ``"uniform_velocity"`` (``"u"``): every step ``y1 / n``.
        ``"uniform_acceleration"`` (``"ua"``): steps linear in time through
        the two interval means, ``d(e) = y1/n + (y1 - y0)/n^2 * (e - c1)``
        with ``c1 = (2m - 3 - n) / 2`` the centre of the y1 interval.
        ``"random"`` (``"r"``): a random motion state around the known mean
        rate, ``d(e) = u_e * y1 / n`` with ``u_e ~ U(0, 2)`` i.i.d. per step
        and axis (mean 1: the expected increment over n steps is ``y1``).
        Gamma always knows the previous increment and its duration (paper,
        III-B); a Gamma that also threw that away (zero-mean noise) was
        measured to leave the initial velocity unobservable: ~10x the
        position error of the other two on the training toy.
    y_prev : array [B, 2, 3]
        Label increments (mm) of the two n-step intervals before the last n
        steps, earliest first.
    n : int
        Ratio (steps per label interval).
    N : int
        Window length m + n - 1 (samples).
    rng : numpy Generator, optional
        For ``"random"``; ``default_rng(0)`` when omitted.

    Returns
    -------
    ndarray float32 [B, N, 3]
        mm per IMU step.
    """
    kind = GAMMA_ALIASES.get(kind, kind)
    y_prev = np.asarray(y_prev, dtype=np.float64)
    if y_prev.ndim != 3 or y_prev.shape[1:] != (2, 3):
        raise ValueError(f"y_prev must have shape [B, 2, 3], got {y_prev.shape}")
    m = N - n + 1
    if n < 1 or m < 1:
        raise ValueError(f"need n >= 1 and N >= n, got n={n}, N={N}")
    y0, y1 = y_prev[:, 0, None, :], y_prev[:, 1, None, :]  # [B, 1, 3]
    b = y_prev.shape[0]
    if kind == "uniform_velocity":
        out = np.broadcast_to(y1 / n, (b, N, 3))  # d(e) = y1 / n
    elif kind == "uniform_acceleration":
        e = np.arange(N, dtype=np.float64)[None, :, None] - 1.0  # entry j holds step j-1
        c1 = (2.0 * m - 3.0 - n) / 2.0  # centre of the y1 interval (steps m-1-n .. m-2)
        out = y1 / n + (y1 - y0) / (n * n) * (e - c1)  # d(e) = y1/n + (y1-y0)/n^2 (e - c1)
    elif kind == "random":
        rng = np.random.default_rng(0) if rng is None else rng
        out = rng.uniform(0.0, 2.0, (b, N, 3)) * (y1 / n)  # d(e) = u_e y1 / n, E[u_e] = 1
    else:
        raise ValueError(f"unknown gamma kind {kind!r}; choose one of {GAMMA_KINDS} (or u, ua, r)")
    return np.ascontiguousarray(out, dtype=np.float32)


# ----------------------------------------------------------------------------
# ONNX Runtime plumbing


def _session(path: Path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1  # the daemon has 2 cores; one ORT thread per call
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _as_input(x, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    """``x`` as a C-contiguous float32 array of shape [B, *shape_tail] (no copy when it already is one)."""
    if type(x) is not np.ndarray or x.dtype != np.float32 or not x.flags.c_contiguous:
        x = np.ascontiguousarray(x, dtype=np.float32)
    if x.ndim != len(shape_tail) + 1 or x.shape[1:] != shape_tail:
        raise ValueError(f"{name} must have shape [B, {', '.join(map(str, shape_tail))}], got {x.shape}")
    return x


@dataclass(frozen=True)
class _Sidecar:
    path: Path
    meta: dict

    def graph(self, key: str) -> Path:
        p = self.path.parent / self.meta["files"][key]
        if not p.exists():
            raise ModelNotFoundError(f"{self.path} names {p.name}, which is missing; re-run `fusiond export`")
        want = self.meta["sha256"][key]
        got = sha256_file(p)
        if got != want:
            raise ValueError(f"{p}: sha256 {got[:12]}... does not match its sidecar {self.path.name} ({want[:12]}...)")
        return p


class OrientationCell:
    """OCasLSTM's shared cell: one-step orientation increment from a window of m feature rows.

    Attributes
    ----------
    m : int
        Feature rows per window.
    n : int
        The ratio it was trained at.
    name : str
        Model name (from the sidecar).
    sha256 : str
        sha256 of the ONNX graph.
    layout : str
        Feature layout (:mod:`fusiond.core.features`).
    metrics : dict
        Training metrics from the sidecar.
    """

    def __init__(self, sidecar: str | os.PathLike) -> None:
        sc = _load_sidecar(Path(sidecar), "orientation")
        meta = sc.meta
        self.name: str = meta["name"]
        self.m: int = int(meta["m"])
        self.n: int = int(meta["n"])
        self.layout: str = meta["features"]["layout"]
        self.n_features: int = feature_size(self.layout)
        self.metrics: dict = meta.get("metrics", {})
        self.imu_rate_hz: float | None = _rate(meta)
        path = sc.graph("cell")
        self.sha256: str = meta["sha256"]["cell"]
        self._sess = _session(path)
        self._out = [self._sess.get_outputs()[0].name]
        self._feeds: dict[str, np.ndarray] = {}
        self._tail = (self.m, self.n_features)

    def features(self, a, g, q, out: np.ndarray | None = None) -> np.ndarray:
        """One IMU sample's input row ``float32 [F_o]`` (a m/s^2, g rad/s body; q wxyz body -> ENU)."""
        return feature_row(self.layout, a, g, q, out)

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """``[dyaw, dpitch, droll]`` deg over one IMU step, ``float32 [B, 3]``, from raw windows ``[B, m, F_o]``."""
        self._feeds["x"] = _as_input(windows, self._tail, "windows")
        return self._sess.run(self._out, self._feeds)[0]


class PositionModel:
    """PCasLSTM at run time: ``initialize`` (whole cascade once) and ``predict`` (last unit's cell per tick).

    Attributes
    ----------
    m, n, k : int
        Cell window, ratio, units.
    gamma : str
        Initialization it was trained with (``"uniform_velocity"``, ``"uniform_acceleration"``, ``"random"``).
    name, sha256 : str
        Model name; sha256 of the per-tick ONNX graph (``init_sha256`` for the init graph).
    layout : str
        Feature layout.
    """

    def __init__(self, sidecar: str | os.PathLike) -> None:
        sc = _load_sidecar(Path(sidecar), "position")
        meta = sc.meta
        self.name: str = meta["name"]
        self.m: int = int(meta["m"])
        self.n: int = int(meta["n"])
        self.k: int = int(meta["k"])
        self.gamma: str = meta["gamma"]
        self.layout: str = meta["features"]["layout"]
        self.n_features: int = feature_size(self.layout)
        self.metrics: dict = meta.get("metrics", {})
        self.imu_rate_hz: float | None = _rate(meta)
        self.sha256: str = meta["sha256"]["cell"]
        self.init_sha256: str = meta["sha256"]["init"]
        self._sess = _session(sc.graph("cell"))
        self._init = _session(sc.graph("init"))
        self._out = [self._sess.get_outputs()[0].name]
        self._init_out = [self._init.get_outputs()[0].name]
        self._feeds: dict[str, np.ndarray] = {}
        self._init_feeds: dict[str, np.ndarray] = {}
        self.N = self.m + self.n - 1

    def features(self, a, g, q, out: np.ndarray | None = None) -> np.ndarray:
        """One IMU sample's input row ``float32 [F_p]`` (a m/s^2, g rad/s body; q wxyz body -> ENU)."""
        return feature_row(self.layout, a, g, q, out)

    def initialize(self, windows: np.ndarray, gamma_steps: np.ndarray) -> np.ndarray:
        """Run the whole PCasLSTM once: the last unit's first auxiliary window.

        Parameters
        ----------
        windows : float32 [B, N, F_p]
            The last N = m + n - 1 feature rows (raw).
        gamma_steps : float32 [B, N, 3]
            :func:`gamma_steps` of the recent fixes, mm per step.

        Returns
        -------
        float32 [B, m, 3]
            Estimates (mm) of the last m IMU steps up to the window's last
            sample: the aux window for the next tick's :meth:`predict`.
        """
        f = self._init_feeds
        f["x"] = _as_input(windows, (self.N, self.n_features), "windows")
        f["gamma"] = _as_input(gamma_steps, (self.N, 3), "gamma_steps")
        if f["x"].shape[0] != f["gamma"].shape[0]:
            raise ValueError("windows and gamma_steps must have the same batch size")
        return self._init.run(self._init_out, f)[0]

    def predict(self, windows: np.ndarray, aux: np.ndarray) -> np.ndarray:
        """``[dx, dy, dz]`` mm (ENU) over one IMU step, ``float32 [B, 3]``.

        Parameters
        ----------
        windows : float32 [B, m, F_p]
            The last m feature rows, ending with the current sample.
        aux : float32 [B, m, 3]
            Increment estimates of the m steps before each of those samples
            (the previous tick's aux window, rolled by its prediction).
        """
        f = self._feeds
        f["x"] = _as_input(windows, (self.m, self.n_features), "windows")
        f["aux"] = _as_input(aux, (self.m, 3), "aux")
        if f["x"].shape[0] != f["aux"].shape[0]:
            raise ValueError("windows and aux must have the same batch size")
        return self._sess.run(self._out, f)[0]


@dataclass(frozen=True)
class CellSet:
    """The runtime models the fusion core needs: the cascade's two, and the filter's residual pair when present."""

    orientation: OrientationCell
    position: PositionModel
    residual: tuple | None = None  # (orientation, position) ResidualCell, fusiond.core.residual


RATE_TOLERANCE = 0.2  # relative difference of IMU rates beyond which the cells' increments are wrong


def _rate(meta: dict) -> float | None:
    """The IMU rate (Hz) the model was trained at: the sidecar's ``imu_rate_hz``, else None (older exports)."""
    r = meta.get("imu_rate_hz")
    return None if r is None else float(r)


def imu_rate_mismatch(model_rate_hz: float | None, period_us: float | None,
                      tolerance: float = RATE_TOLERANCE) -> float | None:
    """The stream's IMU rate (Hz) when it differs from the model's training rate by more than ``tolerance``.

    The cells predict the increment over one IMU step, so a model trained at
    200 Hz predicts five times too far per step at 1 kHz.  None when the rates
    agree (``|f / f_model - 1| <= tolerance``) or either is unknown.
    """
    if model_rate_hz is None or period_us is None or period_us <= 0:
        return None
    f = 1e6 / period_us  # f = 1 / period
    return f if abs(f / model_rate_hz - 1.0) > tolerance else None


def _load_sidecar(path: Path, kind: str) -> _Sidecar:
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise ModelNotFoundError(f"no {kind} model sidecar at {path}; " + _hint(kind, path.parent)) from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not a JSON sidecar ({exc})") from None
    if meta.get("format") != SIDECAR_FORMAT:
        raise ValueError(f"{path}: format {meta.get('format')!r}, expected {SIDECAR_FORMAT!r}")
    if meta.get("kind") != kind:
        raise ValueError(f"{path}: a {meta.get('kind')!r} model where a {kind!r} model was expected")
    return _Sidecar(path, meta)


def _hint(kind: str, model_dir: Path) -> str:
    return _TRAIN_HINT.format(kind=kind, n=10 if kind == "position" else 2, dir=model_dir)


def _find(model_dir: Path, kind: str, name: str | None) -> Path:
    if name is not None:
        p = model_dir / (name if name.endswith(".json") else name + ".json")
        if not p.exists():
            raise ModelNotFoundError(f"no {kind} model {p.name} in {model_dir}; " + _hint(kind, model_dir))
        return p
    default = model_dir / f"{kind}.json"
    if default.exists():
        return default
    found = []
    for p in sorted(model_dir.glob("*.json")) if model_dir.is_dir() else []:
        try:
            meta = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(meta, dict) and meta.get("format") == SIDECAR_FORMAT and meta.get("kind") == kind:
            found.append(p)
    if len(found) == 1:
        return found[0]
    if not found:
        raise ModelNotFoundError(f"no {kind} model in {model_dir}; " + _hint(kind, model_dir))
    names = ", ".join(p.stem for p in found)
    raise ModelNotFoundError(
        f"{len(found)} {kind} models in {model_dir} ({names}) and none named {kind}.json: pick one by name"
    )


def check_model_dir(model_dir: str | os.PathLike) -> Path:
    """``model_dir`` as a Path once it is known to be a directory.

    Raises
    ------
    ModelNotFoundError
        When it does not exist, or is a file rather than a directory (the message names it
        and says what a model directory holds).
    """
    d = Path(model_dir)
    what = "the directory of exported cells (orientation.json + .onnx, position.json + .onnx)"
    if not d.exists():
        raise ModelNotFoundError(f"model directory {d} does not exist: pass {what}, "
                                 "or train and export one (docs/LEARNING.md)")
    if not d.is_dir():
        raise ModelNotFoundError(f"model directory {d} is a file, not a directory: pass {what}")
    return d


def default_model_dir() -> Path:
    """The shipped models: the repository's ``models/`` directory (beside the ``fusiond`` package)."""
    return Path(__file__).resolve().parents[2] / "models"


def load_cells(model_dir: str | os.PathLike | None = None, orientation: str | None = None,
               position: str | None = None) -> CellSet:
    """Load the orientation cell and the position model from ``model_dir``.

    Parameters
    ----------
    model_dir : path, optional
        Directory of exported models; None: the shipped ones
        (:func:`default_model_dir`, trained by ``tools/train_shipped.py``).
    orientation, position : str, optional
        Model names (sidecar stems).  By default ``orientation.json`` /
        ``position.json``, else the only sidecar of that kind.

    Raises
    ------
    ModelNotFoundError
        A model is missing (the message says how to train and export one), or
        ``model_dir`` does not exist or is a file (:func:`check_model_dir`).
    """
    d = check_model_dir(default_model_dir() if model_dir is None else model_dir)
    residual = None
    from fusiond.core.residual import RESIDUAL_FILES, load_residual_cells

    if all((d / f).exists() for f in RESIDUAL_FILES.values()):
        residual = load_residual_cells(d)
    return CellSet(OrientationCell(_find(d, "orientation", orientation)), PositionModel(_find(d, "position", position)),
                   residual)
