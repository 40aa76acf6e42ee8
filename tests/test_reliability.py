"""Reliability with the real processes: a lost plant, a lost controller, restarts, bad gaps.

Real time (the subject is the wall clock: detection and recovery times), LOCALHOST discovery,
one ROS_DOMAIN_ID per test (conftest)."""
from __future__ import annotations

import os
import signal
import time

import numpy as np
from conftest import shm_port_report
from test_nodes_e2e import X, last_diag

REALTIME = ("-p", "timing:=realtime", "-p", "true_state_every:=5")


def _wait(pred, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.005)
    raise AssertionError(f"timed out after {timeout} s waiting for {what() if callable(what) else what}")


def _wait_levitated(probe, nodes, window_s=0.5, timeout=20.0):
    """Precondition of the kill tests: the loop runs normally, i.e. the last ``window_s`` of the
    ball's gap within 0.5 mm of X and no contact in it. Waited for, not asserted at a fixed time: a stall of this
    shared VM right after start can throw the ball off by ~0.5 mm (seen in CI), and what these
    tests measure starts only after the loop is running. Returns the simulation time of the check:
    a test's later contact assertions count from it (``_contacts_since``), not from the start."""
    end = time.monotonic() + timeout
    while True:
        nodes.alive()
        t = probe.t_sim
        g = probe.gaps(t - window_s)
        recent = _contacts_since(probe, t - window_s)  # a touch before the window
        # (a host stall right after the start, seen beside a CPU hog) does not make it wait forever
        if t > 0.5 + window_s and len(g) > 40 and np.max(np.abs(g[:, 1] - X)) < 0.5e-3 and not recent:
            return t
        assert time.monotonic() < end, f"ball not levitated for {window_s} s within {timeout} s"
        time.sleep(0.05)


def _contacts_since(probe, t_s):
    """The plant's touch/drop events received at or after ``t_s`` on ``probe.t_sim``'s clock."""
    return [e for e in probe.contacts() if e["t_rx"] >= t_s]


def _both_diags(probe) -> str:
    """The latest /diagnostics of both nodes, for a failure's message."""
    with probe.lock:
        return "; ".join(f"{n}: {v[-1][1]}" for n, v in probe.diag.items() if n in ("/plant_sim", "/controller") and v)


def _active_names(probe):
    with probe.lock:
        return [n for _, n in probe.active]


