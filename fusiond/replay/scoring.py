"""A replay's figures: accuracy against the truth channel, the session's conditions, the recorded poses reproduced."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from fusiond.replay.poses_io import poses_to_arrays


def accuracy_against_truth(path: str | Path, poses, rec=None) -> dict:
    """Per stylus: the fused poses and the hold-newest-fix baseline scored against the truth channel.

    Parameters
    ----------
    path : str or Path
        The recording (read unless ``rec`` is given).
    poses : list of PoseEstimate
    rec : Recording, optional
        The recording already loaded (:func:`fusiond.recording.load_recording`).

    Returns
    -------
    dict
        ``{dev: {"fused": errors, "hold_newest_fix": errors}}`` with the
        errors of :func:`fusiond.metrics.pose_errors` (mm, deg); ``{}`` when
        the recording has no truth.  The baseline holds, at each pose's IMU
        arrival, the newest stereo position and DMP orientation that had
        arrived by then.
    """
    from fusiond.metrics import hold_newest, pose_errors

    if rec is None:
        from fusiond.recording import load_recording

        rec = load_recording(path)
    if not rec.truth:
        return {}
    cols = poses_to_arrays(poses)
    out = {}
    for dev, truth in rec.truth.items():
        sel = cols["dev"] == dev
        if not sel.any():
            continue
        ts, p, q, arr = cols["ts"][sel], cols["p"][sel], cols["q"][sel], cols["arrival"][sel]
        entry = {"fused": pose_errors(ts, p, q, truth["ts"], truth["p"], truth["q"])}
        _add_two_sided(entry["fused"], ts, q, truth)
        if dev in rec.pos and dev in rec.dmp:
            hp, vp = hold_newest(arr, rec.pos[dev]["arrival"], rec.pos[dev]["p"])
            hq, vq = hold_newest(arr, rec.dmp[dev]["arrival"], rec.dmp[dev]["q"])
            ok = vp & vq
            if ok.any():
                entry["hold_newest_fix"] = pose_errors(ts[ok], hp[ok], hq[ok], truth["ts"], truth["p"], truth["q"])
                _add_two_sided(entry["hold_newest_fix"], ts[ok], hq[ok], truth)
        out[int(dev)] = entry
    return out


METRIC_NOTE = ("position MAE = mean |e| over x, y, z at each pose's instant (the README's metric); orientation MAE "
               "with one constant rotation (the DMP's heading) fitted out, and with its mounting fitted out too "
               "(the README's metric)")


def stereo_gaps(pos: dict) -> tuple[int, float]:
    """Runs of stereo frames without a fix (occlusions, marker out of view) and their total length.

    Parameters
    ----------
    pos : dict of str to ndarray
        One stylus's ``pos`` arrays of a :class:`fusiond.recording.Recording` (``ts`` us, ``p`` mm, NaN
        where the frame had no fix), in arrival order.

    Returns
    -------
    (int, float)
        Number of gaps and their summed length, s (from a gap's first fixless frame to the next fix's
        sample instant, on the camera's clock; a gap still open at the end runs to the last frame).
    """
    ts = np.asarray(pos.get("ts", []), dtype=np.int64)
    if len(ts) == 0:
        return 0, 0.0
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    miss = np.isnan(np.asarray(pos["p"], dtype=float)[order]).any(axis=1)
    n, total, start = 0, 0.0, None
    for t, m in zip(ts.tolist(), miss.tolist()):
        if m and start is None:
            start, n = t, n + 1
        elif not m and start is not None:
            total += (t - start) / 1e6
            start = None
    if start is not None:
        total += (int(ts[-1]) - start) / 1e6
    return n, total


def session_conditions(rec) -> dict:
    """Per stylus, the conditions a replay's figures hold for.

    Returns
    -------
    dict
        ``{dev: {...}}`` with ``stereo_gaps`` and ``stereo_gap_s`` (:func:`stereo_gaps`) for every
        recording and, for a simulated one (metadata ``sim_params``), ``seed``, ``family``,
        ``stereo_latency_ms`` and ``occlusions_per_min`` as that stylus drew them.
    """
    meta = rec.metadata or {}
    params: dict = {}
    try:
        params = {int(p["dev"]): p for p in json.loads(meta.get("sim_params", "[]"))}
    except (ValueError, TypeError, KeyError):
        params = {}
    out = {}
    for dev in rec.devs:
        n, gap_s = stereo_gaps(rec.pos.get(dev, {}))
        entry: dict = {"stereo_gaps": n, "stereo_gap_s": round(gap_s, 2)}
        p = params.get(dev)
        if p is not None:
            entry["seed"] = json.loads(meta["seed"]) if "seed" in meta else None
            entry["family"] = p.get("motion", {}).get("family")
            entry["stereo_latency_ms"] = round(float(p["stereo"]["latency_ms"]), 1)
            entry["occlusions_per_min"] = round(float(p["stereo"]["occlusions_per_min"]), 2)
        out[int(dev)] = entry
    return out


def _fmt_conditions(c: dict) -> str:
    parts = []
    if "seed" in c:
        parts.append(f"simulated seed {c['seed']}, {c['family']} motion, stereo {c['stereo_latency_ms']:g} ms late, "
                     f"occlusion rate {c['occlusions_per_min']:g}/min")
    n = c["stereo_gaps"]
    parts.append(f"{n} stereo gap{'' if n == 1 else 's'} ({c['stereo_gap_s']:.1f} s without a fix)")
    return "  conditions: " + "; ".join(parts)


def _add_two_sided(errors: dict, ts, q, truth) -> None:
    """Add ``ori_mae_both_deg``: orientation MAE with both constant rotations (heading, mounting) fitted out.

    The README's orientation metric (:func:`fusiond.metrics.orientation_error_deg` with ``align="both"``).
    """
    from fusiond.metrics import interpolate_reference, orientation_error_deg

    if not errors.get("n"):
        return
    _, rq, valid = interpolate_reference(truth["ts"], truth["p"], truth["q"], ts)
    if valid.sum() >= 10:
        errors["ori_mae_both_deg"] = float(orientation_error_deg(np.asarray(q)[valid], rq[valid], align="both").mean())


def compare_with_recorded(rec, poses) -> dict:
    """Per stylus, whether the replayed poses equal the ``pose`` channel a live run recorded.

    Returns
    -------
    dict
        ``{dev: {"recorded": K, "replayed": K', "identical": bool}}``; identical
        means the same ``imu_seq``, ``ts``, ``p``, ``q``, ``ypr`` and ``m``, in
        the same order.  ``{}`` when the recording has no pose channel.
    """
    if not rec.pose:
        return {}
    cols = poses_to_arrays(poses)
    out = {}
    for dev in sorted(set(rec.pose) | set(cols["dev"].tolist())):
        got = rec.pose.get(dev)
        sel = cols["dev"] == dev
        n_rec = 0 if got is None else len(got["imu_seq"])
        same = got is not None and n_rec == int(sel.sum()) and all(
            np.array_equal(got[k], cols[c][sel]) for k, c in
            (("imu_seq", "imu_seq"), ("ts", "ts"), ("m", "m"), ("p", "p"), ("q", "q"), ("ypr", "ypr")))
        out[int(dev)] = {"recorded": n_rec, "replayed": int(sel.sum()), "identical": bool(same)}
    return out
