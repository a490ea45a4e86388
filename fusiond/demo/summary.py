"""The end of a demo session: the tracks beside the truth and the hold-newest-fix baseline, the summary, the figure.

:func:`tracks` lines up one stylus's received poses with the truth, the stereo
fixes and what holding the newest fix would have given (positions mm, errors mm
and deg, times s since the first pose); :func:`print_summary` prints the
session's summary (sent and received counts, latency us, errors, the daemon's
status) and writes :func:`build_figure`'s four panels as a PNG.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from fusiond.demo.live import _Scorer
from fusiond.demo.session import _Client, _Simulator


def _gap_spans(arrivals_s: np.ndarray, period_s: float = 0.05) -> list[tuple[float, float]]:
    """Occlusion spans (start, end) in s from the arrival times of fixless stereo frames."""
    spans: list[list[float]] = []
    for t in np.sort(arrivals_s):
        if spans and t - spans[-1][1] <= 1.5 * period_s:
            spans[-1][1] = t
        else:
            spans.append([t, t])
    return [(a, b + period_s) for a, b in spans]


def _zoom_window(t: np.ndarray, truth_p: np.ndarray, spans: list, width_s: float = 1.5) -> tuple[float, float, str]:
    """The zoom panel's window: around the longest occlusion, else around the fastest move."""
    if spans:
        a, b = max(spans, key=lambda ab: ab[1] - ab[0])
        lo = max(t[0], a - 0.4)
        return lo, max(b + 0.4, lo + width_s), "occlusion"
    ok = np.isfinite(truth_p).all(axis=1)
    if ok.sum() < 3:
        return t[0], min(t[-1], t[0] + width_s), "start"
    tt, pp = t[ok], truth_p[ok]
    speed = np.linalg.norm(np.gradient(pp, tt, axis=0), axis=1)  # |v| = |dp/dt|, mm/s
    c = tt[int(np.argmax(speed))]
    lo = min(max(tt[0], c - width_s / 2), max(tt[0], tt[-1] - width_s))
    return lo, lo + width_s, "fastest move"


def tracks(client_poses: list, sim: _Simulator, dev: int = 0) -> SimpleNamespace | None:
    """The received track of stylus ``dev`` beside the truth and the hold-newest-fix baseline.

    Parameters
    ----------
    client_poses : list of fusiond.protocol.messages.Pose
        The poses the client received.
    sim : _Simulator
        Its truth, stereo fixes, fixless frames and DMP fixes (arrival on the daemon clock).
    dev : int
        The stylus.

    Returns
    -------
    SimpleNamespace or None
        ``t`` s since the first pose; ``fused``, ``tr`` (truth), ``hold_p`` positions, mm; ``pe``, ``he``
        position error norms of fusiond and of hold, mm; ``pe_axes``, ``he_axes`` mean |e| over x, y, z per
        pose, mm (the README's metric); ``oe``, ``hoe`` orientation errors, deg; ``fix_t`` (us), ``fix_p``
        the stereo fixes at arrival; ``t0`` (us); ``spans`` occlusions (s).  None when fewer than two poses
        of ``dev`` matched the truth.  The hold baseline holds, at each pose's sample instant, the newest
        stereo fix / DMP orientation that had arrived by then; orientation errors have each track's two
        constant rotations to the truth (world-side heading, body-side mounting, fitted over the session:
        :func:`fusiond.metrics.two_sided_offsets`) removed, as the README's orientation figure does.
    """
    from fusiond.metrics import hold_newest, orientation_error_deg

    poses = [p for p in client_poses if p.dev == dev and (p.dev, p.imu_seq) in sim.truth]
    if len(poses) < 2:
        return None
    ts_us = np.array([p.ts for p in poses], dtype=np.int64)
    t0 = int(ts_us[0])
    t = (ts_us - t0) / 1e6
    fused = np.array([p.p for p in poses], dtype=float)
    fq = np.array([p.q for p in poses], dtype=float)
    tr = np.array([sim.truth[(dev, p.imu_seq)][1] for p in poses], dtype=float)
    tq = np.array([sim.truth[(dev, p.imu_seq)][2] for p in poses], dtype=float)
    fixes = [(a, p) for d, a, p in sim.fixes if d == dev]
    fix_t = np.array([a for a, _ in fixes], dtype=np.int64)
    fix_p = np.array([p for _, p in fixes], dtype=float).reshape(-1, 3)
    dmp = [(a, q) for d, a, q in sim.dmp if d == dev]
    hold_p, ok_p = hold_newest(ts_us, fix_t, fix_p) if fixes else (np.full_like(fused, np.nan), np.zeros(len(t), bool))
    if dmp:
        hold_q, ok_q = hold_newest(ts_us, np.array([a for a, _ in dmp], dtype=np.int64),
                                   np.array([q for _, q in dmp], dtype=float))
    else:
        hold_q, ok_q = np.full_like(fq, np.nan), np.zeros(len(t), bool)
    spans = _gap_spans(np.array([(a - t0) / 1e6 for d, a in sim.gaps if d == dev]))

    def ori_err(q: np.ndarray, ok: np.ndarray) -> np.ndarray:
        out = np.full(len(q), np.nan)
        if ok.sum() >= 10:  # both constant rotations (heading, mounting) fitted out over the session
            out[ok] = orientation_error_deg(q[ok], tq[ok], align="both")
        return out

    pe = np.linalg.norm(fused - tr, axis=1)
    he = np.where(ok_p, np.linalg.norm(hold_p - tr, axis=1), np.nan)
    oe, hoe = ori_err(fq, np.ones(len(t), bool)), ori_err(hold_q, ok_q)
    pe_axes = np.abs(fused - tr).mean(axis=1)  # mean |e| over x, y, z, mm
    he_axes = np.where(ok_p, np.abs(hold_p - tr).mean(axis=1), np.nan)
    return SimpleNamespace(t=t, t0=t0, fused=fused, tr=tr, hold_p=hold_p, pe=pe, he=he, pe_axes=pe_axes,
                           he_axes=he_axes, oe=oe, hoe=hoe, fix_t=fix_t, fix_p=fix_p, spans=spans)


