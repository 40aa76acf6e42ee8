"""true_state on the real-time native path, where plantio.c publishes it after the command (issue
10): the real plant and controller over real DDS, gap and true_state read side by side."""
from __future__ import annotations

import threading
import time

import pytest

EVERY = 4


@pytest.mark.parametrize("hot_path", ["native", "python"])
def test_true_state_is_the_state_of_the_published_samples(nodes, probe, hot_path):
    """Every true_state message is the state at one published sample: its stamp is a gap stamp
    of a sample index divisible by ``true_state_every``, its position the true gap that sample
    measured (the measurement is the true gap + 2 um noise, float32 on the wire), the velocity
    and the applied current plausible for a levitated ball; the name is ``ball``; the plant's
    count of samples bounds how many arrived. Fails on a wrong or stale stamp, swapped or stale
    values, and on a publish every sample or never."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState, Range

    lock = threading.Lock()
    gaps, states = {}, {}
    qos = QoSProfile(depth=2000, reliability=ReliabilityPolicy.BEST_EFFORT)

    def on_gap(m):
        with lock:
            gaps[m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec] = m.range

    def on_state(m):
        with lock:
            states[m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec] = (
                list(m.name), m.header.frame_id, m.position[0], m.velocity[0], m.effort[0], len(m.position))

    probe.s.node.create_subscription(Range, "gap", on_gap, qos)
    probe.s.node.create_subscription(JointState, "true_state", on_state, qos)
    rt = ("-p", f"hot_path:={hot_path}")
    nodes.start("plant", "-p", "timing:=realtime", "-p", f"true_state_every:={EVERY}", *rt)
    nodes.start("controller", *rt)
    probe.wait_sim(3.0, timeout=60, procs=nodes)
    time.sleep(0.3)
    stamp0 = probe.stamp0
    assert stamp0 is not None
    with lock:
        g, st = dict(gaps), dict(states)
    matched = [ns for ns in st if ns in g]
    assert len(matched) > 300, f"only {len(matched)} of {len(st)} true_state stamps are gap stamps ({len(g)} gaps)"
    stray = [ns for ns in st if ns >= stamp0 + 20_000_000 and ns not in g and min(g) < ns < max(g)]
    assert len(stray) <= len(st) // 20, f"{len(stray)} true_state stamps are no sample's (first {stray[:3]})"
    # consecutive ones are EVERY samples apart (or a multiple: a message lost by this reader), but
    # across a stall skip, which moves the stamps on by whole periods
    steps = [round((b - a) / 1e6) for a, b in zip(sorted(st), sorted(st)[1:])]
    off_grid = [d for d in steps if d % EVERY]
    assert len(off_grid) <= 3, f"true_state steps not multiples of {EVERY} samples: {off_grid[:5]} (of {len(steps)})"
    for ns in matched:
        name, frame, x, v, i, n = st[ns]
        assert name == ["ball"] and frame == "" and n == 1, (name, frame, n)
        assert abs(x - g[ns]) < 20e-6, f"true gap {x} m against the measured {g[ns]} m at {ns}"
        assert abs(v) < 0.05 and 0.0 <= i <= 2.0, f"velocity {v} m/s, current {i} A at {ns}"
    assert len({st[ns][4] for ns in matched}) > 10, "the current never changes: a stale value"
    # the plant's count, from a diagnostics message sent after the snapshot, bounds what arrived
    t_snap = time.time()
    end = time.monotonic() + 10
    while True:
        with probe.lock:
            stamp, d = probe.diag["/plant_sim"][-1]
        if stamp > t_snap:
            break
        assert time.monotonic() < end, "no plant diagnostics after the snapshot"
        time.sleep(0.05)
    assert d["simulator"] == hot_path and d["hot_path"] == hot_path, d
    assert len(st) <= -(-d["published"] // EVERY), (len(st), d["published"])
    nodes.alive()
