"""What a recording's motion covers, against what the shipped cells were trained on.  (No torch.)

``fusiond summarize --coverage REC.mcap`` and ``fusiond capture`` use it; ``fusiond train all``
writes the coverage of its training recordings into the sidecars, and
``tools/shipped_coverage.py`` wrote the shipped models' (computed from the recipe's simulated
training sessions, :data:`fusiond.learn.recipes.SIM`).

Every quantity is measured from the sensors alone (a rig's recording has no truth), per stylus, as
the seconds spent in each bin of :data:`BINS`:

``speed_mm_s``
    Tip speed from the stereo fixes: ``|p_{i+1} - p_{i-1}| / (t_{i+1} - t_{i-1})`` over visible
    neighbours (central difference, at 20 Hz a ~0.1 s average).
``accel_m_s2``
    Linear acceleration from the IMU: ``| |a| - g |`` (m/s^2), the specific force's departure from
    gravity's magnitude; a lower bound of the acceleration, no orientation needed.
``tilt_deg``
    The stylus axis (body +z) from vertical, from the DMP quaternion: ``acos(R(q) e_z . e_up)``.
``turn_deg_s``
    ``|g|`` from the raw gyro, deg/s.
``x_mm``, ``y_mm``, ``z_mm``
    Where the tip is: each stereo fix's offset from the recording's median tip, mm (x east/right,
    y north/away, z up).

Besides the bins: ``occlusion_share`` (the share of the stereo stream's time with no fix: nil
positions and gaps), ``dmp_lag_ms`` per stylus (:func:`fusiond.learn.lag.dmp_shift_us`) and
``stereo_latency_ms`` (median ``tx - ts`` of the stereo fixes, on the stereo controller's clock;
None without ``tx``).

:func:`compare` judges a recording against a reference: a bin the reference spends at least
``REF_SHARE`` of its time in is one the daemon will meet; it is thin in the recording when the
recording spends less than a quarter of the reference's share there, or less than ``min_seconds``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

G = 9.80665
INF = math.inf
BINS = {
    "speed_mm_s": (0.0, 5.0, 20.0, 50.0, 100.0, 200.0, 400.0, INF),
    "accel_m_s2": (0.0, 0.25, 0.5, 1.0, 2.0, 4.0, INF),
    "tilt_deg": (0.0, 10.0, 20.0, 30.0, 45.0, 60.0, 180.0),
    "turn_deg_s": (0.0, 10.0, 30.0, 60.0, 120.0, 240.0, INF),
    "x_mm": (-INF, -100.0, -50.0, -20.0, 20.0, 50.0, 100.0, INF),
    "y_mm": (-INF, -100.0, -50.0, -20.0, 20.0, 50.0, 100.0, INF),
    "z_mm": (-INF, -100.0, -50.0, -20.0, 20.0, 50.0, 100.0, INF),
}
REF_SHARE = 0.02  # a bin the reference spends >= 2 % of its time in is one the daemon will meet
THIN_FRACTION = 0.25  # thin: less than a quarter of the reference's share
MIN_SECONDS = 3.0

UNITS = {"speed_mm_s": "mm/s", "accel_m_s2": "m/s^2", "tilt_deg": "deg", "turn_deg_s": "deg/s",
         "x_mm": "mm", "y_mm": "mm", "z_mm": "mm"}
LABELS = {"speed_mm_s": "tip speed", "accel_m_s2": "linear acceleration", "tilt_deg": "tilt from vertical",
          "turn_deg_s": "turn rate", "x_mm": "left/right (x)", "y_mm": "near/far (y)", "z_mm": "down/up (z)"}


def _hist(values: np.ndarray, weights: np.ndarray, edges) -> list[float]:
    ok = np.isfinite(values) & np.isfinite(weights)
    h, _ = np.histogram(np.clip(values[ok], -1e12, 1e12), bins=np.clip(np.asarray(edges, float), -1e12, 1e12),
                        weights=weights[ok])
    return [float(x) for x in h]


def _dt_weights(ts_us: np.ndarray) -> np.ndarray:
    """Seconds each sample stands for: its interval to the next, capped at 3 median intervals."""
    if ts_us.size < 2:
        return np.zeros(ts_us.size)
    d = np.diff(ts_us.astype(np.float64)) * 1e-6
    med = float(np.median(d[d > 0])) if (d > 0).any() else 0.0
    d = np.minimum(np.maximum(d, 0.0), 3.0 * med)
    return np.append(d, med)


def _sorted(stream: dict) -> dict:
    ts = np.asarray(stream["ts"], dtype=np.int64)
    _, idx = np.unique(ts, return_index=True)  # sorted by ts, duplicates dropped
    return {k: np.asarray(v)[idx] for k, v in stream.items()}


def _up_tilt_deg(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    zz = 1.0 - 2.0 * (x * x + y * y)  # third row, third column of R(q): (R e_z) . e_up
    n = np.sum(q * q, axis=1)
    return np.degrees(np.arccos(np.clip(zz / np.where(n > 0, n, 1.0), -1.0, 1.0)))


def stylus_quantities(rec, dev: int) -> dict:
    """Samples and their weights (s) of every quantity for one stylus, plus the scalars."""
    out: dict = {"values": {}, "weights": {}}
    imu = rec.imu.get(dev)
    if imu is not None and len(imu["ts"]) > 2:
        s = _sorted(imu)
        w = _dt_weights(s["ts"])
        a, g = np.asarray(s["a"], float), np.asarray(s["g"], float)
        out["values"]["accel_m_s2"] = np.abs(np.linalg.norm(a, axis=1) - G)
        out["values"]["turn_deg_s"] = np.degrees(np.linalg.norm(g, axis=1))
        out["weights"]["accel_m_s2"] = out["weights"]["turn_deg_s"] = w
        out["imu_seconds"] = float(w.sum())
    dmp = rec.dmp.get(dev)
    if dmp is not None and len(dmp["ts"]) > 2:
        s = _sorted(dmp)
        out["values"]["tilt_deg"] = _up_tilt_deg(np.asarray(s["q"], float))
        out["weights"]["tilt_deg"] = _dt_weights(s["ts"])
    pos = rec.pos.get(dev)
    out["occlusion_share"] = None
    out["stereo_latency_ms"] = None
    if pos is not None and len(pos["ts"]) > 2:
        s = _sorted(pos)
        ts = s["ts"].astype(np.float64)
        p = np.asarray(s["p"], float)
        seen = np.isfinite(p).all(axis=1)
        d = np.diff(ts) * 1e-6
        med = float(np.median(d[d > 0])) if (d > 0).any() else 0.0
        total = float((ts[-1] - ts[0]) * 1e-6)
        visible = float(np.minimum(d, 1.5 * med)[seen[:-1]].sum()) if med > 0 else 0.0
        out["occlusion_share"] = None if total <= 0 else max(0.0, 1.0 - visible / total)
        has_tx = np.asarray(s.get("has_tx", np.zeros(len(ts), bool)), bool)
        if has_tx.any():
            out["stereo_latency_ms"] = float(np.median((s["tx"][has_tx] - s["ts"][has_tx]) * 1e-3))
        pv, tv = p[seen], ts[seen] * 1e-6
        if pv.shape[0] >= 3:
            wv = _dt_weights(s["ts"][seen])
            sp = np.full(pv.shape[0], np.nan)
            dt2 = tv[2:] - tv[:-2]
            ok = (dt2 > 0) & (dt2 <= 4.0 * med)  # neighbours within two frames: no occlusion between
            sp[1:-1] = np.where(ok, np.linalg.norm(pv[2:] - pv[:-2], axis=1) / np.where(dt2 > 0, dt2, 1.0), np.nan)
            out["values"]["speed_mm_s"] = sp
            out["weights"]["speed_mm_s"] = wv
            off = pv - np.median(pv, axis=0)
            for i, key in enumerate(("x_mm", "y_mm", "z_mm")):
                out["values"][key] = off[:, i]
                out["weights"][key] = wv
    out["dmp_lag_ms"] = None
    if imu is not None and dmp is not None and len(imu["ts"]) > 200 and len(dmp["ts"]) > 50:
        try:
            from fusiond.learn.lag import dmp_shift_us

            out["dmp_lag_ms"] = round(dmp_shift_us(rec, dev) / 1e3, 2)
        except (KeyError, ValueError, np.linalg.LinAlgError):
            pass
    return out


def coverage_of(recs) -> dict:
    """The coverage document of one or more loaded recordings (every stylus pooled)."""
    hist = {k: [0.0] * (len(e) - 1) for k, e in BINS.items()}
    pct: dict = {k: [] for k in BINS}
    lags, lat, occ, seconds = [], [], [], 0.0
    for rec in recs:
        for dev in rec.devs:
            q = stylus_quantities(rec, dev)
            seconds += q.get("imu_seconds", 0.0)
            for key, v in q["values"].items():
                h = _hist(v, q["weights"][key], BINS[key])
                hist[key] = [a + b for a, b in zip(hist[key], h)]
                pct[key].append(v[np.isfinite(v)])
            if q["dmp_lag_ms"] is not None:
                lags.append(q["dmp_lag_ms"])
            if q["stereo_latency_ms"] is not None:
                lat.append(q["stereo_latency_ms"])
            if q["occlusion_share"] is not None:
                occ.append(q["occlusion_share"])
    quantiles = {}
    for key, parts in pct.items():
        v = np.concatenate(parts) if parts else np.zeros(0)
        quantiles[key] = None if v.size == 0 else [float(x) for x in np.percentile(v, [5, 50, 95])]
    return {"format": "fusiond-coverage-1", "seconds": seconds, "bins": {k: list(e) for k, e in BINS.items()},
            "seconds_in_bin": hist, "p5_p50_p95": quantiles,
            "occlusion_share": float(np.mean(occ)) if occ else None,
            "dmp_lag_ms": lags, "stereo_latency_ms": lat}


def coverage_of_paths(paths) -> dict:
    from fusiond.recording import load_recording

    return coverage_of([load_recording(str(p)) for p in paths])


def _bin_name(key: str, lo: float, hi: float) -> str:
    u = UNITS[key]
    if math.isinf(hi):
        return f">= {lo:g} {u}"
    if math.isinf(lo):
        return f"< {hi:g} {u}"
    return f"{lo:g} to {hi:g} {u}"


def prompt_for(key: str, lo: float, hi: float) -> str:
    """What to do to fill bin ``[lo, hi)`` of ``key`` (the capture's live prompt)."""
    mid = hi if math.isinf(lo) else lo if math.isinf(hi) else 0.5 * (lo + hi)
    if key == "speed_mm_s":
        return "stay still 5 s" if hi <= 5.0 else f"sweep the tip at about {mid:.0f} mm/s"
    if key == "accel_m_s2":
        return "hold steady 5 s" if hi <= 0.25 else f"quick starts and stops (about {mid:g} m/s^2)"
    if key == "tilt_deg":
        return f"tilt {mid:.0f} deg from vertical and hold"
    if key == "turn_deg_s":
        return "hold the stylus without turning 5 s" if hi <= 10.0 else f"twist / turn the stylus at about {mid:.0f} deg/s"
    far = "far " if abs(mid) >= 100 else ""
    side = {"x_mm": ("to the left", "to the right"), "y_mm": ("near you", "away from you"),
            "z_mm": ("down", "up")}[key][0 if mid < 0 else 1]
    return f"reach {far}{side} (about {abs(mid):.0f} mm from the middle)"


def compare(rec_cov: dict, ref_cov: dict, min_seconds: float = MIN_SECONDS) -> dict:
    """Per bin: the recording's and the reference's share of time; the thin bins with what to record.

    Returns ``{"rows": [...], "thin": [{"key", "bin", "lo", "hi", "seconds", "share", "ref_share",
    "prompt"}], "outside": [...], "sufficient": bool}``; ``outside`` lists bins the recording has
    (>= ``min_seconds``) and the reference never had (motion the shipped cells never saw).
    """
    rows, thin, outside = [], [], []
    for key, edges in BINS.items():
        rs = rec_cov["seconds_in_bin"].get(key) or [0.0] * (len(edges) - 1)
        fs = ref_cov["seconds_in_bin"].get(key) or [0.0] * (len(edges) - 1)
        rt, ft = sum(rs) or 1.0, sum(fs) or 1.0
        for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
            share, ref_share = rs[i] / rt, fs[i] / ft
            row = {"key": key, "bin": _bin_name(key, lo, hi), "lo": lo, "hi": hi, "seconds": rs[i],
                   "share": share, "ref_share": ref_share}
            rows.append(row)
            if ref_share >= REF_SHARE and (share < THIN_FRACTION * ref_share or rs[i] < min_seconds):
                thin.append(dict(row, prompt=prompt_for(key, lo, hi)))
            elif ref_share == 0.0 and rs[i] >= min_seconds:
                outside.append(row)
    return {"rows": rows, "thin": thin, "outside": outside, "sufficient": not thin}


def shipped_coverage(model_dir=None) -> dict | None:
    """The reference: the coverage recorded in the shipped (or ``model_dir``'s) sidecars, or None."""
    if model_dir is None:
        model_dir = Path(__file__).resolve().parents[2] / "models"
    for name in ("position.json", "orientation.json"):
        try:
            meta = json.loads((Path(model_dir) / name).read_text())
        except (OSError, ValueError):
            continue
        if meta.get("coverage"):
            return meta["coverage"]
    return None


def format_comparison(rec_cov: dict, ref_cov: dict, cmp: dict, name: str = "") -> str:
    """The table ``fusiond summarize --coverage`` prints."""

    def lst(v, fmt="{:.1f}"):
        return ", ".join(fmt.format(x) for x in v) if v else "-"

    occ = rec_cov.get("occlusion_share")
    ref_occ = ref_cov.get("occlusion_share")
    lines = [f"coverage{(' of ' + name) if name else ''}: {rec_cov['seconds']:.0f} s of IMU time "
             f"(reference: the shipped models' training data, {ref_cov['seconds']:.0f} s)",
             f"  time in occlusion: {'-' if occ is None else f'{100 * occ:.1f} %'}"
             f" (reference {'-' if ref_occ is None else f'{100 * ref_occ:.1f} %'})",
             f"  DMP lag estimated: {lst(rec_cov.get('dmp_lag_ms'))} ms per stylus "
             f"(reference {min(ref_cov['dmp_lag_ms'], default=float('nan')):.1f}-"
             f"{max(ref_cov['dmp_lag_ms'], default=float('nan')):.1f} ms)",
             f"  stereo latency (tx - ts): {lst(rec_cov.get('stereo_latency_ms'))} ms "
             f"(reference {min(ref_cov['stereo_latency_ms'], default=float('nan')):.1f}-"
             f"{max(ref_cov['stereo_latency_ms'], default=float('nan')):.1f} ms)",
             "", f"  {'quantity':<22} {'bin':<18} {'seconds':>8} {'share':>7} {'reference':>9}"]
    thin = {(t["key"], t["bin"]) for t in cmp["thin"]}
    for r in cmp["rows"]:
        flag = "  THIN" if (r["key"], r["bin"]) in thin else ""
        lines.append(f"  {LABELS[r['key']]:<22} {r['bin']:<18} {r['seconds']:8.1f} {100 * r['share']:6.1f}% "
                     f"{100 * r['ref_share']:8.1f}%{flag}")
    lines.append("")
    if cmp["thin"]:
        lines.append(f"WARNING: {len(cmp['thin'])} range(s) the daemon will meet are thinly covered; record more of:")
        for t in cmp["thin"]:
            lines.append(f"  - {t['prompt']}  ({LABELS[t['key']]} {t['bin']}: {t['seconds']:.1f} s, "
                         f"{100 * t['share']:.1f} % against {100 * t['ref_share']:.1f} %)")
    else:
        lines.append("coverage sufficient: every range the shipped models' training data spans is covered")
    for o in cmp["outside"]:
        lines.append(f"  note: {LABELS[o['key']]} {o['bin']}: {o['seconds']:.1f} s the shipped models never saw")
    return "\n".join(lines)


__all__ = ["BINS", "coverage_of", "coverage_of_paths", "compare", "shipped_coverage", "format_comparison",
           "prompt_for", "stylus_quantities"]
