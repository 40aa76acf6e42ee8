"""Scenario files (docs/scenario-files.md): the shipped files are the paper's three scenarios
(same description, same metrics as the Scenario objects they replaced), files round-trip, every
refusal names the field and what is allowed, and ``gimc sim --scenario-file`` runs a file end to
end (exit 2, nothing run, on a bad one)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gimc_ros.cli.main import main
from gimc_ros.control.design import GimcDesign, load_threshold
from gimc_ros.control.plant import NOMINAL, PERTURBED_DELAY_S, PERTURBED_MASS_KG, STABILITY_DELAY_S, TS_S
from gimc_ros.experiments.scenarios import SCENARIO_DIR, SCENARIO_FILES, SCENARIOS
from gimc_ros.ros.scenario_file import ScenarioFileError, load_scenario_file, parse_scenario_file, scenario_specs
from gimc_ros.ros.specs import controller_specs, plant_specs
from gimc_ros.sim.closedloop import CONTROLLERS, METRIC_KEYS, STEP_M, Scenario, metrics, simulate
from gimc_ros.sim.scenario_file import (
    DEFAULT_NOISE_STD_M,
    PLANT_PARAMS,
    dump_scenario,
    parse_scenario,
    read_scenario,
)
from gimc_ros.sim.simulator import MaglevSimulator, SimConfig

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "docs" / "scenario-example.yaml"
#: the paper's scenarios as gimc_ros.experiments.scenarios described them before the files
OLD = {
    "nominal_step": Scenario("nominal_step", "1 mm step, nominal plant (Fig. 6, 9)", 1.2, 0.2, [], 0.2),
    "perturbed_step": Scenario("perturbed_step", "Table II (m = 0.197 kg, 1 ms delay) at 0.5 s, 1 mm step at 1.5 s "
                               "(Fig. 7, 10)", 2.5, 1.5, [(0.5, "mass_kg", PERTURBED_MASS_KG),
                                                         (0.5, "delay_s", PERTURBED_DELAY_S)], 1.5),
    "stability": Scenario("stability", "ball at X, 1.5 ms delay switched on at 0.5 s (Figs. 11-14)", 3.0, None,
                          [(0.5, "delay_s", STABILITY_DELAY_S)], 0.5, ("K0", "K", "GIMC_detector")),
}
BASE = "version: 1\nname: case\nduration_s: 1.0\n"


def test_shipped_files_are_the_old_scenarios():
    assert list(SCENARIOS) == list(OLD) + ["demo"]  # the paper's three, then what gimc demo runs
    for n, old in OLD.items():
        new = SCENARIOS[n]
        assert (new.name, new.description, new.duration_s, new.window_start_s, tuple(new.controllers)) == (
            old.name, old.description, old.duration_s, old.window_start_s, tuple(old.controllers))
        assert sorted(new.faults) == sorted(old.faults)
        assert new.references == ([] if old.step_time_s is None else [(old.step_time_s, STEP_M)])
        assert new.step_time_s is None and new.plant == {}
        sf = SCENARIO_FILES[n]  # the run settings of `gimc sim` before: no latency, 2 um noise, seed 1
        assert (sf.latency_s, sf.noise_std_m, sf.seeds, sf.metrics) == (0.0, 2e-6, (1,), METRIC_KEYS)


def test_shipped_files_pass_the_node_ranges():
    for n, sf in SCENARIO_FILES.items():
        assert load_scenario_file(SCENARIO_DIR / f"{n}.yaml") == sf
    assert load_scenario_file(EXAMPLE).name == "step_up_down_coil_fault"
    specs = {s.name: s for s in plant_specs()}
    assert DEFAULT_NOISE_STD_M == specs["noise_std_m"].default
    # the plant parameters a file may set are exactly plant_sim_node's runtime ones (not its
    # timing), each a settable attribute of the simulator
    runtime = {s.name for s in plant_specs() if not s.read_only} - {"lockstep_latency_s"}
    assert set(PLANT_PARAMS) == runtime
    sim = MaglevSimulator()
    for p in PLANT_PARAMS:
        setattr(sim, p, getattr(sim, p))
    assert scenario_specs()["reference_m"] == next(s for s in controller_specs(1e-5) if s.name == "reference_m")


def test_gimc_sim_all_metrics_identical_to_the_old_scenarios(tmp_path):
    d, thr = GimcDesign.build(), load_threshold()
    before = {n: {c: metrics(simulate(d, c, s, thr), s) for c in s.controllers} for n, s in OLD.items()}
    assert main(["sim", "--scenario", "all", "--out", str(tmp_path)]) == 0
    got = json.loads((tmp_path / "metrics.json").read_text())
    assert {n: got[n] for n in OLD} == json.loads(json.dumps(before))
    for n in OLD:
        assert (tmp_path / f"{n}.png").is_file()


def test_metric_keys_are_the_metrics():
    d = GimcDesign.build()
    assert tuple(metrics(simulate(d, "K0", OLD["nominal_step"], 1.0), OLD["nominal_step"])) == METRIC_KEYS


@pytest.mark.parametrize("path", [*sorted(SCENARIO_DIR.glob("*.yaml")), EXAMPLE], ids=lambda p: p.name)
def test_round_trip(path):
    sf = load_scenario_file(path)
    text = dump_scenario(sf)
    assert parse_scenario_file(text) == sf
    assert dump_scenario(parse_scenario_file(text)) == text


def test_round_trip_of_every_field_and_lenient_numbers():
    text = BASE + ("description: all of it\nwindow_start_s: 0.25\nplant: {mass_kg: 0.3, coil_gain: 1}\n"
                   "events:\n  - {t_s: 0.5, reference_m: -1e-3}\n  - {t_s: 0.1, sensor_bias_m: 1.0e-4}\n"
                   "  - {t_s: 0.5, reference_m: 0}\nlatency_s: 3e-4\nnoise_std_m: 1.0e-6\nseeds: [3, 1]\n"
                   "controllers: [GIMC_legacy, K0]\nmetrics: [iae, levitated]\n")
    sf = parse_scenario_file(text)
    assert sf.plant == {"mass_kg": 0.3, "coil_gain": 1.0, "noise_std_m": 1e-6}
    # time order, equal times in the file's order; 1e-3 (a string to PyYAML) is a number
    assert sf.timed_events() == ((0.1, "sensor_bias_m", 1e-4), (0.5, "reference_m", -1e-3), (0.5, "reference_m", 0.0))
    assert (sf.latency_s, sf.seeds, sf.controllers, sf.metrics) == (3e-4, (3, 1), ("GIMC_legacy", "K0"), ("iae", "levitated"))
    assert parse_scenario_file(dump_scenario(sf)) == sf
    sc = sf.to_scenario()
    assert sc.plant == {"mass_kg": 0.3, "coil_gain": 1.0} and sc.faults == [(0.1, "sensor_bias_m", 1e-4)]
    assert sc.references == [(0.5, -1e-3), (0.5, 0.0)]


def test_defaults():
    sf = parse_scenario_file(BASE)
    assert (sf.description, sf.window_start_s, sf.plant, sf.events, sf.latency_s, sf.noise_std_m, sf.seeds,
            sf.controllers, sf.metrics) == ("", 0.0, {}, (), 0.0, 2e-6, (1,), CONTROLLERS, METRIC_KEYS)


ALLOWED_TOP = "allowed: version, name, description, duration_s, window_start_s, plant, events, latency_s"
BAD = [  # (id, file text, what the message must say)
    ("syntax", BASE + "plant: {mass_kg: 0.3\n", ["case.yaml:4:", "YAML syntax error", "flow mapping (line 4)",
                                                 "expected ',' or '}'"]),
    ("syntax_indent", BASE + "  x: 1\n", ["case.yaml:4:", "YAML syntax error", "mapping values are not allowed"]),
    ("empty", "", ["case.yaml:", "empty", "version, name, duration_s"]),
    ("not_a_mapping", "- 1\n", ["must be a mapping", "got type list"]),
    ("unknown_key", BASE + "durations: 2\n", ["case.yaml:4:", "unknown key 'durations'", ALLOWED_TOP]),
    ("duplicate_key", BASE + "name: other\n", ["case.yaml:4:", "duplicate key 'name'", "line 2"]),
    ("missing_key", "version: 1\nname: case\n", ["missing key 'duration_s'", "required: version, name, duration_s"]),
    ("version", BASE.replace("version: 1", "version: 2"), ["case.yaml:1:", "version = 2 refused", "must be 1"]),
    ("name", BASE.replace("name: case", "name: My-Case"), ["name = 'My-Case' refused", "[a-z0-9_]+"]),
    ("description_type", BASE + "description: [a]\n", ["description = ['a'] refused", "a string", "got type list"]),
    ("duration_range", BASE.replace("1.0", "601"), ["case.yaml:3:", "duration_s = 601 refused", "(0, 600] s"]),
    ("duration_zero", BASE.replace("1.0", "0"), ["duration_s = 0 refused", "(0, 600] s"]),
    ("duration_type", BASE.replace("1.0", "long"), ["duration_s = 'long' refused", "(0, 600] s", "got type str"]),
    ("duration_nan", BASE.replace("1.0", ".nan"), ["duration_s = nan refused", "(0, 600] s"]),
    ("window", BASE + "window_start_s: 1.0\n", ["window_start_s = 1.0 refused", "[0, 1) s"]),
    ("plant_unknown", BASE + "plant: {mass: 0.3}\n", ["plant.mass: unknown key 'mass'", "allowed: mass_kg, delay_s, "
                                                      "noise_std_m, force_disturbance_N, sensor_gain, sensor_bias_m, coil_gain"]),
    ("plant_range", BASE + "plant: {mass_kg: 3}\n", ["case.yaml:4:", "plant.mass_kg = 3 refused", "[0.05, 2] kg"]),
    ("plant_type", BASE + "plant: {delay_s: true}\n", ["plant.delay_s = True refused", "[0, 0.01] s", "got type bool"]),
    ("plant_not_mapping", BASE + "plant: [mass_kg]\n", ["plant = ['mass_kg'] refused", "a mapping", "got type list"]),
    ("noise_range", BASE + "noise_std_m: 1.0e-3\n", ["noise_std_m = 0.001 refused", "[0, 0.0001] m"]),
    ("noise_twice", BASE + "noise_std_m: 1.0e-6\nplant: {noise_std_m: 2.0e-6}\n", ["contradicts plant.noise_std_m"]),
    ("events_type", BASE + "events: {t_s: 0.5}\n", ["events = {'t_s': 0.5} refused", "a list", "got type dict"]),
    ("event_unknown", BASE + "events:\n  - {t_s: 0.5, refrence_m: 0.001}\n",
     ["case.yaml:5:", "events[0].refrence_m: unknown key 'refrence_m'", "allowed: t_s, mass_kg", "reference_m"]),
    ("event_no_t", BASE + "events:\n  - {delay_s: 0.001}\n", ["events[0]: missing key 't_s'"]),
    ("event_t_range", BASE + "events:\n  - {t_s: 0.2, delay_s: 0.001}\n  - {t_s: 1.0, delay_s: 0}\n",
     ["case.yaml:6:", "events[1].t_s = 1.0 refused", "[0, 1) s", "[0, duration_s)"]),
    ("event_t_negative", BASE + "events:\n  - {t_s: -0.1, delay_s: 0.001}\n", ["events[0].t_s = -0.1 refused"]),
    ("event_two_params", BASE + "events:\n  - {t_s: 0.5, delay_s: 0.001, mass_kg: 0.3}\n",
     ["events[0]: give exactly one parameter per event (got delay_s, mass_kg)"]),
    ("event_no_param", BASE + "events:\n  - {t_s: 0.5}\n", ["exactly one parameter per event (got none)"]),
    ("reference_range", BASE + "events:\n  - {t_s: 0.5, reference_m: 0.005}\n",
     ["case.yaml:5:", "events[0].reference_m = 0.005 refused", "[-0.002, 0.003] m", "the controller's reference_m"]),
    ("event_range", BASE + "events:\n  - {t_s: 0.5, coil_gain: 0.1}\n",
     ["events[0].coil_gain = 0.1 refused", "[0.3, 1.5]", "plant_sim_node's coil_gain"]),
    ("event_type", BASE + "events:\n  - {t_s: 0.5, delay_s: [1]}\n", ["events[0].delay_s = [1] refused", "got type list"]),
    ("latency", BASE + "latency_s: 0.02\n", ["latency_s = 0.02 refused", "[0, 0.01] s"]),
    ("seeds_type", BASE + "seeds: 1\n", ["seeds = 1 refused", "a list of 1 to 100 ints", "got type int"]),
    ("seeds_range", BASE + "seeds: [1, -2]\n", ["seeds[1] = -2 refused", "[0, 2147483647]"]),
    ("seeds_float", BASE + "seeds: [1.5]\n", ["seeds[0] = 1.5 refused", "an int"]),
    ("seeds_twice", BASE + "seeds: [1, 1]\n", ["seeds[1]: seed 1 is listed twice"]),
    ("controllers", BASE + "controllers: [K0, PID]\n", ["controllers[1] = 'PID' refused", "K0, K, GIMC, GIMC_detector"]),
    ("controllers_empty", BASE + "controllers: []\n", ["controllers = [] refused", "a list of 1 to"]),
    ("metrics", BASE + "metrics: [iae, rms]\n", ["metrics[1] = 'rms' refused", "levitated, contact_events, iae"]),
    ("metrics_twice", BASE + "metrics: [iae, iae]\n", ["metrics[1]: 'iae' is listed twice"]),
]


@pytest.mark.parametrize("text,names", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_files_refused_naming_the_field_and_what_is_allowed(text, names):
    with pytest.raises(ScenarioFileError) as e:
        parse_scenario_file(text, "case.yaml")
    for n in names:
        assert n in str(e.value), (n, str(e.value))


def test_without_the_node_ranges_only_the_ranges_are_unchecked():
    text = BASE + "plant: {mass_kg: 3}\n"
    assert parse_scenario(text, specs=None).plant == {"mass_kg": 3.0}
    with pytest.raises(ScenarioFileError, match="duration_s = 700 refused"):
        parse_scenario(BASE.replace("1.0", "700"), specs=None)
    with pytest.raises(ScenarioFileError, match="does not exist"):
        read_scenario("/nonexistent/case.yaml", specs=None)


def test_several_reference_events_are_the_steps_of_the_trace():
    sf = parse_scenario_file(BASE.replace("1.0", "1.5") + "window_start_s: 0.3\nevents:\n"
                             "  - {t_s: 0.1, reference_m: 0.001}\n  - {t_s: 0.4, reference_m: -0.001}\n"
                             "  - {t_s: 0.7, reference_m: 0.0}\n  - {t_s: 0.9, reference_m: 0.0025}\n")
    sc = sf.to_scenario()
    tr = simulate(GimcDesign.build(), "K0", sc, 1.0)
    X = NOMINAL.gap_op_m
    k = np.arange(len(tr.t_s))
    for k0, k1, r in ((0, 100, 0.0), (100, 400, 1e-3), (400, 700, -1e-3), (700, 900, 0.0), (900, 1500, 2.5e-3)):
        assert np.all(tr.ref_m[(k >= k0) & (k < k1)] == X + r)
        assert abs(tr.gap_m[k1 - 1] - (X + r)) < 50e-6  # the ball followed each step
    m = metrics(tr, sc)
    # the step metrics describe the first step in the window (0.4 s, 1 -> -1 mm), up to the next
    assert m["levitated"] and 0.0 < m["settling_time_s"] < 0.3 and m["overshoot_pct"] > 0
    with pytest.raises(ValueError, match="reference events"):
        simulate(GimcDesign.build(), "K0", sc, 1.0, step_back_s=0.5)


def test_plant_values_and_events_applied_as_plant_sim_node_does():
    d = GimcDesign.build()
    sc = parse_scenario_file(BASE.replace("1.0", "0.3") + "plant: {coil_gain: 0.8, mass_kg: 0.3}\n").to_scenario()
    tr = simulate(d, "K0", sc, 1.0, seed=4)
    node_sim = MaglevSimulator(SimConfig(params=NOMINAL, seed=4, coil_gain=0.8))  # plant_sim_node's construction
    node_sim.mass_kg = 0.3
    assert tr.current_A[0] == node_sim.current_A
    # an event between samples applies at the next sample, before its measurement
    runs = {t: simulate(d, "K0", Scenario("e", "", 0.4, None, [(t, "sensor_bias_m", 1e-4)]), 1.0).gap_m
            for t in (0.2, 0.2005, 0.201)}
    assert np.array_equal(runs[0.2005], runs[0.201]) and not np.array_equal(runs[0.2], runs[0.201])
    assert math.isclose(runs[0.2][int(round(0.2 / TS_S))], runs[0.201][int(round(0.2 / TS_S))])


CASE = """version: 1
name: up_down
description: "up and back down, coil fault"
duration_s: 1.0
window_start_s: 0.1
events:
  - {t_s: 0.1, reference_m: 0.001}
  - {t_s: 0.4, coil_gain: 0.8}
  - {t_s: 0.6, reference_m: 0.0}
