"""Determinism of the lockstep service and its offline twin (issue 14, item 3).

``gimc demo --timing lockstep`` on a scenario file, run twice: the nodes' own traces and the demo's
trace.csv are byte-identical; and the live loop equals, sample by sample, the offline simulator
run here on a Scenario built by hand from the same numbers (not from the file, not by the demo's
own comparison), through a 1 mm step and a 1.5 ms delay that makes the detector switch.

What it catches: a change applied at a wall-clock instant instead of a plant sample (rows and
values differ between runs), unseeded noise, a sample the controller did not answer (lockstep
timeout), a controller whose defaults differ from the offline GIMC (commands differ), the
controller's reference applied one sample off (gap differs from sample 101 on), a controller that
counts a lockstep stamp as late (evidence held: the switch sample differs).
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import node_env

from gimc_ros.control.design import GimcDesign, load_threshold
from gimc_ros.sim.closedloop import Scenario, simulate

CASE = """\
version: 1
name: twin
description: "1 mm step at 0.1 s, 1.5 ms delay at 0.4 s"
duration_s: 1.0
window_start_s: 0.0
events:
  - {t_s: 0.4, delay_s: 0.0015}
  - {t_s: 0.1, reference_m: 0.001}
latency_s: 0.0003
seeds: [7]
controllers: [GIMC_detector]
"""
N = 1000  # 1.0 s of samples


def _demo(tmp_path, ros_domain, name, text=CASE):
    """``gimc demo --timing lockstep`` on the scenario ``text``; its output folder and stdout."""
    case = tmp_path / f"{name}.yaml"
    case.write_text(text)
    out = tmp_path / name
    r = subprocess.run([sys.executable, "-m", "gimc_ros.cli", "demo", "--timing", "lockstep", "--rt-priority", "0",
                        "--scenario-file", str(case), "--out", str(out), "--domain", str(ros_domain)],
                       env=node_env(ros_domain), capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out, r.stdout


@pytest.fixture(scope="module")
def runs(tmp_path_factory, module_ros_domain):
    tmp = tmp_path_factory.mktemp("twin")
    return [_demo(tmp, module_ros_domain, f"run{i}") for i in (1, 2)]


def _rows(path):
    return path.read_text().splitlines()


def _without(rows, j):
    return [r.split(",")[:j] + r.split(",")[j + 1:] for r in rows]


def _story(out) -> str:
    """A run's evidence for a failure's message (pytest keeps only the last three tmp dirs): the
    demo's offline comparison, the controller's last diagnostics, both nodes' logs."""
    m = json.loads((out / "metrics.json").read_text())
    c = m.get("diagnostics", {}).get("/controller", {})
    keys = ("received", "evidence_holds", "late_samples", "held_samples", "stale_events", "own_stalls", "missed_samples",
            "switches", "plant_timing")
    return (f"\n--- {out.name}: offline {m.get('offline')}; controller {({k: c.get(k) for k in keys})}"
            + "".join(f"\n--- {out.name}/{f} ---\n" + (out / f).read_text()[-1500:] for f in ("controller.log", "plant_sim.log")))


def test_two_lockstep_runs_are_byte_identical(runs):
    (a, out_a), (b, _) = runs
    assert (a / "trace.csv").read_bytes() == (b / "trace.csv").read_bytes(), _story(a) + _story(b)
    for f in ("plant_trace.csv", "controller_trace.csv"):  # the same but for the wall-clock stamps
        ra, rb = _rows(a / f), _rows(b / f)
        assert len(ra) == len(rb) == N + 1, f
        j = ra[0].split(",").index("stamp_ns")
        assert _without(ra, j) == _without(rb, j), f
    rows = _rows(a / "trace.csv")
    assert len(rows) == N + 1, len(rows)  # header + one row per plant sample: none lost, none twice
    assert "SWITCH -> active controller K" in out_a


def test_lockstep_service_equals_the_offline_simulator_sample_by_sample(runs):
    out, _ = runs[0]
    cols = _rows(out / "trace.csv")[0].split(",")
    data = np.array([[float(x) if x else np.nan for x in r.split(",")] for r in _rows(out / "trace.csv")[1:]])
    col = {c: data[:, i] for i, c in enumerate(cols)}
    assert np.array_equal(col["k"], np.arange(N))
    sc = Scenario("twin", "", 1.0, 0.1, [(0.4, "delay_s", 1.5e-3)], 0.0, ("GIMC_detector",))
    tr = simulate(GimcDesign.build(), "GIMC_detector", sc, load_threshold(), latency_s=0.0003, seed=7,
                  wire_float32=True)  # the gap topic's Range.range is a float32
    # the same arithmetic in the same order: equal to the last bit (repr round-trips floats)
    assert np.array_equal(col["gap_m"], tr.gap_m), f"first difference at sample {np.argmax(col['gap_m'] != tr.gap_m)}" + _story(out)
    assert np.array_equal(col["command_A"], tr.command_A)
    assert np.array_equal(col["r"], tr.r)
    on_live = np.flatnonzero(np.diff(col["switch_on"]) == 1) + 1
    on_off = np.flatnonzero(np.diff(tr.switch.astype(int)) == 1) + 1
    assert len(on_off) and on_off[0] > 400  # the case does switch, after the fault
    assert list(on_live) == list(on_off)
    m = json.loads((out / "metrics.json").read_text())
    assert m["levitated"] is True and m["answered_samples"] == N and m["node_exit_codes"] == [0, 0]
    assert (out / "demo.png").stat().st_size > 10_000
    assert m["offline"]["live_switch_samples"][:1] == [int(on_off[0])]


BACK = """\
version: 1
name: switch_back
description: "1.5 ms delay from 0.3 s to 1.5 s: K, then back to K0"
duration_s: 9.0
events:
  - {t_s: 0.3, delay_s: 0.0015}
  - {t_s: 1.5, delay_s: 0.0}
latency_s: 0.0002
seeds: [5]
controllers: [GIMC_detector]
"""


def test_live_switch_back_to_k0_once_the_fault_is_gone(tmp_path, ros_domain):
    """Issue 12 item 3, live: the delay on -> K; the delay off -> back to K0 by the evidence rule's
    probe (HOLD_S after the switch-on: no evidence under K), with no transient worse than the
    switch-on one and no further switching (no chattering)."""
    from gimc_ros.control.detector import HOLD_S

    out, _ = _demo(tmp_path, ros_domain, "back", BACK)
    rows = _rows(out / "trace.csv")
    cols = rows[0].split(",")
    data = np.array([[float(x) if x else np.nan for x in row.split(",")] for row in rows[1:]])
    sw, gap = data[:, cols.index("switch_on")], data[:, cols.index("gap_m")]
    edges = np.flatnonzero(np.diff(sw) != 0) + 1
    assert len(edges) == 2, f"switch edges at samples {edges.tolist()}"  # on, then off: no chattering
    on, off = int(edges[0]), int(edges[1])
    assert sw[on] == 1 and sw[off] == 0
    assert 300 < on < 600  # the fault is seen within 0.3 s
    assert off > 1500 and off <= on + int((HOLD_S + 1.0) * 1000)  # back after the fault left, on time
    X = 5e-3
    dev_on = np.max(np.abs(gap[on:on + 500] - X))
    dev_back = np.max(np.abs(gap[off:off + 500] - X))
    assert dev_back <= dev_on, (dev_back, dev_on)  # switching back costs no more than switching on
    assert np.max(np.abs(gap[off + 500:] - X)) < 50e-6  # and K0 holds the ball to the end
