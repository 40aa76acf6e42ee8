"""The paper's experiments (Section V), offline on the nonlinear simulator.

Scenarios (``gimc sim --list``):

* ``nominal_step``   -- Fig. 6 / 9: 1 mm step of the reference (gap 5 -> 6 mm) at 0.2 s, Table I plant.
* ``perturbed_step`` -- Fig. 7 / 10: Table II applied at 0.5 s to a ball levitating at X (mass
  0.357 -> 0.197 kg and a 1 ms actuator delay), then the 1 mm step at 1.5 s.
* ``stability``      -- Figs. 11-14: ball held at X, a 1.5 ms delay switched on at 0.5 s.

The closed loop and its metrics are :mod:`gimc_ros.sim.closedloop`.
"""
from __future__ import annotations

from pathlib import Path

from ..control.design import GimcDesign
from ..control.plant import PERTURBED_DELAY_S, PERTURBED_MASS_KG, STABILITY_DELAY_S
from ..sim.closedloop import Scenario, metrics, simulate

SCENARIOS = {
    s.name: s
    for s in (
        Scenario("nominal_step", "1 mm step, nominal plant (Fig. 6, 9)", 1.2, 0.2, [], 0.2),
        Scenario("perturbed_step", "Table II (m = 0.197 kg, 1 ms delay) at 0.5 s, 1 mm step at 1.5 s (Fig. 7, 10)",
                 2.5, 1.5, [(0.5, "mass_kg", PERTURBED_MASS_KG), (0.5, "delay_s", PERTURBED_DELAY_S)], 1.5),
        Scenario("stability", "ball at X, 1.5 ms delay switched on at 0.5 s (Figs. 11-14)", 3.0, None,
                 [(0.5, "delay_s", STABILITY_DELAY_S)], 0.5, ("K0", "K", "GIMC_detector")),
    )
}



def run_scenarios(design: GimcDesign, threshold: float, out, names=None, latency_s: float = 0.0) -> dict:
    """Simulate every controller of each scenario, write ``out/<scenario>.png`` (gap, current,
    |r| against J_th, switching instants) and return {scenario: {controller: metrics}}."""
    from .plots import scenario_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = {}
    for n in names or list(SCENARIOS):
        sc = SCENARIOS[n]
        traces = {c: simulate(design, c, sc, threshold, latency_s=latency_s) for c in sc.controllers}
        res[n] = {c: metrics(tr, sc) for c, tr in traces.items()}
        scenario_figure(n, traces, threshold, out, sc.description)
    return res
