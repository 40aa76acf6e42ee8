"""The baseline of ``gimc bench``: the same 1 kHz loop as a typical user writes it with plain rclpy.

SingleThreadedExecutor, ``create_timer``, the default QoS (reliable, depth 10), a numpy
state-space step per callback (``x = A @ x + B * e``), and the same plant simulator. It is
measured with the same probes as the project's nodes (see :mod:`gimc_ros.bench`): the plant's
tick lateness against the ideal schedule t0 + k Ts, the latency from a measurement's stamp to
its command's arrival at the plant, and the controller's step time.

    python -m gimc_ros.bench.baseline plant --duration 60 --rate 1000 --out plant.json
    python -m gimc_ros.bench.baseline controller --out controller.json
"""
from __future__ import annotations

import argparse
import json
import signal
import time

import numpy as np


# long: the baseline is deliberately one plain rclpy script, as its users would write it
def _plant(args) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState, Range

    from ..sim.simulator import MaglevSimulator, SimConfig

    rclpy.init()
    node = Node("plant_sim")
    sim = MaglevSimulator(SimConfig(seed=0))
    n = int(args.duration * args.rate)
    period_ns = int(round(1e9 / args.rate))
    late = np.zeros(n)
    lat = np.full(n, np.nan)
    state = {"k": 0, "t0": None, "sample_mono": 0}
    k_of_stamp = {}
    pub = node.create_publisher(Range, "gap", 10)
    done = {"flag": False}

    def on_cmd(msg):
        arrival = time.time_ns()
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        k = k_of_stamp.pop(stamp, None)
        if k is not None:
            lat[k] = arrival - stamp
        sim.command(msg.effort[0], (time.monotonic_ns() - state["sample_mono"]) * 1e-9)

    node.create_subscription(JointState, "coil_current", on_cmd, 10)

    def tick():
        now = time.monotonic_ns()
        if state["t0"] is None:
            state["t0"] = now
        k = state["k"]
        if k >= n:
            done["flag"] = True
            return
        late[k] = now - (state["t0"] + k * period_ns)
        if k:
            sim.advance()
        state["sample_mono"] = now
        msg = Range()
        msg.header.stamp = node.get_clock().now().to_msg()  # stamped when published, as usual
        k_of_stamp[msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec] = k
        msg.range = sim.measure()
        pub.publish(msg)
        state["k"] = k + 1

    # wait for the controller before starting the clock, like the project's plant
    deadline = time.monotonic() + 20
    while node.count_subscribers("gap") == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    node.create_timer(1.0 / args.rate, tick)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    t_end = time.monotonic() + args.duration * 3 + 10
    while not done["flag"] and time.monotonic() < t_end:
        ex.spin_once(timeout_sec=0.1)
    t_stop = time.monotonic() + 0.2
    while time.monotonic() < t_stop:  # collect the last commands
        ex.spin_once(timeout_sec=0.01)
    _dump(args.out, {"published": state["k"], "expected": n, "tick_lateness_ns": late[: state["k"]].tolist(),
                     "latency_ns": lat[: state["k"]].tolist(), "gap_m": sim.gap_m, "contact": sim.contact})
    node.destroy_node()
    rclpy.shutdown()
    return 0


def _controller(args) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState, Range

    from ..control.design import GimcDesign

    rclpy.init()
    node = Node("controller")
    design = GimcDesign.build()
    k0, p = design.k0, design.params
    A, B, C, D = k0.A, k0.B, k0.C, k0.D
    x = np.zeros((k0.order, 1))
    steps = []
    pub = node.create_publisher(JointState, "coil_current", 10)

    def on_gap(msg):
        nonlocal x
        t0 = time.perf_counter_ns()
        e = np.array([[0.0 - (msg.range - p.gap_op_m)]])
        u = C @ x + D @ e
        x = A @ x + B @ e
        cur = float(np.clip(p.current_op_A + u[0, 0], p.current_min_A, p.current_max_A))
        steps.append(time.perf_counter_ns() - t0)
        out = JointState()
        out.header.stamp = msg.header.stamp
        out.name = ["coil"]
        out.effort = [cur]
        pub.publish(out)

    node.create_subscription(Range, "gap", on_gap, 10)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    stop = {"flag": False}
    signal.signal(signal.SIGINT, lambda *a: stop.update(flag=True))
    signal.signal(signal.SIGTERM, lambda *a: stop.update(flag=True))
    while not stop["flag"]:
        ex.spin_once(timeout_sec=0.05)
    _dump(args.out, {"step_ns": steps, "answered": len(steps)})
    node.destroy_node()
    rclpy.shutdown()
    return 0


def _dump(path, d):
    with open(path, "w") as fh:
        json.dump(d, fh)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gimc_ros.bench.baseline")
    ap.add_argument("role", choices=("plant", "controller"))
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    return _plant(args) if args.role == "plant" else _controller(args)


if __name__ == "__main__":
    raise SystemExit(main())
