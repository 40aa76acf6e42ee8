"""The delay x mass survival sweep (issue 5) and its finer grid (issue 12):
``gimc study sweep`` (13 x 7 = 91 cells) and ``gimc study sweep_fine`` (13 x 15 = 195 cells).

Each cell (one mass, one delay, four controllers) is one call of :func:`_sweep_cell`, spread
over the workers of a :class:`~.parallel.Backend` (docs/scaling.md); seeded and reproducible.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..control.design import GimcDesign
from ..sim.closedloop import Scenario, metrics, simulate
from .parallel import Backend, map_cells
from .tables import write_study

SWEEP_DELAYS_S = tuple(round(0.25e-3 * i, 6) for i in range(13))  # 0 .. 3 ms
SWEEP_MASSES_KG = (0.15, 0.2, 0.25, 0.3, 0.357, 0.4, 0.45)
FINE_DELAYS_S = tuple(round(0.25e-3 * i, 6) for i in range(13))  #: the fine sweep: 0 .. 3 ms
FINE_MASSES_KG = tuple(round(0.15 + 0.025 * i, 4) for i in range(15))  #: 0.15 .. 0.5 kg
SWEEP_CONTROLLERS = ("K0", "K", "GIMC_legacy", "GIMC_detector")


def _sweep_cell(args) -> list[bool]:
    design, threshold, ctrls, m, d = args
    sc = Scenario("sweep", "", 3.0, None, [(0.5, "mass_kg", m), (0.5, "delay_s", d)], 0.5, ctrls)
    out = []
    for c in ctrls:
        mm = metrics(simulate(design, c, sc, threshold), sc)
        out.append(mm["levitated"] and not mm["oscillating"])
    return out


def sweep_study(design: GimcDesign, threshold: float, out: Path | None = None,
                delays_s=SWEEP_DELAYS_S, masses_kg=SWEEP_MASSES_KG, name: str = "sweep",
                backend: Backend | None = None) -> dict:
    """Survive (ball levitated, oscillation decayed) / fail for K0, K and GIMC with detector
    over delay x mass, both applied at 0.5 s to a ball levitating at X, 3 s runs (GIMC_legacy:
    the |r|-only detector before issue 12)."""
    ctrls = SWEEP_CONTROLLERS
    cells = [(design, threshold, ctrls, m, d) for m in masses_kg for d in delays_s]
    flat = map_cells(_sweep_cell, cells, backend, label=name)
    grid = {c: np.array([f[k] for f in flat], dtype=bool).reshape(len(masses_kg), len(delays_s))
            for k, c in enumerate(ctrls)}
    res = {"delays_s": list(delays_s), "masses_kg": list(masses_kg),
           "survives": {c: g.tolist() for c, g in grid.items()},
           "gimc_survives_where_k_survives": bool(np.all(grid["GIMC_detector"] | ~grid["K"])),
           "legacy_survives_where_k_survives": bool(np.all(grid["GIMC_legacy"] | ~grid["K"]))}
    if out is not None:
        _sweep_plot(grid, delays_s, masses_kg, out / f"{name}.png")
        lines = []
        for c in ctrls:
            lines += [f"**{c}** (S = survives, x = fails)", "",
                      "| mass \\ delay (ms) | " + " | ".join(f"{d * 1e3:g}" for d in delays_s) + " |",
                      "|---|" + "---|" * len(delays_s)]
            for i, m in enumerate(masses_kg):
                lines.append(f"| {m:g} | " + " | ".join("S" if v else "x" for v in grid[c][i]) + " |")
            lines.append("")
        lines.append(f"GIMC survives wherever K survives: {res['gimc_survives_where_k_survives']} "
                     f"(|r| only: {res['legacy_survives_where_k_survives']})")
        write_study(out, name, res, lines)
    return res


def _sweep_plot(grid: dict, delays_s, masses_kg, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, len(grid), figsize=(17, 4), sharey=True)
    for a, (c, g) in zip(ax, grid.items()):
        a.imshow(g, origin="lower", cmap="RdYlGn", vmin=0, vmax=1, aspect="auto",
                 extent=(delays_s[0] * 1e3 - 0.125, delays_s[-1] * 1e3 + 0.125, -0.5, len(masses_kg) - 0.5))
        a.set_title(f"{c}: green = survives")
        a.set_xlabel("delay (ms)")
        a.set_yticks(range(len(masses_kg)), [f"{m:g}" for m in masses_kg])
    ax[0].set_ylabel("mass (kg)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fine_sweep_study(design: GimcDesign, threshold: float, out: Path | None = None,
                     backend: Backend | None = None) -> dict:
    """The sweep on the finer grid of issue 12: 0-3 ms step 0.25 x 0.15-0.5 kg step 0.025 (195 cells)."""
    return sweep_study(design, threshold, out, FINE_DELAYS_S, FINE_MASSES_KG, name="sweep_fine", backend=backend)
