"""The paper's experiments (Section V), offline on the nonlinear simulator.

Scenarios (``gimc sim --list``), each a scenario file in ``scenario-files/`` (the one source of
truth; format: docs/scenario-files.md):

* ``nominal_step``   -- Fig. 6 / 9: 1 mm step of the reference (gap 5 -> 6 mm) at 0.2 s, Table I plant.
* ``perturbed_step`` -- Fig. 7 / 10: Table II applied at 0.5 s to a ball levitating at X (mass
  0.357 -> 0.197 kg and a 1 ms actuator delay), then the 1 mm step at 1.5 s.
* ``stability``      -- Figs. 11-14: ball held at X, a 1.5 ms delay switched on at 0.5 s.

:func:`run_scenario_file` runs a file of one's own (``gimc sim --scenario-file``). The closed loop
and its metrics are :mod:`gimc_ros.sim.closedloop`.
"""
from __future__ import annotations

from pathlib import Path

from ..control.design import GimcDesign
from ..sim.closedloop import metrics, simulate
from ..sim.scenario_file import ScenarioFile, read_scenario

SCENARIO_DIR = Path(__file__).resolve().parent / "scenario-files"  #: package data (not an importable name)
ORDER = ("nominal_step", "perturbed_step", "stability")  #: the paper's order; other files follow by name


def shipped_files() -> dict[str, ScenarioFile]:
    """The shipped scenario files by name. Read without the nodes' ranges, which this layer cannot
    import (tests/test_scenario_files.py loads them with the ranges too)."""
    files = sorted(SCENARIO_DIR.glob("*.yaml"), key=lambda p: (ORDER.index(p.stem) if p.stem in ORDER else len(ORDER),
                                                                p.stem))
    out = {}
    for p in files:
        sf = read_scenario(p, specs=None)
        if sf.name != p.stem:
            raise ValueError(f"{p}: name {sf.name!r} differs from the file's name")
        out[sf.name] = sf
    return out


SCENARIO_FILES = shipped_files()
SCENARIOS = {n: sf.to_scenario() for n, sf in SCENARIO_FILES.items()}


def run_scenarios(design: GimcDesign, threshold: float, out, names=None, latency_s: float | None = None) -> dict:
    """Simulate every controller of each scenario (the file's noise and first seed; its latency
    unless ``latency_s``), write ``out/<scenario>.png`` (gap, current, |r| against J_th,
    switching instants) and return {scenario: {controller: metrics}}."""
    from .plots import scenario_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = {}
    for n in names or list(SCENARIOS):
        sc, sf = SCENARIOS[n], SCENARIO_FILES[n]
        lat = sf.latency_s if latency_s is None else latency_s
        traces = {c: simulate(design, c, sc, threshold, latency_s=lat, noise_std_m=sf.noise_std_m, seed=sf.seeds[0])
                  for c in sc.controllers}
        res[n] = {c: metrics(tr, sc) for c, tr in traces.items()}
        scenario_figure(n, traces, threshold, out, sc.description)
    return res


def run_scenario_file(design: GimcDesign, sf: ScenarioFile, threshold: float, out,
                      latency_s: float | None = None) -> dict:
    """One run per controller and seed of a scenario file (its latency unless ``latency_s``);
    writes ``out/<name>.png`` of the first seed and returns {controller: {seed: metrics}}, all of
    :func:`~gimc_ros.sim.closedloop.metrics`' keys (the file's ``metrics`` select what is kept)."""
    from .plots import scenario_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sc = sf.to_scenario()
    lat = sf.latency_s if latency_s is None else latency_s
    res, first = {}, {}
    for c in sf.controllers:
        res[c] = {}
        for seed in sf.seeds:
            tr = simulate(design, c, sc, threshold, latency_s=lat, noise_std_m=sf.noise_std_m, seed=seed)
            res[c][seed] = metrics(tr, sc)
            first.setdefault(c, tr)
    scenario_figure(sf.name, first, threshold, out, sf.description or sf.name)
    return res
