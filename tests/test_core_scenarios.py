"""The paper's findings (Section V), reproduced offline on the nonlinear simulator."""
import json
import re
from pathlib import Path

import pytest

from gimc_ros.cli.main import main
from gimc_ros.control.design import GimcDesign, load_latency_budget, load_threshold
from gimc_ros.experiments.scenarios import SCENARIOS
from gimc_ros.sim.closedloop import LEGACY, Scenario, metrics, simulate


@pytest.fixture(scope="module")
def results():
    d = GimcDesign.build()
    thr = load_threshold()
    return {n: {c: metrics(simulate(d, c, s, thr), s) for c in s.controllers} for n, s in SCENARIOS.items()}


def test_nominal_k0_best_and_detector_equals_k0(results):
    m = results["nominal_step"]
    assert all(x["levitated"] for x in m.values())
    assert m["K0"]["iae"] < min(m["K"]["iae"], m["GIMC"]["iae"])
    assert m["K0"]["settling_time_s"] < min(m["K"]["settling_time_s"], m["GIMC"]["settling_time_s"])
    assert m["GIMC_detector"]["switch_times_s"] == []
    assert m["GIMC_detector"]["iae"] == pytest.approx(m["K0"]["iae"], rel=1e-9)


def test_perturbed_k0_deteriorates_and_detector_switches_and_does_better(results):
    m, nom = results["perturbed_step"], results["nominal_step"]
    assert m["K0"]["settling_time_s"] > 3 * nom["K0"]["settling_time_s"]
    g = m["GIMC_detector"]
    assert g["levitated"] and len(g["switch_times_s"]) == 1
    assert 0.5 < g["switch_times_s"][0] < 1.5  # after the fault, before the step
    assert g["iae"] < m["K0"]["iae"] and g["settling_time_s"] < m["K0"]["settling_time_s"]


def test_stability_k0_oscillates_k_unaffected_gimc_switches_and_recovers(results):
    m = results["stability"]
    assert m["K0"]["oscillating"]
    assert m["K"]["levitated"] and not m["K"]["oscillating"] and m["K"]["max_abs_deviation_m"] < 20e-6
    g = m["GIMC_detector"]
    assert g["levitated"] and not g["oscillating"]
    assert len(g["switch_times_s"]) == 1 and 0.5 < g["switch_times_s"][0] < 1.5


def test_hard_switch_from_running_states_is_dangerous_k_reset_and_ramp_are_not():
    """Switch-on with q applied at once, from the states that ran while K0 had the faulty loop,
    throws the ball into the magnet in the perturbed run; the same hard switch with the states
    re-initialised (the default, K from zero state) does not, nor does a ramp with Q reset.

    Issue 12: measured with the |r|-only detector (``LEGACY``: switch at 0.529 s, touch at
    0.538 s). The combined detector, now the default, switches 24 ms earlier (0.505 s), when
    the states hold less of the fault's history: the same hard 'running' switch then peaks at
    0.93 A and does not touch (against 0.68 A for the default init), so it is asserted below
    only as worse than the default, not as a touch."""
    d, thr, s = GimcDesign.build(), load_threshold(), SCENARIOS["perturbed_step"]
    hard = metrics(simulate(d, "GIMC_detector", s, thr, ramp_s=0.0, switch_init="running", **LEGACY), s)
    hard_now = metrics(simulate(d, "GIMC_detector", s, thr, ramp_s=0.0, switch_init="running"), s)
    default = metrics(simulate(d, "GIMC_detector", s, thr), s)
    soft = metrics(simulate(d, "GIMC_detector", s, thr, ramp_s=0.1, switch_init="q_reset"), s)
    assert any(kind == "touch" for _, kind in hard["contact_events"])
    assert hard_now["current_max_A"] > 1.2 * default["current_max_A"]
    for m in (default, soft):
        assert m["contact_events"] == [] and m["current_max_A"] < hard["current_max_A"]
        assert m["levitated"] and not m["oscillating"]


def test_memoryless_rule_chatters_on_the_delay_fault():
    d, thr, s = GimcDesign.build(), load_threshold(), SCENARIOS["stability"]
    m = metrics(simulate(d, "GIMC_detector", s, thr, rule="memoryless"), s)
    assert m["switches"] > 5


def test_sim_cli_writes_metrics_and_plots(tmp_path):
    assert main(["sim", "--scenario", "nominal_step", "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    keys = {"levitated", "overshoot_pct", "rise_time_s", "settling_time_s", "iae", "max_abs_deviation_m",
            "peak_abs_r", "switch_times_s", "current_min_A", "current_max_A"}
    assert set(m) == {"K0", "K", "GIMC", "GIMC_detector"} and all(keys <= set(v) for v in m.values())
    assert (tmp_path / "nominal_step.png").stat().st_size > 10_000


def test_readme_states_the_latency_budget():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    found = re.search(r"latency budget[^\n]*?([0-9.]+) ms", text, re.I)
    assert found and float(found.group(1)) == pytest.approx(load_latency_budget() * 1e3)


def test_bumpless_switch_keeps_the_holding_current_at_a_set_point_off_x():
    """The demo's case: 1 mm step, then the 1.5 ms delay. 'k_reset' (K from zero state) has to
    rebuild the current that holds the ball at 6 mm; 'bumpless' keeps K0's integrator."""
    from gimc_ros.experiments.studies import _after_fault

    d, thr = GimcDesign.build(), load_threshold()
    sc = Scenario("demo", "step, then delay", 4.0, 0.2, [(0.7, "delay_s", 1.5e-3)], 0.7)
    peak = {}
    for init in ("bumpless", "k_reset"):
        tr = simulate(d, "GIMC_detector", sc, thr, latency_s=0.0003, switch_init=init)
        assert metrics(tr, sc)["levitated"]
        peak[init] = _after_fault(tr, 0.7)["peak_abs_deviation_m"]
    assert peak["bumpless"] < 0.8 * peak["k_reset"], peak