def test_lost_plant_safe_state_then_reinitialised_on_return(nodes, probe):
    plant = nodes.start("plant", *REALTIME)
    nodes.start("controller")
    probe.wait_sim(1.5, timeout=60, procs=nodes)
    _wait_levitated(probe, nodes)
    n_kill = len(_active_names(probe))
    with probe.lock:
        n_diag = len(probe.diag.get("/controller", []))
    os.killpg(plant.pid, signal.SIGKILL)
    t_kill, t_kill_wall = time.monotonic(), time.time()

    def stale_report():
        """The stamp of the first report of the last stale episode (stale reports with no
        stale=False between them): a host stall just before the kill may have begun it (beside a
        CPU hog, once 6 ms before the kill)."""
        first = None
        with probe.lock:
            for s, v in probe.diag.get("/controller", [])[n_diag:]:
                first = (first if first is not None else s) if v.get("stale") is True else None
        return first

    # the controller's own time of notice: the stamp of the status it publishes at once
    _wait(stale_report, 5.0, "the controller's stale report on /diagnostics")
    _wait(lambda: "SAFE" in _active_names(probe)[n_kill:], 5.0, "the controller's SAFE state")
    detect_s = time.monotonic() - t_kill
    first = stale_report()  # the episode that SAFE ended, now that it has
    assert first is not None, "the stale report went away before SAFE"
    notice_s = first - t_kill_wall
    # the order is the invariant: noticed (stale) no later than the safe state, and both within
    # a bound: not before lost_peer_timeout_s (0.5 s). Alone this run noticed in 20-35 ms and was
    # SAFE at 250-260 ms with the old 0.25 s timeout; inside a full CI run both came at ~1.07 s
    # twice (a command published into the killed plant's shared-memory port is suspected to block
    # the loop for Fast DDS's 1 s port health check: an open finding, see docs/reliability.md; the
    # watchdog now reads a loop held that long as its own stall and gives the timeout again), so
    # the figures are reported, not asserted
    with probe.lock:
        seen = [(round(st - t_kill_wall, 3), v.get("stale"), v.get("lost_peer")) for st, v in probe.diag.get("/controller", [])[n_diag:]]
    # noticed no earlier than a stall the kill could have begun in (lost_peer_timeout_s 0.5 s: a
    # longer one would have been a lost peer before the kill), no later than the safe state
    assert -0.5 < notice_s <= detect_s + 0.05 and 0.49 <= detect_s < 2.5, (notice_s, detect_s, seen)
    _wait(lambda: last_diag(probe, "/controller", "lost_peer")[1]["lost_peer"] in (True, "True"), 5.0,
          "lost_peer on /diagnostics")
    plant.wait(5)
    nodes.forget(plant)
    # a new plant: the controller re-initialises its states and levitates the ball again
    n_before = len(_active_names(probe))
    stamp0 = probe.stamp0
    nodes.start("plant", *REALTIME)
    _wait(lambda: probe.stamp0 != stamp0, 30, "the new plant's plant_clock")
    with probe.lock:
        probe.states.clear()
        probe.events[:] = [e for e in probe.events if e.get("kind") == "start"]
    time.sleep(2.5)  # wall clock: the probe's t_sim comes from stamps, which a stall moves on
    nodes.alive()
    with probe.lock:
        g = np.array(probe.states)
        stalls = [e for e in probe.events if e.get("kind") == "stall"]
    g = g[len(g) // 4:]  # past the new start-up transient
    assert len(g) > 40, f"only {len(g)} true_state samples"
    off = np.max(np.abs(g[:, 1] - X))
    if stalls:  # the host stalled the new plant: the ball may be thrown off (1.6 mm once, a clean-
        # clone CI run); what is left to check is that the loop levitates it again
        _wait_levitated(probe, nodes, window_s=1.0)
    else:  # re-initialised states: no kick, no contact
        assert off < 0.5e-3 and not probe.contacts(), (off, probe.contacts())
    assert "K0" in _active_names(probe)[n_before:]
    _, d = last_diag(probe, "/controller", "stale_events")
    assert d["stale_events"] >= 1 and d["lost_peer_events"] >= 1
    print(f"lost plant: noticed (stale, ERROR) {notice_s * 1e3:.1f} ms after the kill (the "
          f"controller's stamp), SAFE seen at the probe after {detect_s * 1e3:.1f} ms")


def test_lost_controller_plant_reports_drop_reset_and_new_controller_catches(nodes, probe):
    from std_srvs.srv import Trigger

    nodes.start("plant", *REALTIME)
    ctl = nodes.start("controller")
    probe.wait_sim(1.5, timeout=60, procs=nodes)
    t_up = _wait_levitated(probe, nodes)
    os.killpg(ctl.pid, signal.SIGKILL)
    t_kill = time.monotonic()
    _wait(lambda: _contacts_since(probe, t_up), 5.0, "a touch/drop event from the plant")
    fall_s = time.monotonic() - t_kill
    ctl.wait(5)
    nodes.forget(ctl)
    n_active = len(_active_names(probe))
    with probe.lock:
        n_diag = len(probe.diag.get("/controller", []))
    shm_at_restart = shm_port_report(nodes.domain)
    nodes.start("controller")
    t_new = time.monotonic()

    def restarted():
        # the new controller is up: its latched active_controller, or its /diagnostics saying so
        # (one full-suite run, 2026-12-20, never got the latched sample in 60 s; Fast DDS's
        # transient local delivery is known not to be certain, eProsima/Fast-DDS#3822)
        with probe.lock:
            diag = probe.diag.get("/controller", [])[n_diag:]
        return "K0" in _active_names(probe)[n_active:] or any(d.get("active_controller") == "K0" for _, d in diag)

    def answered():
        return last_diag(probe, "/plant_sim", "answered", timeout=10.0)[1]["answered"]

    # ... then, once its commands reach the plant, a reset puts the ball back at X and it holds it
    _wait(restarted, 60.0, "the restarted controller")
    # its commands reach the plant (once, in a clean-clone series run, none had arrived when the
    # plant was reset 4.4 s after the new controller's activation: the applied current stayed at
    # the reset's; the diagnostics now say which side was silent)
    n_answered = answered()
    # (twice, late in a day of hog series runs, the restarted controller received no gap at all
    # in 30 s while the plant published: the domain's shared-memory ports are in the message; the
    # harness now clears dead processes' ports from a test's domain, docs/reliability.md)
    _wait(lambda: answered() > n_answered + 500, 30.0,
          lambda: "the plant's answered count to grow by 500 after the restart: " + _both_diags(probe)
          + f"; shared-memory ports of domain {nodes.domain} at the restart: {shm_at_restart}, now: "
          + str(shm_port_report(nodes.domain)))
    answer_s = time.monotonic() - t_new
    time.sleep(1.5)
    resp = probe.s.call(Trigger, "/plant_sim/reset", Trigger.Request(), timeout=10.0)
    assert resp is not None and resp.success
    t_reset = probe.t_sim
    # levitated for a whole second within 20 s of the reset (waited for, not asserted at a fixed
    # time: a stall of this shared VM in the window threw the ball 1.7 mm off once in CI)
    def held_for_a_second():
        nodes.alive()
        t = probe.t_sim
        g = probe.gaps(t - 1.0)
        return (t > t_reset + 1.5 and len(g) > 50 and np.max(np.abs(g[:, 1] - X)) < 0.5e-3
                and not _contacts_since(probe, t - 1.0))

    _wait(held_for_a_second, 20.0, "the ball levitated for a second after the reset")
    g = probe.gaps(probe.t_sim - 1.0)
    # the controller's commands really act after the reset (a reset that broke the command
    # timing left the coil at its reset current while the ball sat at X for seconds)
    assert np.std(g[:, 3]) > 1e-3, f"applied current constant after the reset: {np.std(g[:, 3])}; {_both_diags(probe)}"
    print(f"ball on a stop {fall_s * 1e3:.0f} ms after the controller died; "
          f"500 answers of the new one {answer_s:.1f} s after its start")


def test_host_freeze_of_both_nodes_is_not_a_lost_peer(nodes, probe):
    """A VM pause freezes both processes (seen: 333 ms every few minutes in a soak). The controller,
    resumed first, must not read the silence it slept through as a lost plant (coil off, the ball
    dropped: 2 drops in a 600 s soak before the fix); the plant resumed 20 ms later gets the full
    timeouts. Fails on a controller whose watchdog counts its own stall as the peer's silence."""
    plant = nodes.start("plant", *REALTIME)
    ctl = nodes.start("controller")
    probe.wait_sim(1.5, timeout=60, procs=nodes)
    t_up = _wait_levitated(probe, nodes)  # a touch before it (a host stall at start) is not the freeze's
    n_active = len(_active_names(probe))
    # the freeze itself at a priority above the nodes' loops (SCHED_FIFO 50): on a loaded machine a
    # test process preempted between the signals would make the plant really silent for > 250 ms
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
    except OSError:
        old = None
    t_freeze = probe.t_sim
    try:
        t0 = time.monotonic()
        os.killpg(plant.pid, signal.SIGSTOP)
        os.killpg(ctl.pid, signal.SIGSTOP)
        t1 = time.monotonic()
        time.sleep(0.4)
        t2 = time.monotonic()
        os.killpg(ctl.pid, signal.SIGCONT)
        time.sleep(0.02)
        os.killpg(plant.pid, signal.SIGCONT)
        t3 = time.monotonic()
    finally:
        if old is not None:
            os.sched_setscheduler(0, old[0], old[1])
    assert t1 - t0 < 0.1 and t3 - t2 < 0.15, (t1 - t0, t3 - t2)  # the freeze was what it says
    t_back = probe.t_sim
    _wait(lambda: probe.t_sim > t_back + 1.0, 20.0, "1 s of simulation after the freeze")
    nodes.alive()
    time.sleep(1.2)  # a /diagnostics period: the status after the freeze
    _, d = last_diag(probe, "/controller", "own_stalls")
    assert d["lost_peer_events"] == 0 and "SAFE" not in _active_names(probe)[n_active:], d
    g = probe.gaps(t_freeze)
    print(f"freeze of both at t={t_freeze:.3f} s: max |gap - X| after it {np.max(np.abs(g[:, 1] - X)) * 1e3:.3f} mm, "
          f"contacts {probe.contacts()}, switches {_active_names(probe)[n_active:]}")
    assert not _contacts_since(probe, t_up), (t_up, t_freeze, probe.contacts())
    assert d["own_stalls"] >= 1, d  # and it knew why the measurements paused
    _, p = last_diag(probe, "/plant_sim", "stall_skips")
    # the plant, frozen for >= 0.42 s, counts the freeze as a stall skip and as its tick lateness
    # (the native path once recorded the re-slept wake-up after the skip instead)
    assert p["stall_skips"] >= 1 and p["max_tick_lateness_us"] >= 0.8e6 * (t3 - t1 - 0.1), (p, t3 - t1)


def test_plant_paused_for_a_third_of_a_second_is_ridden_through(nodes, probe):
    """This VM paused one process at a time, a few times an hour for 333 ms (soaks, 2026-12-17).
    A plant paused that long, below ``lost_peer_timeout_s`` (default 0.5 s), is stale to the
    controller (it holds its command; the paused plant's ball is paused too), never a lost peer:
    no coil-off, no contact, and the loop goes on. Fails with a timeout below the pause: with
    the old default 0.25 s, a lost peer and SAFE in 3 runs of 3 (2026-12-17)."""
    plant = nodes.start("plant", *REALTIME)
    ctl = nodes.start("controller")
    probe.wait_sim(1.5, timeout=60, procs=nodes)
    t_up = _wait_levitated(probe, nodes)
    n_active = len(_active_names(probe))
    os.killpg(plant.pid, signal.SIGSTOP)
    time.sleep(0.333)
    os.killpg(plant.pid, signal.SIGCONT)
    t_back = probe.t_sim
    _wait(lambda: probe.t_sim > t_back + 1.0, 20.0, "1 s of simulation after the pause")
    nodes.alive()
    time.sleep(1.2)  # a /diagnostics period
    _, d = last_diag(probe, "/controller", "lost_peer_events")
    print(f"plant paused 333 ms: lost peers {d['lost_peer_events']}, stale "
          f"{d['stale_events']}, contacts {_contacts_since(probe, t_up)}, states {_active_names(probe)[n_active:]}")
    assert d["stale_events"] >= 1, d  # it noticed the silence
    assert d["lost_peer_events"] == 0 and "SAFE" not in _active_names(probe)[n_active:], d
    assert not _contacts_since(probe, t_up), probe.contacts()
    assert ctl.poll() is None


def test_plant_announces_late_commands(nodes, probe):
    """The plant announces late commands (``late_command`` events, counted on /diagnostics):
    commands made late by stopping the controller for 30 ms. Fails if the plant does not announce."""
    nodes.start("plant", *REALTIME)
    ctl = nodes.start("controller")
    probe.wait_sim(1.5, timeout=60, procs=nodes)
    _wait_levitated(probe, nodes)
    os.killpg(ctl.pid, signal.SIGSTOP)
    time.sleep(0.03)
    os.killpg(ctl.pid, signal.SIGCONT)

    def announced():
        with probe.lock:
            return [e for e in probe.events if e.get("kind") == "late_command"]

    late = _wait(announced, 5.0, "a late_command event from the plant")
    assert late[0]["late_s"] > 3e-3, late
    _wait(lambda: last_diag(probe, "/plant_sim", "late_commands")[1]["late_commands"] >= 1, 5.0, "late_commands")


def test_late_command_event_holds_a_real_faults_switch(nodes, probe):
    """A late_command event of 1.5 s holds a real fault's switch (the 1.5 ms delay, which switches
    in ~0.1 s) for the capped hold, EVIDENCE_HOLD_MAX_S = 1 s of samples from the event's arrival,
    and the fault still switches after it. In lockstep, where nothing else holds the evidence
    (real time, a host stall may have started a hold the event only extends: a CI run's switch
    came 0.9 s after it). Fails if the controller ignores the event or the hold never ends."""
    from std_msgs.msg import String

    from gimc_ros.control.stepper import EVIDENCE_HOLD_MAX_S
    from gimc_ros.ros.qos import EVENTS_QOS

    nodes.start("plant", "-p", "timing:=lockstep", "-p", "true_state_every:=5", "-p", "wait_for_subscribers:=2")
    nodes.start("controller")
    probe.wait_sim(1.0, timeout=60, procs=nodes)
    pub = probe.s.node.create_publisher(String, "events", EVENTS_QOS)
    assert probe.s.wait_for(lambda: pub.get_subscription_count() >= 2, 10.0), "controller and probe on events"

    def ctl_diag():
        return last_diag(probe, "/controller", "held_samples")

    # no hold of its own running when the event comes (a CI run's switch came 0.8 s after the
    # event: an earlier hold, e.g. of late stamps before the controller knew the plant's timing):
    # the controller knows the plant runs lockstep, and no sample was held between two reports
    _wait(lambda: ctl_diag()[1].get("plant_timing") == "lockstep", 10.0, "the controller on the plant's lockstep")
    def next_report(after):
        return _wait(lambda: (d := ctl_diag())[0] > after[0] + 0.5 and d, 10.0, "the next controller report")

    first = ctl_diag()
    end = time.monotonic() + 30.0
    while (d0 := next_report(first))[1]["held_samples"] != first[1]["held_samples"]:
        assert time.monotonic() < end, f"the controller still holds its evidence: {first[1]} -> {d0[1]}"
        first = d0
    n_active = len(_active_names(probe))
    pub.publish(String(data='{"kind": "late_command", "t_s": 0.0, "late_s": 1.5}'))
    t_event = probe.t_sim
    ok, why = probe.s.set_param("/plant_sim", "delay_s", 0.0015)
    assert ok, why
    _wait(lambda: "K" in _active_names(probe)[n_active:], 20.0, "the switch to K after the hold")
    t_switch_wall = time.time()
    with probe.lock:
        t_switch = next(t for t, n in probe.active[n_active:] if n == "K")
    _wait(lambda: ctl_diag()[0] > t_switch_wall, 10.0, "a controller report after the switch")
    d1 = ctl_diag()[1]
    with probe.lock:  # the report the controller sends at the switch itself (a transition)
        at_switch = next(v for _, v in probe.diag["/controller"] if v.get("switches", 0) > d0[1]["switches"])
    n_hold = round(EVIDENCE_HOLD_MAX_S * 1000)  # samples
    held, held_at_switch = (d["held_samples"] - d0[1]["held_samples"] for d in (d1, at_switch))
    # on the controller's own samples: the probe's t_sim lags its Python executor (beside two CPU
    # hogs, lockstep at 4 kHz: the switch seemed 0.5 s after the event, with the 1 s hold complete)
    print(f"late_command hold: {held} samples held, {held_at_switch} of them before the switch (probe's t_sim: "
          f"event {t_event:.3f} s, switch {t_switch:.3f} s)")
    assert n_hold <= held <= n_hold + 2, (held, d0[1], d1)  # the event's hold, capped; without it, 0
    assert held_at_switch >= n_hold - 2, (held_at_switch, at_switch)  # no switch inside the hold
    assert "K" not in _active_names(probe)[:n_active]  # the nominal plant did not switch before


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
    _wait(lambda: pub.get_subscription_count() > 1, 30, "the controller's gap subscription")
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
    _wait(lambda: all(k in cmds for k in range(18, 26)), 10, f"the controller's answers (have {sorted(cmds)})")
    held = [cmds[k] for k in range(19, 25)]  # sample 19 (good), then the five bad ones
    assert len(set(held)) == 1, f"the previous command was not held: {held}"
    assert cmds[25] != held[0] or cmds[26] != held[0]  # good measurements move it again
    d = _wait(lambda: (lambda v: v if v["bad_measurements"] >= 5 else None)(
        last_diag(probe, "/controller", "bad_measurements")[1]), 10, "bad_measurements on /diagnostics")
    assert d["bad_measurements"] == 5
    warn = DiagnosticStatus.WARN
    warn = int.from_bytes(warn, "little") if isinstance(warn, bytes) else warn
    _wait(lambda: any(lv == warn and "bad measurements" in msg for lv, msg in levels), 10,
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


def _diag_after(probe, node, t_wall):
    with probe.lock:
        return [v for s, v in probe.diag.get(node, []) if s >= t_wall]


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
    time.sleep(4.0)
    nodes.alive()
    assert not nodes.log("plant").count("Traceback") and not nodes.log("controller").count("Traceback")

    plant = {k: _diag_after(probe, "/plant_sim", t) for k, t in (("before", t0 - 2.0), ("after", t1 + 1.5))}
    ctl = {k: _diag_after(probe, "/controller", t) for k, t in (("before", t0 - 2.0), ("after", t1 + 1.5))}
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
    _wait_levitated(probe, nodes, window_s=1.0)  # a whole second within 0.5 mm, no contact in it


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
