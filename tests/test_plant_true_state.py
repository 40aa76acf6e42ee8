"""true_state on both real-time hot paths (native: published from plantio.c once the commands are
queued, issue 10): the real plant and controller over real DDS, true_state against the plant's
own per-sample trace (``--trace-out``)."""
from __future__ import annotations

import threading

import numpy as np
import pytest
from liveloop import last_diag, wait_for

from gimc_ros.sim import trace

EVERY = 4


@pytest.mark.parametrize("hot_path", ["native", "python"])
def test_true_state_is_the_state_of_its_sample(nodes, probe, tmp_path, hot_path):
    """Every true_state message is the state at one published sample k with k divisible by
    ``true_state_every``: its stamp is that sample's (the trace's row, whatever stall skips did to
    the stamps), its position and effort are exactly the trace's true gap and applied current at
    t_k, its velocity the true gap's rate (central differences of the trace); the name is
    ``ball``. Fails on a wrong, stale or off-by-one stamp or state, swapped or unwritten values,
    and on a publish every sample or never."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    lock = threading.Lock()
    states = {}

    def on_state(m):
        with lock:
            states[m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec] = (
                list(m.name), m.header.frame_id, len(m.position), m.position[0], m.velocity[0], m.effort[0])

    probe.s.node.create_subscription(JointState, "true_state", on_state,
                                     QoSProfile(depth=2000, reliability=ReliabilityPolicy.BEST_EFFORT))
    out = tmp_path / "plant_trace.csv"
    rt = ("-p", f"hot_path:={hot_path}")
    plant = nodes.start("plant", "-p", "timing:=realtime", "-p", f"true_state_every:={EVERY}", *rt,
                        node_args=("--trace-out", str(out)))
    nodes.start("controller", *rt)
    probe.wait_sim(3.0, timeout=60, procs=nodes)
    # waited for, not read at t_sim 3 s: beside the hog a reliable /diagnostics sample can reach
    # the lagging probe seconds late (a clean-clone run had none by then, three periods in)
    _, d = last_diag(probe, "/plant_sim", "hot_path", timeout=30, nodes=nodes)
    assert d["hot_path"] == hot_path and d["simulator"] == hot_path, d

    def received():
        with lock:
            return len(states)

    # waited for, not counted at t_sim 3 s: beside the hog the lagging probe matched true_state
    # ~2.4 s after the plant's sample 0 and had 69 (best effort: none before the match)
    wait_for(lambda: received() > 100, 30, lambda: f"over 100 true_state messages (have {received()})", nodes)
    nodes.alive()
    from conftest import stop_processes

    # the trace is written on the way out: up to ~60 s of samples, beside the hog (so not the 5 s)
    assert stop_processes([plant], timeout_s=30.0) == [0]
    with lock:
        st = dict(states)
    t = trace.read(out)
    row = {int(ns): i for i, ns in enumerate(t["stamp_ns"])}
    assert len(st) > 100, f"only {len(st)} true_state messages"
    assert len(st) <= int(np.sum(t["k"] % EVERY == 0)), (len(st), len(t["k"]))
    unknown = [ns for ns in st if ns not in row]
    assert not unknown, f"{len(unknown)} true_state stamps are no sample's (first {unknown[:3]})"
    off = [int(t["k"][row[ns]]) for ns in st if t["k"][row[ns]] % EVERY]
    assert not off, f"true_state at samples not divisible by {EVERY}: {off[:5]}"
    x, y, cur = t["gap_m"], t["y_m"], t["current_A"]
    rate = np.gradient(x, 1e-3)  # the true gap's rate at each sample (central differences)
    v_msg, v_ref = [], []
    for ns, (name, frame, n, pos, vel, eff) in st.items():
        i = row[ns]
        assert name == ["ball"] and frame == "" and n == 1, (name, frame, n)
        assert pos == x[i] and eff == cur[i], f"sample {t['k'][i]}: true_state ({pos}, {eff}) != trace ({x[i]}, {cur[i]})"
        assert abs(pos - y[i]) < 20e-6, f"true gap {pos} m far from the measured {y[i]} m"
        if 0 < i < len(x) - 1:
            v_msg.append(vel)
            v_ref.append(rate[i])
    v_msg, v_ref = np.array(v_msg), np.array(v_ref)
    assert np.max(np.abs(v_ref)) > 1e-5, "the ball never moved: the velocity check would be empty"
    # noise-driven motion: central differences are rough (up to half the rate here), but the two
    # follow each other closely; an unwritten, stale or swapped velocity does not
    corr = float(np.corrcoef(v_msg, v_ref)[0, 1])
    scale = float(np.mean(np.abs(v_msg)) / np.mean(np.abs(v_ref)))
    assert corr > 0.8 and 0.5 < scale < 2.0, f"velocity against the true gap's rate: correlation {corr:.3f}, scale {scale:.2f}"
