"""Host stalls with the real processes: both nodes frozen is not a lost peer, a plant paused for a
third of a second is ridden through, late commands are announced and hold the detector.

Real time (the subject is the wall clock: detection and recovery times) but for the late-command
hold, which runs lockstep; LOCALHOST discovery, one ROS_DOMAIN_ID per test (conftest)."""
from __future__ import annotations

import os
import signal
import time

import numpy as np
from liveloop import REALTIME, X, active_names, contacts_since, diags_since, last_diag, wait_for, wait_levitated


def _diag_since(probe, node, key, t_wall, nodes):
    """``node``'s first /diagnostics with ``key``, stamped at or after wall time ``t_wall``, waited for
    up to 30 s (not the latest after a fixed sleep: beside a CPU hog the probe's copy can come late)."""
    def found():
        return next((v for v in diags_since(probe, node, t_wall) if key in v), None)

    return wait_for(found, 30.0, lambda: f"a /diagnostics of {node} with {key} stamped after {t_wall:.3f}", nodes)


def test_host_freeze_of_both_nodes_is_not_a_lost_peer(nodes, probe):
    """A VM pause freezes both processes (seen: 333 ms every few minutes in a soak). The controller,
    resumed first, must not read the silence it slept through as a lost plant (coil off, the ball
    dropped: 2 drops in a 600 s soak before the fix); the plant resumed 20 ms later gets the full
    timeouts. Fails on a controller whose watchdog counts its own stall as the peer's silence."""
    plant = nodes.start("plant", *REALTIME)
    ctl = nodes.start("controller")
    probe.wait_sim(1.5, timeout=60, procs=nodes)
    t_up = wait_levitated(probe, nodes)  # a touch before it (a host stall at start) is not the freeze's
    n_active = len(active_names(probe))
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
    wait_for(lambda: probe.t_sim > t_back + 1.0, 20.0, "1 s of simulation after the freeze", nodes)
    t_wall = time.time()  # the statuses from here on count the freeze
    d = _diag_since(probe, "/controller", "own_stalls", t_wall, nodes)
    assert d["lost_peer_events"] == 0 and "SAFE" not in active_names(probe)[n_active:], d
    g = probe.gaps(t_freeze)
    print(f"freeze of both at t={t_freeze:.3f} s: max |gap - X| after it {np.max(np.abs(g[:, 1] - X)) * 1e3:.3f} mm, "
          f"contacts {probe.contacts()}, switches {active_names(probe)[n_active:]}")
    assert not contacts_since(probe, t_up), (t_up, t_freeze, probe.contacts())
    assert d["own_stalls"] >= 1, d  # and it knew why the measurements paused
    p = _diag_since(probe, "/plant_sim", "stall_skips", t_wall, nodes)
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
    t_up = wait_levitated(probe, nodes)
    n_active = len(active_names(probe))
    os.killpg(plant.pid, signal.SIGSTOP)
    time.sleep(0.333)
    os.killpg(plant.pid, signal.SIGCONT)
    t_back = probe.t_sim
    wait_for(lambda: probe.t_sim > t_back + 1.0, 20.0, "1 s of simulation after the pause", nodes)
    d = _diag_since(probe, "/controller", "lost_peer_events", time.time(), nodes)  # a status that counts the pause
    print(f"plant paused 333 ms: lost peers {d['lost_peer_events']}, stale "
          f"{d['stale_events']}, contacts {contacts_since(probe, t_up)}, states {active_names(probe)[n_active:]}")
    assert d["stale_events"] >= 1, d  # it noticed the silence
    assert d["lost_peer_events"] == 0 and "SAFE" not in active_names(probe)[n_active:], d
    assert not contacts_since(probe, t_up), probe.contacts()
    assert ctl.poll() is None


def test_plant_announces_late_commands(nodes, probe):
    """The plant announces late commands (``late_command`` events, counted on /diagnostics):
    commands made late by stopping the controller for 30 ms. Fails if the plant does not announce."""
    nodes.start("plant", *REALTIME)
    ctl = nodes.start("controller")
    probe.wait_sim(1.5, timeout=60, procs=nodes)
    wait_levitated(probe, nodes)
    os.killpg(ctl.pid, signal.SIGSTOP)
    time.sleep(0.03)
    os.killpg(ctl.pid, signal.SIGCONT)

    def announced():
        with probe.lock:
            return [e for e in probe.events if e.get("kind") == "late_command"]

    late = wait_for(announced, 5.0, "a late_command event from the plant")
    assert late[0]["late_s"] > 3e-3, late
    wait_for(lambda: last_diag(probe, "/plant_sim", "late_commands")[1]["late_commands"] >= 1, 5.0, "late_commands")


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
    wait_for(lambda: ctl_diag()[1].get("plant_timing") == "lockstep", 10.0, "the controller on the plant's lockstep")
    def next_report(after):
        return wait_for(lambda: (d := ctl_diag())[0] > after[0] + 0.5 and d, 10.0, "the next controller report")

    first = ctl_diag()
    end = time.monotonic() + 30.0
    while (d0 := next_report(first))[1]["held_samples"] != first[1]["held_samples"]:
        assert time.monotonic() < end, f"the controller still holds its evidence: {first[1]} -> {d0[1]}"
        first = d0
    n_active = len(active_names(probe))
    pub.publish(String(data='{"kind": "late_command", "t_s": 0.0, "late_s": 1.5}'))
    t_event = probe.t_sim
    ok, why = probe.s.set_param("/plant_sim", "delay_s", 0.0015)
    assert ok, why
    wait_for(lambda: "K" in active_names(probe)[n_active:], 20.0, "the switch to K after the hold")
    t_switch_wall = time.time()
    with probe.lock:
        t_switch = next(t for t, n in probe.active[n_active:] if n == "K")
    wait_for(lambda: ctl_diag()[0] > t_switch_wall, 10.0, "a controller report after the switch")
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
    assert "K" not in active_names(probe)[:n_active]  # the nominal plant did not switch before
