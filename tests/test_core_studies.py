"""Beyond the paper: switching without the transient, threshold calibration, more faults, sweep."""
import csv

import numpy as np
import pytest

from gimc_ros.cli.main import main
from gimc_ros.control.design import GimcDesign, load_threshold
from gimc_ros.experiments.scenarios import SCENARIOS
from gimc_ros.experiments.studies import (
    DEFAULT_STRATEGY,
    HARD_STRATEGY,
    calibration_study,
    fault_study,
    sweep_study,
    switching_study,
    threshold_from_recording,
)
from gimc_ros.sim.closedloop import simulate


@pytest.fixture(scope="module")
def design():
    return GimcDesign.build()


@pytest.fixture(scope="module")
def switching(design):
    return switching_study(design, load_threshold())


def test_default_switching_beats_the_hard_switch_by_2x(switching):
    d, h = switching[DEFAULT_STRATEGY], switching[HARD_STRATEGY]
    for run in ("stability", "perturbed"):
        assert d[run]["levitated"] and not d[run]["oscillating"]
        assert h[run]["peak_abs_deviation_m"] >= 2 * d[run]["peak_abs_deviation_m"]
    assert not h["stability"]["levitated"] or h["stability"]["oscillating"] or h["stability"]["switches"] > 5


def test_no_chattering(switching):
    d = switching[DEFAULT_STRATEGY]
    assert d["nominal_switches"] == 0  # nominal plant with sensor noise and the 1 mm step
    assert d["stability"]["switches"] == 1 and d["perturbed"]["switches"] == 1
    assert switching[HARD_STRATEGY]["stability"]["switches"] > 5  # the paper's rule chatters


def test_backoff_rule_returns_to_k0_when_a_mass_fault_clears(design):
    from gimc_ros.sim.closedloop import Scenario, metrics

    sc = Scenario("clear", "", 6.0, None, [(0.5, "mass_kg", 0.25), (3.0, "mass_kg", 0.357)], 0.5)
    tr = simulate(design, "GIMC_detector", sc, load_threshold(), rule="backoff")
    m = metrics(tr, sc)
    assert m["levitated"] and m["switches"] == 2 and not tr.switch[-1]


def test_fault_table(design):
    res = fault_study(design, load_threshold())
    for f in ("delay 1.5 ms", "Table II (0.197 kg + 1 ms)", "coil gain 0.7", "force +1 N", "delay 3 ms"):
        g = res[f]["GIMC_detector"]
        assert g["detected"] and g["survives"], f
        assert res[f]["K"]["survives"], f
    assert not res["delay 1.5 ms"]["K0"]["survives"] and not res["delay 3 ms"]["K0"]["survives"]
    # a scale error |r| cannot see at rest: the |r|-only detector (before issue 12) misses it
    assert not res["sensor gain 0.9"]["GIMC_legacy"]["detected"]
    # issue 12: the combined default sees the jump of the measurement at the fault instant
    # (measured: switch at 0.500 s, peak deviation 1.16 mm, the K response, against 0.67 mm)
    assert res["sensor gain 0.9"]["GIMC_detector"]["detected"]
    assert res["sensor gain 0.9"]["GIMC_detector"]["survives"]


def test_sweep_subset(design):
    # (0.15 kg, 3 ms) is a cell the switch-on transient used to lose (states not re-initialised)
    res = sweep_study(design, load_threshold(), delays_s=(0.0, 1.5e-3, 3e-3), masses_kg=(0.15, 0.357))
    s = {c: np.array(v) for c, v in res["survives"].items()}
    assert s["K"].all() and s["GIMC_detector"].all()
    assert not s["K0"][:, 1:].any() and s["K0"][:, 0].all()


def test_calibration_study_and_recording(design, tmp_path):
    res = calibration_study(design, load_threshold(), seeds=range(1, 4))
    far = np.array(res["false_alarm_rate"])
    assert far[0] == 1.0 and far[-1] == 0.0 and np.all(np.diff(far) <= 0)
    assert res["offline"]["J_th"] == pytest.approx(load_threshold(), rel=0.2)
    tr = simulate(design, "GIMC_detector", SCENARIOS["nominal_step"], 1.0)
    path = tmp_path / "trace.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "r", "fault"])
        for t, r in zip(tr.t_s, tr.r):
            w.writerow([t, r, 0])
        w.writerow([9.9, 1.0, 1])  # a faulty sample: excluded
    rec = threshold_from_recording(path)
    assert rec["J_th"] == pytest.approx(1.5 * np.max(np.abs(tr.r)))
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,gap\n0,1\n")
    with pytest.raises(ValueError, match="'r' or 'abs_r'"):
        threshold_from_recording(bad)


def test_study_cli_writes_tables_and_plots(tmp_path):
    assert main(["study", "bode", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "bode.png").stat().st_size > 10_000
    assert main(["study", "nonsense", "--out", str(tmp_path)]) == 2
