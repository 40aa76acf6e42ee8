"""Detector threshold J_th by (7), and the loop-latency budget of the timing model.

J_th (7) is the largest |r| the nominal plant (Delta = 0) produces over the admissible inputs.
We estimate it from nominal closed-loop runs of the nonlinear simulator with K0 in the loop and
q never applied (so r is what the detector sees before any switch): the sensor-noise model,
every seed in ``SEEDS``, the reference move the service sees (the 1 mm step, gap 5 -> 6 mm), and the loop
latencies 0 and the latency budget (|r| grows with the latency, so the two ends bound it). J_th = ``MARGIN`` x that maximum.

Measured limitation: moving the ball *up* by 1 mm (6 -> 5 mm, or 5 -> 4 mm) excites the magnet's
nonlinearity much more, |r| up to about 1.3e-4, three times J_th: such a move switches to K
(safe, K is the robust controller, but K0's performance is lost until the switch is reset). A
fixed threshold on a linear-model residual cannot tell a 1 mm nonlinear excursion from a fault.

Scale: f is a prediction error of the gap in metres (M~ has unit feed-through), and r is its
2 Hz low-pass, so J_th is a few tens of micrometres. The paper's 4.5e-5 is of the same order,
but it belongs to its own L and units and the agreement should not be read as more than that.
"""
from __future__ import annotations

import numpy as np

from ..control.design import GimcDesign
from ..sim.closedloop import Scenario, metrics, simulate
from .scenarios import SCENARIOS

MARGIN = 1.5
SEEDS = (1, 2, 3)
#: the reference profile of the calibration runs: +1 mm at 0.2 s, held for 1 s
CALIBRATION = Scenario("calibration", "nominal plant, 1 mm step", 1.2, 0.2, [], 0.2, ("GIMC_detector",))
#: latencies studied by the timing model: 0 to 0.9 ms in 0.1 ms, and a full sample late
LATENCIES_S = tuple(round(0.1e-3 * i, 6) for i in range(10)) + (1e-3,)


def nominal_max_abs_r(design: GimcDesign, latencies_s=(0.0,), seeds=SEEDS) -> float:
    worst = 0.0
    for lat in latencies_s:
        for seed in seeds:
            tr = simulate(design, "GIMC_detector", CALIBRATION, threshold=1.0, latency_s=lat,
                          seed=seed)
            worst = max(worst, float(np.max(np.abs(tr.r))))
    return worst


def calibrate_threshold(design: GimcDesign, budget_s: float, margin: float = MARGIN) -> dict:
    base = nominal_max_abs_r(design, (0.0, budget_s))
    return {"threshold": margin * base, "nominal_max_abs_r": base, "margin": margin,
            "latencies_s": [0.0, budget_s], "seeds": list(SEEDS)}


#: K0 keeps its nominal performance while the IAE of its 1 mm step is within this factor of the
#: zero-latency IAE (and the ball levitates)
IAE_TOL = 1.05


def k0_latency_rows(design: GimcDesign, latencies_s=LATENCIES_S) -> list[dict]:
    """K0's nominal 1 mm step metrics for each loop latency of the timing model."""
    nom = SCENARIOS["nominal_step"]
    rows = []
    for lat in latencies_s:
        mk = metrics(simulate(design, "K0", nom, 1.0, latency_s=lat), nom)
        rows.append({"latency_s": lat, "K0_overshoot_pct": mk["overshoot_pct"],
                     "K0_settling_time_s": mk["settling_time_s"], "K0_iae": mk["iae"],
                     "K0_levitated": mk["levitated"]})
    return rows


def add_stability_rows(design: GimcDesign, rows: list[dict], threshold: float) -> list[dict]:
    """Add, for each latency, whether the stability run (GIMC with detector, 1.5 ms delay at
    0.5 s) ends levitated, its peak deviation and switch time."""
    stab = SCENARIOS["stability"]
    for row in rows:
        ms = metrics(simulate(design, "GIMC_detector", stab, threshold, latency_s=row["latency_s"]), stab)
        row.update(stability_levitated=ms["levitated"],
                   stability_max_abs_deviation_m=ms["max_abs_deviation_m"],
                   stability_switch_times_s=ms["switch_times_s"][:3])
    return rows


def latency_budget(rows: list[dict]) -> float:
    """Largest studied latency up to which every row keeps K0's nominal performance (IAE within
    ``IAE_TOL``) and, where studied, the stability run ends levitated."""
    ref_iae = rows[0]["K0_iae"]
    budget = 0.0
    for row in rows:
        ok = (row["K0_levitated"] and row["K0_iae"] <= IAE_TOL * ref_iae
              and row.get("stability_levitated", True))
        if not ok:
            break
        budget = row["latency_s"]
    return budget


def calibrate(design: GimcDesign) -> dict:
    """Budget from K0's performance, J_th over latencies up to it, then the stability check."""
    rows = k0_latency_rows(design)
    budget = latency_budget(rows)
    thr = calibrate_threshold(design, budget)
    add_stability_rows(design, rows, thr["threshold"])
    budget = latency_budget(rows)
    return {"latency_budget_s": budget, "threshold": thr, "latency_rows": rows}
