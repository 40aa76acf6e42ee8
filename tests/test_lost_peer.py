"""A lost peer with the real processes: the plant killed (the controller goes SAFE, then
re-initialises on a new plant), the controller killed (the plant reports the drop and a new
controller catches the ball).

Real time (the subject is the wall clock: detection and recovery times), LOCALHOST discovery,
one ROS_DOMAIN_ID per test (conftest)."""
from __future__ import annotations

import os
import re
import signal
import time

import numpy as np
from conftest import shm_port_report
from liveloop import REALTIME, X, active_names, both_diags, contacts_since, last_diag, wait_for, wait_levitated


def test_lost_plant_safe_state_then_reinitialised_on_return(nodes, probe):
    plant = nodes.start("plant", *REALTIME)
    nodes.start("controller")
    probe.wait_sim(1.5, timeout=60, procs=nodes)
    wait_levitated(probe, nodes)
    n_kill = len(active_names(probe))
    with probe.lock:
        n_diag = len(probe.diag.get("/controller", []))
    # the clocks read on both sides of the kill: beside a CPU hog this thread can wait long for its
    # turn (once, read before the kill: the stale notice 1.75 s after the reading, though the
    # controller's log put it 10 ms after its last gap), so each bound takes the side that can
    # only loosen it
    t_before, t_before_wall = time.monotonic(), time.time()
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
    wait_for(stale_report, 5.0, "the controller's stale report on /diagnostics")
    wait_for(lambda: "SAFE" in active_names(probe)[n_kill:], 5.0, "the controller's SAFE state")
    t_seen = time.monotonic()
    detect_s, detect_lo_s = t_seen - t_kill, t_seen - t_before
    first = stale_report()  # the episode that SAFE ended, now that it has
    assert first is not None, "the stale report went away before SAFE"
    notice_s, notice_lo_s = first - t_kill_wall, first - t_before_wall
    # the order is the invariant: noticed (stale) no later than the safe state, and both within
    # bounds. Alone this run noticed in 20-35 ms and was SAFE at 250-260 ms with the old 0.25 s
    # timeout; inside a full CI run both came at ~1.07 s twice (a command published into the
    # killed plant's shared-memory port is suspected to block the loop for Fast DDS's 1 s port
    # health check: an open finding, see docs/reliability.md; the watchdog now reads a loop held
    # that long as its own stall and gives the timeout again), so the upper bound is loose
    with probe.lock:
        seen = [(round(st - t_kill_wall, 3), v.get("stale"), v.get("lost_peer")) for st, v in probe.diag.get("/controller", [])[n_diag:]]
    # the timeout itself, exactly: the watchdog's own measure of the silence when it went SAFE
    # (its log line), at least lost_peer_timeout_s (0.5 s)
    quiet_ms = wait_for(lambda: [float(q) for q in re.findall(r"no measurement for ([0-9.]+) ms: lost peer",
                                                               nodes.log("controller"))], 5.0,
                        "the controller's lost-peer log line")
    assert len(quiet_ms) == 1 and 500.0 <= quiet_ms[0] < 2500.0, quiet_ms
    # against the kill: noticed no earlier than a stall the kill could have begun in (a longer one
    # would have been a lost peer before the kill), no later than the safe state. SAFE comes 0.5 s
    # after the last gap received; that gap is at most 25 ms older than the watchdog's stale
    # notice (stale_after_s 10 ms + its wake-ups, at most 15 ms apart or counted as its own
    # stall) or than the kill, whichever came first. So a stall of the gaps just before the kill
    # brings SAFE forward with it (hog run 3 on 78bdfe6: stale noticed 2 ms before the kill, SAFE
    # at 0.484 s). notice_s is the status's stamp, taken by the executor after the notice (normal
    # priority: it can lag beside a CPU hog), so 50 ms more
    floor_s = 0.5 - 0.025 - 0.05 + min(notice_s, 0.0)
    assert -0.5 < notice_lo_s and notice_s <= detect_s + 0.05, (notice_lo_s, notice_s, detect_s, seen)
    assert floor_s <= detect_lo_s and detect_s < 2.5, (floor_s, detect_lo_s, detect_s, t_kill - t_before, seen)
    wait_for(lambda: last_diag(probe, "/controller", "lost_peer")[1]["lost_peer"] in (True, "True"), 5.0,
             "lost_peer on /diagnostics")
    plant.wait(5)
    nodes.forget(plant)
    # a new plant: the controller re-initialises its states and levitates the ball again
    n_before = len(active_names(probe))
    stamp0 = probe.stamp0
    nodes.start("plant", *REALTIME)
    wait_for(lambda: probe.stamp0 != stamp0, 30, "the new plant's plant_clock")
    with probe.lock:
        probe.states.clear()
        probe.events[:] = [e for e in probe.events if e.get("kind") == "start"]
    time.sleep(2.5)  # wall clock: the probe's t_sim comes from stamps, which a stall moves on

    def n_states():
        with probe.lock:
            return len(probe.states)

    # and the samples themselves waited for: best effort, none before the probe has matched the
    # new plant's true_state (a lagging probe matched another test's stream 2.4 s in, hog run 12 on dc06eed)
    wait_for(lambda: n_states() > 60, 30, lambda: f"over 60 true_state samples of the new plant (have {n_states()})", nodes)
    with probe.lock:
        g = np.array(probe.states)
        stalls = [e for e in probe.events if e.get("kind") == "stall"]
    g = g[len(g) // 4:]  # past the new start-up transient
    assert len(g) > 40, f"only {len(g)} true_state samples"
    off = np.max(np.abs(g[:, 1] - X))
    if stalls:  # the host stalled the new plant: the ball may be thrown off (1.6 mm once, a clean-
        # clone CI run); what is left to check is that the loop levitates it again
        wait_levitated(probe, nodes, window_s=1.0)
    else:  # re-initialised states: no kick, no contact
        assert off < 0.5e-3 and not probe.contacts(), (off, probe.contacts())
    assert "K0" in active_names(probe)[n_before:]
    _, d = last_diag(probe, "/controller", "stale_events")
    assert d["stale_events"] >= 1 and d["lost_peer_events"] >= 1
    print(f"lost plant: noticed (stale, ERROR) {notice_s * 1e3:.1f} ms after the kill (the "
          f"controller's stamp), SAFE seen at the probe after {detect_s * 1e3:.1f} ms, the kill "
          f"call {(t_kill - t_before) * 1e3:.1f} ms, the watchdog's silence at SAFE {quiet_ms[0]:.1f} ms")


def test_lost_controller_plant_reports_drop_reset_and_new_controller_catches(nodes, probe):
    from std_srvs.srv import Trigger

    nodes.start("plant", *REALTIME)
    ctl = nodes.start("controller")
    probe.wait_sim(1.5, timeout=60, procs=nodes)
    t_up = wait_levitated(probe, nodes)
    os.killpg(ctl.pid, signal.SIGKILL)
    t_kill = time.monotonic()
    wait_for(lambda: contacts_since(probe, t_up), 5.0, "a touch/drop event from the plant")
    fall_s = time.monotonic() - t_kill
    ctl.wait(5)
    nodes.forget(ctl)
    n_active = len(active_names(probe))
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
        return "K0" in active_names(probe)[n_active:] or any(d.get("active_controller") == "K0" for _, d in diag)

    def answered():
        return last_diag(probe, "/plant_sim", "answered", timeout=10.0)[1]["answered"]

    # ... then, once its commands reach the plant, a reset puts the ball back at X and it holds it
    wait_for(restarted, 60.0, "the restarted controller")
    # its commands reach the plant (once, in a clean-clone series run, none had arrived when the
    # plant was reset 4.4 s after the new controller's activation: the applied current stayed at
    # the reset's; the diagnostics now say which side was silent)
    n_answered = answered()
    # (twice, late in a day of hog series runs, the restarted controller received no gap at all
    # in 30 s while the plant published: the domain's shared-memory ports are in the message; the
    # harness now clears dead processes' ports from a test's domain, docs/reliability.md)
    wait_for(lambda: answered() > n_answered + 500, 30.0,
             lambda: "the plant's answered count to grow by 500 after the restart: " + both_diags(probe)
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
                and not contacts_since(probe, t - 1.0))

    wait_for(held_for_a_second, 20.0, "the ball levitated for a second after the reset")
    g = probe.gaps(probe.t_sim - 1.0)
    # the controller's commands really act after the reset (a reset that broke the command
    # timing left the coil at its reset current while the ball sat at X for seconds)
    assert np.std(g[:, 3]) > 1e-3, f"applied current constant after the reset: {np.std(g[:, 3])}; {both_diags(probe)}"
    print(f"ball on a stop {fall_s * 1e3:.0f} ms after the controller died; "
          f"500 answers of the new one {answer_s:.1f} s after its start")
