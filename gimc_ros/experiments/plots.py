"""Matplotlib figures of the offline experiments (Agg backend, PNG files)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STYLE = {"K0": ("tab:blue", "--"), "K": ("tab:green", "-."), "GIMC": ("tab:orange", ":"),
         "GIMC_detector": ("tab:red", "-")}


def scenario_figure(name: str, traces: dict, threshold: float, out: Path, title: str) -> Path:
    fig, ax = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    first = next(iter(traces.values()))
    ax[0].plot(first.t_s, first.ref_m * 1e3, color="0.6", lw=1, label="reference")
    for c, tr in traces.items():
        col, ls = STYLE.get(c, ("k", "-"))
        ax[0].plot(tr.t_s, tr.gap_m * 1e3, color=col, ls=ls, lw=1.2, label=c)
        ax[1].plot(tr.t_s, tr.current_A, color=col, ls=ls, lw=1, label=c)
        if c.startswith("GIMC"):
            ax[2].plot(tr.t_s, np.abs(tr.r), color=col, ls=ls, lw=1, label=f"|r| {c}")
            for t in tr.t_s[np.flatnonzero(np.diff(tr.switch.astype(int)) == 1) + 1]:
                for a in ax:
                    a.axvline(t, color=col, lw=0.8, alpha=0.5)
    ax[2].axhline(threshold, color="k", lw=1, ls="--", label="J_th")
    ax[0].set_ylabel("gap (mm)")
    ax[0].invert_yaxis()
    ax[1].set_ylabel("coil current (A)")
    ax[2].set_ylabel("|r| (m)")
    ax[2].set_xlabel("time (s)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8, loc="upper right")
    ax[0].set_title(title)
    fig.tight_layout()
    path = out / f"{name}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
