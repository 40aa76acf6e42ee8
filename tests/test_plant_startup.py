"""How the plant starts with a scenario file (the real node over real DDS): the controller places
its reference events from sample 0's stamp on the plant's latched ``plant_clock``, so the plant
waits for as many ``plant_clock`` readers as gap readers (an observer's reader alone once let the
start reach a controller matched later, 6 samples after its reference step was due: a lockstep
demo run that differed)."""
from __future__ import annotations

import re
import time

import pytest

CASE = """\
version: 1
name: startup
description: "a delay step"
duration_s: 1.0
window_start_s: 0.0
events:
  - {t_s: 0.4, delay_s: 0.0015}
latency_s: 0.0003
seeds: [7]
controllers: [GIMC_detector]
"""


def test_scenario_start_waits_for_as_many_clock_readers_as_gap_readers(nodes, probe, tmp_path):
    """Two gap readers, a coil_current writer, one plant_clock reader (the probe's): no start,
    and the plant says what it waits for; a second plant_clock reader: the start comes."""
    from sensor_msgs.msg import JointState, Range
    from std_msgs.msg import String

    from gimc_ros.ros.qos import SENSOR_QOS, STATE_QOS

    case = tmp_path / "startup.yaml"
    case.write_text(CASE)
    node = probe.s.node
    node.create_subscription(Range, "gap", lambda b: None, SENSOR_QOS, raw=True)  # with the probe's: 2
    node.create_publisher(JointState, "coil_current", SENSOR_QOS)
    nodes.start("plant", "-p", "timing:=lockstep", "-p", "wait_for_subscribers:=2", "-p", f"scenario_file:={case}")
    end = time.monotonic() + 30
    while "plant_clock subscribers 1/2" not in nodes.log("plant"):
        nodes.alive()
        assert time.monotonic() < end, "the plant never said what it waits for:\n" + nodes.log("plant")[-2000:]
        time.sleep(0.1)
    assert probe.stamp0 is None, "the plant started with one plant_clock reader of two"
    assert "gap subscribers 2/2" in nodes.log("plant") and "coil_current publishers 1/1" in nodes.log("plant")
    node.create_subscription(String, "plant_clock", lambda m: None, STATE_QOS)
    end = time.monotonic() + 30
    while probe.stamp0 is None:
        nodes.alive()
        assert time.monotonic() < end, "no start with two plant_clock readers:\n" + nodes.log("plant")[-2000:]
        time.sleep(0.05)


def test_a_late_controller_gets_the_plant_clock_after_the_events_history_forgot_the_start(nodes, probe):
    """The ``events`` history (depth 50) loses the start to 60 parameter events; a reader that
    joins then still gets sample 0's stamp from ``plant_clock`` (latched, depth 1), and so does a
    controller started then (its /diagnostics know the plant's timing: 'unknown' without it)."""
    import json

    from std_msgs.msg import String
    from test_nodes_e2e import last_diag

    from gimc_ros.ros import plant_clock
    from gimc_ros.ros.qos import EVENTS_QOS, STATE_QOS

    nodes.start("plant", "-p", "wait_for_controller:=false")
    end = time.monotonic() + 30
    while probe.stamp0 is None:
        nodes.alive()
        assert time.monotonic() < end, "no plant_clock:\n" + nodes.log("plant")[-2000:]
        time.sleep(0.05)
    for i in range(60):
        ok, why = probe.s.set_param("/plant_sim", "noise_std_m", 1e-6 * (1 + i % 2))
        assert ok, why
    n_param = lambda: sum(e.get("kind") == "param" for e in list(probe.events))  # noqa: E731
    end = time.monotonic() + 20
    while n_param() < 60:
        assert time.monotonic() < end, f"{n_param()} param events of 60"
        time.sleep(0.05)
    hist, clock = [], []
    node = probe.s.node
    node.create_subscription(String, "events", lambda m: hist.append(json.loads(m.data)), EVENTS_QOS)
    node.create_subscription(String, "plant_clock", lambda m: clock.append(plant_clock.parse(m.data)), STATE_QOS)
    end = time.monotonic() + 20
    while len(hist) < 50 or not clock:
        assert time.monotonic() < end, f"late readers: {len(hist)} events, {len(clock)} plant_clock"
        time.sleep(0.05)
    assert "start" in [e.get("kind") for e in probe.events], "the probe, there from the start, saw it"
    assert "start" not in [e.get("kind") for e in hist], "the history kept the start: the test shows nothing"
    assert clock[0].stamp0_ns == probe.stamp0 and clock[0].timing == "realtime", clock
    nodes.start("controller")
    end = time.monotonic() + 60
    while True:
        _, v = last_diag(probe, "/controller", "plant_timing", timeout=60)
        if v["plant_timing"] == "realtime":
            break
        assert time.monotonic() < end, f"the late controller's plant_timing {v['plant_timing']!r}"
        time.sleep(0.1)
    assert "ignored: plant_clock" not in nodes.log("controller")


@pytest.mark.parametrize("data, names", [
    ("not json", "want JSON"),
    ('{"timing": "realtime", "stamp0_ns": 5}', "skipped_ns"),
    ('{"timing": "fast", "stamp0_ns": 5, "skipped_ns": 0}', "'fast': allowed realtime, lockstep"),
    ('{"timing": "lockstep", "stamp0_ns": -1, "skipped_ns": 0}', "stamp0_ns -1"),
    ('{"timing": "lockstep", "stamp0_ns": 5, "skipped_ns": 1.5}', "skipped_ns 1.5"),
    ('{"timing": "lockstep", "stamp0_ns": true, "skipped_ns": 0}', "stamp0_ns True"),
])
def test_a_bad_plant_clock_is_refused_by_name(data, names):
    from gimc_ros.ros.plant_clock import PlantClock, parse

    with pytest.raises(ValueError, match=re.escape(names)):
        parse(data)
    c = PlantClock("lockstep", 5, 2_000_000)
    assert parse(c.encode()) == c and c.lockstep and not c._replace(timing="realtime").lockstep