def build_figure(client_poses: list, sim: _Simulator, dev: int = 0):
    """The demo's figure: whole track, zoom, position error, orientation error (one Figure, 4 panels).

    Returns
    -------
    matplotlib.figure.Figure or None
        None when :func:`tracks` has nothing to draw.  Panel titles name what each shows.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fusiond.sim import timing_summary

    k = tracks(client_poses, sim, dev)
    if k is None:
        return None
    t, t0, fused, tr, hold_p, pe, he, oe, hoe = k.t, k.t0, k.fused, k.tr, k.hold_p, k.pe, k.he, k.oe, k.hoe
    fix_t, fix_p, spans = k.fix_t, k.fix_p, k.spans
    lo, hi, why = _zoom_window(t, tr, spans)

    fig, axes = plt.subplots(4, 1, figsize=(11, 13), gridspec_kw={"height_ratios": [1.2, 1.4, 1, 1]})
    ax = axes[0]
    for i, name in enumerate("xyz"):
        ax.plot(t, tr[:, i], color="0.75", lw=3)
        ax.plot(t, fused[:, i], color=f"C{i}", lw=1, label=f"{name} fused")
    ax.axvspan(lo, hi, color="gold", alpha=0.3, label=f"zoom ({why})")
    for a, b in spans:
        ax.axvspan(a, b, color="0.5", alpha=0.25)
    ax.set_title("whole session: tip position, fusiond 200 Hz (thin) over the truth (thick grey); "
                 "grey bands: occlusions")
    ax.set_ylabel("position (mm)")
    ax.legend(loc="upper right", fontsize=8, ncol=4)

    ax = axes[1]
    sel = (t >= lo) & (t <= hi)
    i = int(np.argmax(np.ptp(tr[sel], axis=0))) if sel.sum() > 1 else 0
    name = "xyz"[i]
    ax.plot(t[sel], tr[sel, i], color="0.6", lw=4, label="truth")
    ax.plot(t[sel], fused[sel, i], color="C0", lw=1.5, label="fusiond 200 Hz")
    ax.plot(t[sel], hold_p[sel, i], color="C1", lw=1, drawstyle="steps-post", label="hold newest stereo fix")
    if len(fix_t):
        ft = (fix_t - t0) / 1e6
        fs = (ft >= lo) & (ft <= hi)
        ax.plot(ft[fs], fix_p[fs, i], "o", color="C3", ms=4, label="stereo fixes (at arrival)")
    for a, b in spans:
        if b >= lo and a <= hi:
            ax.axvspan(max(a, lo), min(b, hi), color="0.5", alpha=0.25, label="occlusion")
    ax.set_xlim(lo, hi)
    ax.set_title(f"zoom on {why}, {hi - lo:.1f} s: {name} axis")
    ax.set_ylabel(f"{name} (mm)")
    ax.legend(loc="best", fontsize=8)

    ax = axes[2]
    ax.plot(t, he, color="C1", lw=0.8, label=f"hold newest stereo fix (mean {np.nanmean(he):.2f} mm)")
    ax.plot(t, pe, color="C0", lw=0.9, label=f"fusiond (mean {np.mean(pe):.2f} mm)")
    for a, b in spans:
        ax.axvspan(a, b, color="0.5", alpha=0.25)
    ax.set_yscale("log")
    ax.set_title("position error |p - truth| (norm), log scale")
    ax.set_ylabel("mm")
    ax.legend(loc="upper right", fontsize=8)

    ax = axes[3]
    ax.plot(t, hoe, color="C1", lw=0.8, label=f"hold newest DMP fix (mean {np.nanmean(hoe):.3f} deg)")
    ax.plot(t, oe, color="C2", lw=0.9, label=f"fusiond (mean {np.nanmean(oe):.3f} deg)")
    ax.set_title("orientation error: rotation angle to the truth, each track's constant heading and mounting "
                 "rotations fitted out")
    ax.set_ylabel("deg")
    ax.set_xlabel("time since the first pose (s)")
    ax.legend(loc="upper right", fontsize=8)
    for a in (axes[0], axes[2], axes[3]):
        a.set_xlim(t[0], t[-1])
    fig.suptitle(f"fusiond demo: simulated stylus {dev} against its ground truth "
                 f"(seed {sim.seed}, {timing_summary(sim.config)})")
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    return fig


def _figure(path: str, client: _Client, sim: _Simulator) -> bool:
    """Write :func:`build_figure` as a PNG; False when there was nothing to draw."""
    import matplotlib.pyplot as plt

    fig = build_figure(client.poses, sim)
    if fig is None:
        return False
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def print_summary(client: _Client, sim: _Simulator, status: dict, rc: int, figure: str | None) -> None:
    """Print the session's summary and write its figure.

    Parameters
    ----------
    client : _Client
        The poses it received.
    sim : _Simulator
        What was sent, and the truth.
    status : dict
        The daemon's status document read after the simulator stopped (empty when it did not answer).
    rc : int
        The daemon's exit status after SIGTERM.
    figure : str or None
        Where to write :func:`build_figure` as a PNG; None writes no figure.
    """
    pe, oe, _ = _Scorer(sim.truth).errors(client.poses)
    n_imu = sim.sent["imu"]
    lat = np.array([p.lat for p in client.poses]) if client.poses else np.zeros(1)
    print("\nsummary")
    print(f"  sent: imu {sim.sent['imu']}, dmp {sim.sent['dmp']}, pos {sim.sent['pos']}; "
          f"poses received {len(client.poses)} ({100.0 * len(client.poses) / max(n_imu, 1):.1f} % of IMU samples)")
    print(f"  latency lat: p50 {np.percentile(lat, 50):.0f} us, p99 {np.percentile(lat, 99):.0f} us, "
          f"max {lat.max():.0f} us")
    if len(pe):
        print(f"  against truth (the live table's metrics): |position error| {np.mean(pe):.3f} mm, "
              f"orientation {np.nanmean(oe):.4f} deg")
    trk = tracks(client.poses, sim)
    if trk is not None:
        print(f"  stylus 0, the README's metrics: position MAE (mean |e| over x, y, z) fusiond "
              f"{np.mean(trk.pe_axes):.3f} mm vs hold newest stereo fix {np.nanmean(trk.he_axes):.3f} mm; "
              f"orientation MAE (heading and mounting fitted out) fusiond {np.nanmean(trk.oe):.3f} deg vs hold "
              f"newest DMP fix {np.nanmean(trk.hoe):.3f} deg; {len(trk.spans)} occlusion(s)")
    if status:
        src = status.get("sources", {})
        print("  ingest per stream: " + ", ".join(
            f"{k} {src.get(k, {}).get('packets', 0)} packets" for k in ("imu", "dmp", "pos")))
        reason = status.get("state_reason")
        if reason and (reason.startswith("no sensor data") or "no IMU sample for" in reason):
            reason += "; expected: the demo's senders stop at its end"  # data that stopped, not a fault
        print(f"  daemon (read after the simulator stopped): state {status.get('state')}"
              + (f" ({reason})" if reason else "")
              + f", ticks {status.get('ticks')}, published {status.get('published')}, "
              f"rejected {sum(status.get('rejected', {}).values())}")
    print(f"  daemon exit status after SIGTERM: {rc}")
    if figure is not None:
        if _figure(figure, client, sim):
            print(f"  figure: {figure} (whole track, zoom, position and orientation error beside hold)")
        else:
            print("  figure: not written (no pose matched the truth)")