seeds: [1, 2]
controllers: [K0, GIMC_detector]
metrics: [levitated, max_abs_deviation_m, settling_time_s]
"""


def _gimc(args, cwd):
    return subprocess.run([sys.executable, "-m", "gimc_ros.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_gimc_sim_scenario_file_end_to_end(tmp_path):
    (tmp_path / "case.yaml").write_text(CASE)
    r = _gimc(["sim", "--scenario-file", "case.yaml", "--out", "res"], tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    m = json.loads((tmp_path / "res" / "metrics.json").read_text())
    assert (m["scenario"], m["seeds"], m["latency_s"]) == ("up_down", [1, 2], 0.0)
    assert list(m["metrics"]) == ["K0", "GIMC_detector"]
    for per_seed in m["metrics"].values():
        assert list(per_seed) == ["1", "2"]
        for v in per_seed.values():
            assert list(v) == ["levitated", "max_abs_deviation_m", "settling_time_s"] and v["levitated"]
    assert (tmp_path / "res" / "up_down.png").is_file()
    assert "seed 2" in r.stdout


def test_gimc_sim_bad_scenario_file_exits_2_and_runs_nothing(tmp_path):
    (tmp_path / "bad.yaml").write_text(CASE.replace("reference_m: 0.001", "reference_m: 0.01"))
    r = _gimc(["sim", "--scenario-file", "bad.yaml", "--out", "res"], tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "bad.yaml:7: events[0].reference_m = 0.01 refused" in r.stderr and "[-0.002, 0.003] m" in r.stderr
    assert not (tmp_path / "res").exists()
    r = _gimc(["sim", "--scenario-file", "missing.yaml"], tmp_path)
    assert r.returncode == 2 and "missing.yaml: does not exist" in r.stderr
    r = _gimc(["sim", "--scenario", "stability", "--scenario-file", "bad.yaml"], tmp_path)
    assert r.returncode == 2 and "not allowed with" in r.stderr


def test_loading_a_file_needs_no_ros(tmp_path):
    code = ("import sys; from gimc_ros.ros.scenario_file import load_scenario_file; "
            "import gimc_ros.experiments.scenarios; "
            f"load_scenario_file({str(EXAMPLE)!r}); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rcl_interfaces')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr


def test_gimc_sim_list_names_the_files():
    r = _gimc(["sim", "--list"], ROOT)
    assert r.returncode == 0
    for n in OLD:
        assert n in r.stdout and str(SCENARIO_DIR / f"{n}.yaml") in r.stdout
