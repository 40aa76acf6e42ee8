"""How the plant starts with a scenario file (the real node over real DDS): the controller places
its reference events from the plant's start event, so the plant waits for as many ``events``
readers as gap readers (an observer's reader alone once let the start event reach a controller
matched later, 6 samples after its reference step was due: a lockstep demo run that differed)."""
from __future__ import annotations

import time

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


def test_scenario_start_waits_for_as_many_events_readers_as_gap_readers(nodes, probe, tmp_path):
    """Two gap readers, a coil_current writer, one events reader (the probe's): no start event,
    and the plant says what it waits for; a second events reader: the start event comes."""
    from sensor_msgs.msg import JointState, Range
    from std_msgs.msg import String

    from gimc_ros.ros.qos import EVENTS_QOS, SENSOR_QOS

    case = tmp_path / "startup.yaml"
    case.write_text(CASE)
    node = probe.s.node
    node.create_subscription(Range, "gap", lambda b: None, SENSOR_QOS, raw=True)  # with the probe's: 2
    node.create_publisher(JointState, "coil_current", SENSOR_QOS)
    nodes.start("plant", "-p", "timing:=lockstep", "-p", "wait_for_subscribers:=2", "-p", f"scenario_file:={case}")
    end = time.monotonic() + 30
    while "events subscribers 1/2" not in nodes.log("plant"):
        nodes.alive()
        assert time.monotonic() < end, "the plant never said what it waits for:\n" + nodes.log("plant")[-2000:]
        time.sleep(0.1)
    assert probe.stamp0 is None, "the plant started with one events reader of two"
    assert "gap subscribers 2/2" in nodes.log("plant") and "coil_current publishers 1/1" in nodes.log("plant")
    node.create_subscription(String, "events", lambda m: None, EVENTS_QOS)
    end = time.monotonic() + 30
    while probe.stamp0 is None:
        nodes.alive()
        assert time.monotonic() < end, "no start event with two events readers:\n" + nodes.log("plant")[-2000:]
        time.sleep(0.05)
