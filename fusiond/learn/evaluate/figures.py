"""The report's PNGs: the Table 1 plot, Fig. 4 per ratio, Fig. 5 (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _save(fig, path: Path) -> str:
    """Lay out, write at 110 dpi and close ``fig``; its path as a string."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def make_figures(res: dict, figdir: str | Path) -> dict[str, str]:
    """Write the PNGs (Table 1 plot, Fig. 4 per ratio, Fig. 5) into ``figdir``; returns name -> path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figdir = Path(figdir)
    figdir.mkdir(parents=True, exist_ok=True)
    out = {}
    # Table 1 as a plot: MAE per axis vs ratio, model and baselines
    ratios = sorted(int(n) for n in res["orientation"])
    if ratios:
        fig, axs = plt.subplots(1, 3, figsize=(13, 4), sharey=False)
        for ax, (c, name) in zip(axs, ((1, "pitch"), (2, "roll"), (0, "yaw"))):
            series = {"OCasLSTM": [res["orientation"][str(n)]["ocaslstm"]["label"][c] for n in ratios]}
            for b in ("constant_velocity", "strapdown", "kalman", "kalman_open_loop"):
                series[b] = [res["orientation"][str(n)]["baselines"][b]["label"][c] for n in ratios]
            for lab, ys in series.items():
                ax.plot(ratios, ys, marker="o", lw=2 if lab == "OCasLSTM" else 1, label=lab)
            ax.set_title(f"{name}: MAE vs DMP labels")
            ax.set_xlabel("increase ratio n")
            ax.set_ylabel("MAE of the n-step increment (deg)")
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
        axs[0].legend(fontsize=8)
        out["table1"] = _save(fig, figdir / "table1_orientation_mae.png")
    # Fig. 4: predicted vs actual orientation, per ratio
    for n, arr in sorted(res.get("_fig4", {}).items()):
        if not arr:
            continue
        fig, axs = plt.subplots(3, 2, figsize=(13, 7), sharex=True)
        for row, (c, name) in enumerate(((0, "yaw"), (1, "pitch"), (2, "roll"))):
            ax = axs[row, 0]
            ax.plot(arr["t"], arr["actual"][:, c], lw=1.5, label="actual (DMP label)")
            ax.plot(arr["t"], arr["predicted"][:, c], lw=1, ls="--", label="predicted (OCasLSTM)")
            ax.set_ylabel(f"{name} (deg)")
            ax.grid(True, alpha=0.3)
            ax2 = axs[row, 1]
            ax2.plot(arr["t"], (arr["predicted"][:, c] - arr["actual"][:, c]), lw=0.8, color="C3")
            ax2.set_ylabel(f"{name} error (deg)")
            ax2.grid(True, alpha=0.3)
        axs[0, 0].legend(fontsize=8)
        axs[0, 0].set_title(f"OCasLSTM n={n}: orientation on the test split")
        axs[0, 1].set_title("predicted - actual")
        axs[-1, 0].set_xlabel("time in the test split (s)")
        axs[-1, 1].set_xlabel("time in the test split (s)")
        out[f"fig4_n{n}"] = _save(fig, figdir / f"fig4_orientation_n{n}.png")
    # Fig. 5: per-unit MAE of PCasLSTM for each init
    if res["position"]:
        fig, axs = plt.subplots(1, 2, figsize=(13, 4.5), sharey=True)
        for ax, ref in zip(axs, ("label", "truth")):
            any_init = None
            for i, (init, r) in enumerate(res["position"].items()):
                any_init = r
                ys = [float(np.nanmean(u[ref])) for u in r["units"]]
                ax.plot(range(1, len(ys) + 1), ys, marker="o", color=f"C{i}", label=f"PCasLSTM {init}")
                ax.axhline(float(np.nanmean(r["baselines"]["strapdown"][ref])), color=f"C{i}", ls=":", lw=1,
                           label=f"strapdown ({init} velocity)")
            for b, st in (("constant_velocity", "--"), ("kalman", "-."), ("kalman_open_loop", (0, (1, 3)))):
                ax.axhline(float(np.nanmean(any_init["baselines"][b][ref])), color="k", ls=st, lw=1, label=b)
            ax.set_title(f"position MAE per CasLSTM unit vs {'stereo labels' if ref == 'label' else 'truth'}")
            ax.set_xlabel("CasLSTM unit")
            ax.set_xticks(range(1, len(any_init["units"]) + 1))
            ax.set_ylabel("MAE, mean of x/y/z (mm)")
            ax.grid(True, alpha=0.3)
        axs[0].legend(fontsize=7)
        out["fig5"] = _save(fig, figdir / "fig5_position_units.png")
    return out
