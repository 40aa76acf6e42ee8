"""Reliability with the real processes: bad gaps, an overload of both cores, signals at start-up
and shutdown. The lost peers are in test_lost_peer.py, the host stalls in test_host_stalls.py.

The node processes over real DDS (for the bad gaps only the controller: the test publishes
them), a node's executable stopped while it imports, and the stop event of a node in this
process; LOCALHOST discovery, one ROS_DOMAIN_ID per test (conftest)."""
from __future__ import annotations

import os
import signal
import time

import numpy as np
from liveloop import REALTIME, X, diags_since, last_diag, wait_for, wait_levitated


def test_bad_measurements_are_held_counted_and_reported(nodes, probe):
    """NaN, +/-inf and impossible gaps published on `gap` (by this test, no plant): the
    controller answers each with exactly its previous command, counts them and reports WARN."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from sensor_msgs.msg import Range

    from gimc_ros.ros.qos import DIAG_QOS, SENSOR_QOS

    nodes.start("controller")
    cmds = {}  # sample index (from the echoed stamp) -> command
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    # a deep best-effort reader: the test's Python executor, not the DDS, must not drop answers
    # when the machine is busy (the topic table's depth 1 lost some in a loaded run)
    probe.s.node.create_subscription(
        JointState, "coil_current", lambda m: cmds.__setitem__(m.header.stamp.nanosec // 1_000_000, m.effort[0])
        if m.header.stamp.sec == 1000 else None, QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT))
    levels = []
    probe.s.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: levels.extend(
        (int.from_bytes(st.level, "little") if isinstance(st.level, bytes) else st.level, st.message)
        for st in m.status if st.name.startswith("/controller")), DIAG_QOS)
    pub = probe.s.node.create_publisher(Range, "gap", SENSOR_QOS)
    # the probe's own raw gap reader is one subscriber; the controller is the second
    wait_for(lambda: pub.get_subscription_count() > 1, 30, "the controller's gap subscription")
    time.sleep(0.5)
    seq = [X] * 20 + [float("nan"), float("inf"), -float("inf"), -1.0, 1.0] + [X] * 20
    # then good ones for 1.5 s more, so that a periodic status falls while measurements flow
    # (without them the controller goes stale, and ERROR takes precedence over the WARN)
    seq += [X] * 700
    for k, gap in enumerate(seq):
        m = Range()
        m.header.stamp.sec, m.header.stamp.nanosec = 1000, k * 1_000_000
        m.range = gap
        pub.publish(m)
        time.sleep(0.002)
    wait_for(lambda: all(k in cmds for k in range(18, 26)), 10, f"the controller's answers (have {sorted(cmds)})")
    held = [cmds[k] for k in range(19, 25)]  # sample 19 (good), then the five bad ones
    assert len(set(held)) == 1, f"the previous command was not held: {held}"
    assert cmds[25] != held[0] or cmds[26] != held[0]  # good measurements move it again
    d = wait_for(lambda: (lambda v: v if v["bad_measurements"] >= 5 else None)(
        last_diag(probe, "/controller", "bad_measurements")[1]), 10, "bad_measurements on /diagnostics")
    assert d["bad_measurements"] == 5
    warn = DiagnosticStatus.WARN
    warn = int.from_bytes(warn, "little") if isinstance(warn, bytes) else warn
    wait_for(lambda: any(lv == warn and "bad measurements" in msg for lv, msg in levels), 10,
             f"a WARN about bad measurements on /diagnostics (got {levels[-3:]})")
    assert all(np.isfinite(list(cmds.values())))
    nodes.alive()


def _busy_cpu_s() -> float:
    """CPU-seconds the cores this process may use have been busy (/proc/stat per CPU: user, nice,
    system, irq, softirq, steal; not idle, iowait, nor guest, which user already counts)."""
    cpus = {f"cpu{i}" for i in os.sched_getaffinity(0)}
    busy = 0
    for line in open("/proc/stat"):
        f = line.split()
        if f and f[0] in cpus:
            v = [int(x) for x in f[1:9]]
            busy += v[0] + v[1] + v[2] + v[5] + v[6] + v[7]
    return busy / os.sysconf("SC_CLK_TCK")


def test_overload_on_both_cores_nothing_crashes_misses_counted_loop_recovers(nodes, probe):
    """Four busy processes (two per core, normal priority) for 5 s, real time, the nodes as
    shipped (their loops at SCHED_FIFO where permitted): both keep running, the counters stay
    consistent, the load really ran, and afterwards the loop runs at 1 kHz with the ball at X."""
    import subprocess
    import sys

    nodes.start("plant", *REALTIME)
    nodes.start("controller")
    probe.wait_sim(1.0, timeout=60, procs=nodes)
    time.sleep(2.5)
    t0 = time.time()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True)
            for _ in range(2 * len(os.sched_getaffinity(0)))]
    busy0 = _busy_cpu_s()
    try:
        time.sleep(5.0)
        nodes.alive()
        busy_s = _busy_cpu_s() - busy0
        hog_cpu_s = sum(sum(int(x) for x in open(f"/proc/{h.pid}/stat").read().split(")")[1].split()[11:13])
                        for h in hogs) / os.sysconf("SC_CLK_TCK")
    finally:
        for h in hogs:
            os.killpg(h.pid, signal.SIGKILL)
            h.wait(timeout=5)
    t1 = time.time()
    time.sleep(4.0)  # as before: 2-3 statuses of each from 1.5 s after the load (dt below spans 1-2 periods)

    def n_after():
        return len(diags_since(probe, "/plant_sim", t1 + 1.5)), len(diags_since(probe, "/controller", t1 + 1.5))

    # and waited for, not read once: beside a CPU hog the probe's copies can come a second late
    wait_for(lambda: min(n_after()) >= 2, 30, lambda: f"2 /diagnostics of each node from 1.5 s after the load "
             f"(plant, controller: {n_after()})", nodes)
    assert not nodes.log("plant").count("Traceback") and not nodes.log("controller").count("Traceback")

    plant = {k: diags_since(probe, "/plant_sim", t) for k, t in (("before", t0 - 2.0), ("after", t1 + 1.5))}
    ctl = {k: diags_since(probe, "/controller", t) for k, t in (("before", t0 - 2.0), ("after", t1 + 1.5))}
    assert plant["before"] and ctl["before"] and len(plant["after"]) >= 2 and len(ctl["after"]) >= 2
    p0, c0 = plant["before"][0], ctl["before"][0]  # the last period before the load
    p1, c1 = plant["after"][0], ctl["after"][0]  # a period from 1.5 s after it
    pe, ce = plant["after"][-1], ctl["after"][-1]
    cost = {"plant late ticks": p1["late_ticks"] - p0["late_ticks"],
            "plant unanswered samples": (p1["published"] - p1["answered"]) - (p0["published"] - p0["answered"]),
            "plant stall skips": p1["stall_skips"] - p0["stall_skips"],
            "controller missed samples": c1["missed_samples"] - c0["missed_samples"],
            "controller lost-peer events": c1["lost_peer_events"] - c0["lost_peer_events"]}
    g = probe.gaps()
    print("overload cost (5 s, %d hogs): %s; max |gap - X| over the run %.3f mm, contacts %s; after: "
          "rate %.0f Hz, answered %.0f Hz, latency p99 %.0f us"
          % (len(hogs), cost, np.max(np.abs(g[:, 1] - X)) * 1e3, probe.contacts(), pe["rate_hz"],
             pe["answer_rate_hz"], pe["latency_p99_us"]))
    for k, v in cost.items():  # counters only count up; "unanswered" loses at most those unanswered
        # before the load, answered late since (-3 in one clean-clone CI run against an old bound of -2)
        assert v >= (-(p0["published"] - p0["answered"]) if "unanswered" in k else 0), (k, v, p0)
    # the load was real: the machine's cores were busy most of the 5 s (the hogs', or, on a machine
    # already loaded by others, theirs: the hogs then get less, hog_cpu_s is printed); what the
    # loops lost is counted above (at SCHED_FIFO near zero, at normal scheduling hundreds of late ticks)
    n_cpu = len(os.sched_getaffinity(0))
    print(f"overload: cores busy {busy_s:.2f} CPU-s of {5.0 * n_cpu:.0f}, hogs {hog_cpu_s:.2f} CPU-s")
    assert busy_s > 0.8 * 5.0 * n_cpu, (busy_s, hog_cpu_s)
    # recovered: the last periods run at 1 kHz, answered, nothing new missed, not in the safe state
    # (invariants, not rates near their measured values: a shared VM may still be noisy here)
    dt = (pe["t_sim_s"] - p1["t_sim_s"])
    assert dt >= 0.9 and pe["published"] - p1["published"] >= 0.9 * dt * 1000, (p1, pe)  # the schedule runs
    assert (pe["published"] - pe["answered"]) - (p1["published"] - p1["answered"]) <= 0.05 * dt * 1000 + 5
    assert ce["received"] > c1["received"] and not ce["stale"]  # the controller is still answering
    assert not ce["lost_peer"] and ce["active_controller"] in ("K0", "K")
    # recovered: levitated, no contact, in the last second (during the overload itself a touch
    # can happen -- the VM may stall a FIFO loop too; it was seen once in CI and is reported above)
    wait_levitated(probe, nodes, window_s=1.0)  # a whole second within 0.5 mm, no contact in it


def test_signals_during_shutdown_exit_0_with_whole_stats(nodes, probe, tmp_path):
    """SIGTERMs every 2 ms after the SIGINT, until the stats file appears (a launcher escalating
    while a node tears down): each node still exits 0 with its stats file whole (a SIGTERM in
    the interpreter's own finalisation, after the file, would end it by SIGTERM, as any
    process: not sent). Before the fix a
    signal after the node's teardown woke a destroyed guard condition: a traceback, exit 1, no
    stats (seen when gimc soak's stop escalated while a 3-minute run's probes were written)."""
    import json

    st = {w: tmp_path / f"{w}.json" for w in ("plant", "controller")}
    procs = {"plant": nodes.start("plant", *REALTIME, node_args=("--stats-out", str(st["plant"]))),
             "controller": nodes.start("controller", node_args=("--stats-out", str(st["controller"])))}
    probe.wait_sim(1.0, timeout=60, procs=nodes)
    for which, p in procs.items():
        os.killpg(p.pid, signal.SIGINT)
        end = time.monotonic() + 20.0
        while time.monotonic() < end:
            time.sleep(0.002)
            if p.poll() is not None or st[which].exists():  # checked right before each signal
                break
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                break
        assert p.wait(timeout=10) == 0, nodes.log(which)[-3000:]
        assert "Traceback" not in nodes.log(which), nodes.log(which)[-3000:]
        assert json.loads(st[which].read_text())["published"] > 0


def test_a_signal_during_the_imports_is_a_clean_stop(tmp_path):
    """A node's executable (gimc_ros.ros.entry.run) takes a SIGINT that comes while it imports
    as a clean stop: exit 0 at once, the rest of the imports and main never run, also inside an
    extension's init that turns a KeyboardInterrupt into an ImportError (as rclpy's did: exit 1,
    a clean-clone CI run), which is what the same import does without it. A SIGTERM after the
    imports, before guard_signals, sets guard_signals' stop event at once. Each child gets
    Python's own SIGINT handling first: a runner may start the tests with SIGINT ignored."""
    import subprocess
    import sys

    (tmp_path / "slow_node.py").write_text(
        "import os, signal, time\ntry:\n    os.kill(os.getpid(), signal.SIGINT)\n    time.sleep(0.1)\n"
        "    print('imports went on')\nexcept BaseException as e:  # as pybind11's module init\n"
        "    raise ImportError('initialization failed') from e\n\ndef main(argv=None):\n    raise SystemExit('main ran')\n")
    (tmp_path / "late_node.py").write_text(
        "import os, signal\n\ndef main(argv=None):\n    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    from gimc_ros.ros.process import guard_signals\n    return 0 if guard_signals().is_set() else 3\n")
    default = "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "

    def child(code):
        return subprocess.run([sys.executable, "-c", default + code], cwd=tmp_path, capture_output=True, text=True,
                              timeout=120)

    r = child("from gimc_ros.ros.entry import run; sys.exit(run('slow_node', 'slow_node'))")
    assert r.returncode == 0 and r.stdout == "slow_node: interrupted during start-up\n", (r.returncode, r.stdout, r.stderr)
    bare = child("import slow_node")
    assert bare.returncode == 1 and "ImportError: initialization failed" in bare.stderr, (bare.returncode, bare.stderr[-500:])
    r = child("from gimc_ros.ros.entry import run; sys.exit(run('late_node', 'late_node'))")
    assert r.returncode == 0, (r.returncode, r.stdout, r.stderr[-500:])


def test_stop_event_set_after_teardown_does_not_raise(rclpy_default_context):
    """The deterministic half of the test above: after ``spin_until_shutdown`` has torn the node
    down, ``StopEvent.set`` (what the signal handler calls) must not wake the destroyed guard
    condition (it raised InvalidHandle inside the handler: exit 1 in the middle of --stats-out)."""
    import gc

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from gimc_ros.ros.process import StopEvent, spin_until_shutdown

    try:
        node = Node("stop_event_probe")
        stop = StopEvent()
        node.create_timer(0.05, stop.set)
        spin_until_shutdown(node, SingleThreadedExecutor(), stop)  # returns torn down
        assert stop.is_set() and not rclpy.ok()
        stop.set()  # a second signal after the teardown
    finally:
        gc.unfreeze()  # spin_until_shutdown froze and disabled the collector for a node's loop
        gc.enable()
