"""How the plant starts with a scenario file (the real node over real DDS): the controller places
its reference events from sample 0's stamp on the plant's latched ``plant_clock``, so the plant
waits for as many ``plant_clock`` readers as gap readers (an observer's reader alone once let the
start reach a controller matched later, 6 samples after its reference step was due: a lockstep
demo run that differed)."""
from __future__ import annotations

import re
import time

import pytest
from controller_side import Ops, controller_side
from liveloop import X, wait_for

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


def test_lockstep_sample0_waits_for_every_plant_clock_reader_to_acknowledge(nodes, probe, tmp_path):
    """A plant_clock reader matched on the plant's side but not acknowledging (its process
    stopped, as a controller starved of CPU is): the lockstep plant holds sample 0 for
    ``CLOCK_ACK_S``, then WARNs and goes on; the probe, which did acknowledge, gets the gap
    after that. Without the wait a loaded controller once got the clock 250 ms late (after
    sample 318) and missed its reference step: a lockstep run that differed."""
    import os
    import signal
    import subprocess
    import sys

    from conftest import node_env
    from sensor_msgs.msg import JointState, Range

    from gimc_ros.ros.qos import SENSOR_QOS
    from plant_sim_node.startup import CLOCK_ACK_S

    case = tmp_path / "startup.yaml"
    case.write_text(CASE)
    reader = subprocess.Popen(
        [sys.executable, "-c", "import rclpy; from std_msgs.msg import String; "
         "from gimc_ros.ros.qos import STATE_QOS; rclpy.init(); n = rclpy.create_node('clock_reader'); "
         "n.create_subscription(String, 'plant_clock', lambda m: None, STATE_QOS); rclpy.spin(n)"],
        env=node_env(nodes.domain), start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        node = probe.s.node
        gaps = []
        node.create_subscription(Range, "gap", lambda b: gaps.append(time.monotonic()), SENSOR_QOS, raw=True)
        nodes.start("plant", "-p", "timing:=lockstep", "-p", "wait_for_subscribers:=2", "-p", f"scenario_file:={case}")
        end = time.monotonic() + 60
        while "coil_current publishers 0/1, plant_clock subscribers 2/2" not in nodes.log("plant"):
            nodes.alive()
            assert reader.poll() is None, f"the clock reader exited with {reader.returncode}"
            assert time.monotonic() < end, "the plant never matched both clock readers:\n" + nodes.log("plant")[-2000:]
            time.sleep(0.1)
        os.kill(reader.pid, signal.SIGSTOP)  # matched, and from now on acknowledges nothing
        node.create_publisher(JointState, "coil_current", SENSOR_QOS)  # the last thing the plant waits for
        end = time.monotonic() + 60
        while probe.stamp0 is None:
            nodes.alive()
            assert time.monotonic() < end, "no plant_clock:\n" + nodes.log("plant")[-2000:]
            time.sleep(0.01)
        t_clock = time.monotonic()
        warn = "plant_clock not acknowledged by all its readers"
        while not gaps or warn not in nodes.log("plant"):
            nodes.alive()
            assert time.monotonic() < t_clock + CLOCK_ACK_S + 60, (len(gaps), nodes.log("plant")[-2000:])
            time.sleep(0.05)
        # the probe had the clock at once; sample 0 came only after the wait for the stopped reader
        assert gaps[0] - t_clock > 0.5 * CLOCK_ACK_S, (gaps[0] - t_clock, CLOCK_ACK_S)
    finally:
        os.kill(reader.pid, signal.SIGKILL)
        reader.wait(10)


def _last_report(probe) -> dict:
    """The controller's latest /diagnostics values ({} before the first)."""
    with probe.lock:
        lst = probe.diag.get("/controller")
        return lst[-1][1] if lst else {}


def _send_until_answered(pub, m, k, answered) -> None:
    """Sample k (stamped 1000 s + k ms), sent again every 50 ms until answered, as a lockstep
    plant's sample 0 (a repeated stamp is answered, not stepped twice)."""
    m.header.stamp.sec, m.header.stamp.nanosec = 1000 + k // 1000, k % 1000 * 1_000_000
    end = time.monotonic() + 20
    while k not in answered:
        pub.publish(m)
        t_sent = time.monotonic()
        while k not in answered and time.monotonic() - t_sent < 0.05:
            time.sleep(0.0002)
        assert time.monotonic() < end, f"sample {k} not answered in 20 s"


@pytest.mark.parametrize("hot_path", ["native", "python"])
def test_old_stamps_before_the_plant_clock_hold_evidence_only_once_the_detector_is_armed(nodes, probe, hot_path):
    """The controller may step a lockstep run's first samples before its executor has applied
    the plant_clock; after a held sample 0 their stamps are seconds behind the wall clock. A hold
    then (hold_max_s long) once kept a lockstep run from switching. Here this test is the plant:
    gaps stamped 1000 s after the epoch, each sent until answered, no plant_clock at first. While
    the timing is unknown, late_samples counts only from the armed sample on (arm_after_s, 0.5 s:
    500), and a pause is a stale peer; once a lockstep plant_clock is applied, neither. Fails on
    a controller that counts old stamps as late before it knows the timing (then late_samples =
    received from the first sample) or after it knows the plant is lockstep, and on a watchdog
    off before the clock (C's unknown timing is -1, not 0) or on in lockstep."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState, Range
    from std_msgs.msg import String

    from gimc_ros.ros.plant_clock import PlantClock
    from gimc_ros.ros.qos import SENSOR_QOS, STATE_QOS

    # a test process that stalls under load must not make a lost peer (that re-arms the detector)
    nodes.start("controller", "-p", f"hot_path:={hot_path}", "-p", "diagnostics_period_s:=0.1",
                "-p", "stale_after_s:=0.1", "-p", "lost_peer_timeout_s:=1.0")
    node, answered = probe.s.node, set()
    node.create_subscription(JointState, "coil_current", lambda m: answered.add(
        (m.header.stamp.sec - 1000) * 1000 + m.header.stamp.nanosec // 1_000_000) if m.header.stamp.sec >= 1000 else None,
        QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT))
    pub = node.create_publisher(Range, "gap", SENSOR_QOS)
    clock_pub = node.create_publisher(String, "plant_clock", STATE_QOS)
    wait_for(lambda: pub.get_subscription_count() > 1, 30, "the controller's gap subscription", nodes)
    wait_for(lambda: _last_report(probe).get("lifecycle") == "active", 30, "an active controller", nodes)
    m = Range()
    m.range = X
    k, clock_at = 0, None
    while clock_at is None or k < clock_at + 400:
        if clock_at is None and _last_report(probe).get("received", 0) > 550:  # a report from both sides first
            time.sleep(0.4)  # stale (0.1 s), not lost (1 s)
            clock_at = k
            clock_pub.publish(String(data=PlantClock("lockstep", 1000 * 10**9, 0).encode()))
        _send_until_answered(pub, m, k, answered)
        k += 1
    n = k

    def active_reports():
        with probe.lock:
            return [v for _, v in probe.diag["/controller"] if v.get("lifecycle") == "active"]

    # then 0.2 s or more without measurements: stale, were it not lockstep
    wait_for(lambda: sum(v["received"] >= n for v in active_reports()) >= 2, 10, "two reports of the last sample", nodes)
    reports = active_reports()
    assert all(v["lost_peer_events"] == 0 for v in reports), "a lost peer re-armed the detector: no count to check"
    unknown = [(v["received"], v["late_samples"]) for v in reports if v["plant_timing"] == "unknown"]
    known = [(v["received"], v["late_samples"], v["stale_events"]) for v in reports if v["plant_timing"] == "lockstep"]
    assert any(r < 500 for r, _ in unknown) and any(r > 550 for r, _ in unknown), unknown  # both sides seen
    # a report reads received before late_samples: samples stepped in between count in late only
    # (a few at most; the old rule is off by hundreds)
    assert all(0 <= late - max(0, r - 500) <= 20 for r, late in unknown), unknown
    # the first report of it may come before the loop has applied it (the native loop: at its next sample)
    assert len(known) >= 2 and known[-1][0] == n and len({c[1:] for c in known[1:]}) == 1, known
    assert 0 < known[-1][1] < n - 500, known  # late samples were counted, and then no more
    assert known[-1][2] >= 1, known  # the pause before the clock was stale; what came after it not
    assert reports[-1]["evidence_holds"] >= 1, reports[-1]


def test_a_clock_waiting_at_activation_is_applied_before_the_loop_commands(probe, rclpy_default_context, tmp_path):
    """Autostart activates the controller before its executor spins (main: configure, activate,
    then spin); a lockstep plant acknowledged its plant_clock before sample 0, so the clock can be
    in the controller's reader with no callback run yet. The controller here is a real node in
    this process, never spun: a latched lockstep clock acknowledged by its reader, then main's
    configure and activate; the timing and the reference schedule are in force at once. Fails
    without the take at activation (plant_lockstep None, no schedule): hog run 3 on 6d9610d, a
    lockstep run's first ~190 samples without the clock, its reference step that late."""
    from rclpy.duration import Duration
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from controller_node.node import ControllerNode
    from gimc_ros.ros.plant_clock import PlantClock
    from gimc_ros.ros.qos import STATE_QOS

    case = tmp_path / "step.yaml"
    case.write_text(CASE.replace("{t_s: 0.4, delay_s: 0.0015}", "{t_s: 0.001, reference_m: 0.001}"))
    S, clock_pub = 1000 * 10**9, probe.s.node.create_publisher(String, "plant_clock", STATE_QOS)
    clock_pub.publish(String(data=PlantClock("lockstep", S, 0).encode()))
    node = None
    try:
        node = ControllerNode(parameter_overrides=[Parameter("scenario_file", value=str(case))])
        wait_for(lambda: clock_pub.get_subscription_count() >= 2, 30, "the controller's plant_clock reader")
        assert clock_pub.wait_for_all_acked(Duration(seconds=10)), "plant_clock not acknowledged"
        node.trigger_configure()
        node.trigger_activate()
        assert node.plant_lockstep is True and node._clock_stamp0_ns == S, node.plant_lockstep
        assert node._ref_stamps == [(S + 1_000_000, 0.001)], node._ref_stamps
    finally:
        if node is not None:
            node.stop()
            node.destroy_node()


def test_a_late_controller_gets_the_plant_clock_after_the_events_history_forgot_the_start(nodes, probe):
    """The ``events`` history (depth 50) loses the start to 60 parameter events; a reader that
    joins then still gets sample 0's stamp from ``plant_clock`` (latched, depth 1), and so does a
    controller started then (its /diagnostics know the plant's timing: 'unknown' without it). A
    lockstep plant never skips, so its one plant_clock message is the latched one."""
    import json

    from liveloop import last_diag
    from std_msgs.msg import String

    from gimc_ros.ros import plant_clock
    from gimc_ros.ros.qos import EVENTS_QOS, STATE_QOS

    nodes.start("plant", "-p", "timing:=lockstep", "-p", "wait_for_controller:=false")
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
    assert clock[0].stamp0_ns == probe.stamp0 and clock[0].timing == "lockstep", clock
    nodes.start("controller")
    end = time.monotonic() + 60
    while True:
        _, v = last_diag(probe, "/controller", "plant_timing", timeout=60)
        if v["plant_timing"] == "lockstep":
            break
        assert time.monotonic() < end, f"the late controller's plant_timing {v['plant_timing']!r}"
        time.sleep(0.1)
    assert "ignored: plant_clock" not in nodes.log("controller")
    assert len(probe.clocks) == len(clock) == 1, (probe.clocks, clock)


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


def test_a_reference_schedule_too_long_for_the_native_loop_is_refused_by_count(nodes, tmp_path):
    """More reference_m events than the native loop's op queue takes in one group: the controller
    refuses the file at start, naming the count, the limit and the way out (it used to fail in
    the plant_clock callback instead); with hot_path:=python it takes them."""
    from gimc_ros.ros.native import MAX_REFERENCE_EVENTS

    n = MAX_REFERENCE_EVENTS + 1
    case = tmp_path / "many.yaml"
    case.write_text("version: 1\nname: many\nduration_s: 1.0\nevents:\n"
                    + "".join(f"  - {{t_s: {0.001 * (i + 1):.3f}, reference_m: {1e-6 * (i % 2)}}}\n" for i in range(n)))
    p = nodes.start("controller", "-p", f"scenario_file:={case}")
    assert p.wait(60) != 0
    log = nodes.log("controller")
    assert f"{n} reference_m events; hot_path native takes at most {MAX_REFERENCE_EVENTS} (hot_path:=python" in log, log[-2000:]
    nodes.forget(p)
    nodes.start("controller", "-p", f"scenario_file:={case}", "-p", "hot_path:=python")
    end = time.monotonic() + 60
    while "activated: commanding the coil" not in nodes.log("controller"):  # after the refusal's place
        nodes.alive()
        assert time.monotonic() < end, nodes.log("controller")[-2000:]
        time.sleep(0.1)
    assert f"{n} reference events" in nodes.log("controller") and "takes at most" not in nodes.log("controller")


def test_the_reference_schedule_follows_the_plant_clock_through_skips_restarts_and_late_joins():
    """Sample 0's stamp A, then skips of 2 and 3 ms, then a new run at B; and a controller that
    joins at A with 7 ms already skipped. The Python schedule's shift is the clock's total; the
    native loop gets the same, and with a new schedule in the same group of ops (C's ref_begin
    zeroes its shift, so a shift in a later group would leave the schedule live unshifted)."""
    from gimc_ros.ros.plant_clock import PlantClock

    A, B, ms = 10**18, 2 * 10**18, 1_000_000
    msg = lambda c: type("M", (), {"data": c.encode()})()  # noqa: E731
    ops = Ops()
    side = controller_side([(0.010, 0.001), (0.020, 0.0)], ops)
    side._on_plant_clock(msg(PlantClock("realtime", A, 0)))
    assert side.plant_lockstep is False and side._stamp_shift_ns == 0
    assert side._ref_stamps == [(A + 10 * ms, 0.001), (A + 20 * ms, 0.0)] and side._ref_next == A + 10 * ms
    assert ops.groups == [[("lockstep", 0.0, 0), ("ref_begin", 0, 0), ("ref_add", 0.001, A + 10 * ms),
                           ("ref_add", 0.0, A + 20 * ms), ("ref_end", 0, 0), ("shift", 0, 0)]]
    side._on_plant_clock(msg(PlantClock("realtime", A, 2 * ms)))
    side._on_plant_clock(msg(PlantClock("realtime", A, 5 * ms)))
    side._on_plant_clock(msg(PlantClock("realtime", A, 5 * ms)))  # the same clock again: nothing
    assert side._stamp_shift_ns == 5 * ms and ops.groups[1:] == [[("shift", 0, 2 * ms)], [("shift", 0, 3 * ms)]]
    # sample 10 is stamped 5 ms later than A + 10 ms: the step lands on it, not before
    side._reference_due(A + 14 * ms - side._stamp_shift_ns)
    assert side.posted == []
    side._reference_due(A + 15 * ms - side._stamp_shift_ns)
    assert side.posted == [(0.001, A + 10 * ms)] and side._ref_next == A + 20 * ms
    side._on_plant_clock(msg(PlantClock("lockstep", B, 0)))  # a new plant run
    assert side.plant_lockstep is True and side._stamp_shift_ns == 0 and side._ref_next == B + 10 * ms
    assert ops.groups[-1][0] == ("lockstep", 1.0, 0) and ops.groups[-1][-1] == ("shift", 0, 0)
    late = controller_side([(0.010, 0.001)], Ops())
    late._on_plant_clock(msg(PlantClock("realtime", A, 7 * ms)))
    assert late._stamp_shift_ns == 7 * ms and late.native.groups[0][-1] == ("shift", 0, 7 * ms)
    bare = controller_side([], Ops())  # no scenario: the shift kept, no schedule sent
    bare._on_plant_clock(msg(PlantClock("realtime", A, 7 * ms)))
    assert bare._stamp_shift_ns == 7 * ms and bare.native.groups == [[("lockstep", 0.0, 0)]]
    bare._on_plant_clock(type("M", (), {"data": '{"timing": "fast"}'})())
    assert bare._stamp_shift_ns == 7 * ms and "ignored: plant_clock" in bare.warnings[0]
