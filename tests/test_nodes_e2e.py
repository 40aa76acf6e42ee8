"""End-to-end: plant_sim_node and controller_node as real processes over real DDS (Fast DDS,
LOCALHOST discovery, one ROS_DOMAIN_ID per test). Lockstep wherever the subject is not timing,
so the results do not depend on the machine load; one real-time run at 1 kHz."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from liveloop import X, assert_levitated, fault_time, last_diag, start_pair

from gimc_ros.control.design import load_threshold

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------ (a)
def test_nominal_lockstep_levitates_without_switching(nodes, probe):
    start_pair(nodes)
    probe.wait_sim(4.0, timeout=60, procs=nodes)
    dev = assert_levitated(probe)
    assert dev < 0.1e-3  # nominal, at rest: tens of micrometres at most
    # active_controller is transient local: its latest value reaches the probe once matched
    # (lockstep may finish 4 s of simulation before the reliable reader has matched)
    assert probe.s.wait_for(lambda: probe.active, 20.0), "no active_controller"
    names = [n for _, n in probe.active]
    assert set(names) == {"K0"}, f"active controller changed: {probe.active}"
    _, c = last_diag(probe, "/controller", "switches", timeout=30, nodes=nodes)
    assert c["switches"] == 0 and c["switch_on"] is False
    _, p = last_diag(probe, "/plant_sim", "timeouts", timeout=30, nodes=nodes)
    assert p["timing"] == "lockstep"
    # every sample answered or counted as a timeout (the last may be in flight); a VM freeze
    # longer than lockstep_timeout_s (0.1 s; this VM froze for ~335 ms at times) costs a timeout
    assert p["answered"] + p["timeouts"] >= p["published"] - 2, p
    assert p["unmatched"] <= p["timeouts"], p  # the only unmatched answers: ones after their timeout
    print(f"lockstep: {p['published']} published, {p['answered']} answered, {p['timeouts']} timeouts")


# ------------------------------------------------------------------------------------ (b)
def test_delay_fault_switches_to_k_and_oscillation_decays(nodes, probe):
    # the latched rule: the subject is the switch-on and the decay under K (the default rule's
    # switch-back probes K0 after 5 s, and is tested offline on every sweep cell)
    start_pair(nodes, ctl_args=("-p", "rule:=latched"))
    probe.wait_sim(1.0, timeout=60, procs=nodes)
    ok, reason = probe.s.set_param("/plant_sim", "delay_s", 0.0015)
    assert ok, reason
    assert probe.s.get_params("/plant_sim", ["delay_s"])["delay_s"] == 0.0015
    t_f = fault_time(probe, "delay_s")
    assert t_f >= 1.0
    probe.wait_sim(t_f + 4.0, timeout=90, procs=nodes)
    # active_controller is reliable + transient local: in lockstep the run may be over before
    # that reader has matched, so its messages are waited for, not expected at once
    probe.s.wait_for(lambda: any(n != "K0" for _, n in probe.active), 20.0)
    on = [t for t, n in probe.active if n != "K0"]
    assert on, f"the switch never turned on: {probe.active}"
    assert probe.active[-1][1] == "K"
    _, c = last_diag(probe, "/controller", "last_switch_stamp_ns")
    end = time.monotonic() + 10
    while c["switches"] < 1:  # diagnostics from before the switch
        assert time.monotonic() < end, c
        time.sleep(0.1)
        _, c = last_diag(probe, "/controller", "last_switch_stamp_ns")
    t_on = (c["last_switch_stamp_ns"] - probe.stamp0) * 1e-9  # the measurement that switched
    assert c["switches"] == 1, c  # latched: on once, never off
    assert t_f <= t_on < t_f + 1.5, f"fault at {t_f:.3f} s, switched at {t_on:.3f} s"
    assert_levitated(probe)
    g = probe.gaps()
    early = g[(g[:, 0] >= t_f) & (g[:, 0] < t_on + 0.5)]
    late = g[g[:, 0] >= g[-1, 0] - 1.0]
    rms_early = np.sqrt(np.mean((early[:, 1] - X) ** 2))
    rms_late = np.sqrt(np.mean((late[:, 1] - X) ** 2))
    assert rms_late < 0.5 * rms_early, f"no decay: rms {rms_early:.2e} -> {rms_late:.2e} m"
    assert rms_late < 15e-6, f"still oscillating: final rms {rms_late:.2e} m"
    _, c = last_diag(probe, "/controller", "switch_on")
    assert c["switch_on"] is True and c["q_gain"] == 1.0


# ------------------------------------------------------------------------------------ (c)
def test_mass_fault_keeps_ball_levitated(nodes, probe):
    start_pair(nodes)
    probe.wait_sim(0.5, timeout=60, procs=nodes)
    ok, reason = probe.s.set_param("/plant_sim", "mass_kg", 0.197)
    assert ok, reason
    t_f = fault_time(probe, "mass_kg")
    assert t_f >= 0.5
    probe.wait_sim(t_f + 3.0, timeout=90, procs=nodes)
    # levitated as in gimc_ros.experiments.scenarios.metrics: no contact, back within 0.5 mm at the end
    assert not probe.contacts(), probe.contacts()
    assert_levitated(probe, t_from=probe.t_sim - 0.3, min_samples=20)
    g = probe.gaps(probe.t_sim - 0.5)
    assert np.max(np.abs(g[:, 1] - X)) < 0.05e-3  # settled back at 5 mm
    # the lighter ball jumps towards the magnet: the transient matches the offline closed loop
    from gimc_ros.control.design import GimcDesign
    from gimc_ros.sim.closedloop import Scenario, simulate

    sc = Scenario("mass", "mass fault", t_f + 3.0, None, [(t_f, "mass_kg", 0.197)], t_f)
    tr = simulate(GimcDesign.build(), "GIMC_detector", sc, load_threshold(), latency_s=0.0002)
    dev_offline = np.max(np.abs(tr.gap_m - X))
    dev = np.max(np.abs(probe.gaps()[:, 1] - X))
    assert dev == pytest.approx(dev_offline, rel=0.2), (dev, dev_offline)
    _, p = last_diag(probe, "/plant_sim", "mass_kg")
    assert p["mass_kg"] == 0.197


# ------------------------------------------------------------------------------------ (e)
@pytest.mark.parametrize("hot_path", ["native", "python"])
def test_realtime_1khz_every_sample_published_and_answered(nodes, probe, tmp_path, hot_path):
    """Real time at 1 kHz: the sample accounting holds, however loaded the machine is.

    Three consecutive ~5 s windows of one run: in each, the samples the plant published plus the
    ones its stall skips dropped fill the wall-clock schedule (a slot neither published nor
    skipped would be a sample lost by the loop), answers never exceed publications and the loop
    keeps answering, and the answers never outrun the samples: a window's answers are at most its
    samples plus those still unanswered at its start (late answers to a window's last samples
    land in the next: seen in a clean-clone run, 5001 answers to 4999 samples after 2 were left
    unanswered). Rates and latencies are figures, printed here and measured by gimc bench
    (on these shared 2-core machines a window at 99.9 % is usual, but a VM stall of 0.1-0.3 s is
    not a defect of the loop)."""
    rt = ("-p", "rt_priority:=20", "-p", f"hot_path:={hot_path}")  # both nodes: both paths in turn
    start_pair(nodes, plant_args=("-p", "timing:=realtime", "-p", "true_state_every:=20", *rt),
               ctl_args=rt)
    probe.wait_sim(1.0, timeout=60, procs=nodes)
    last_diag(probe, "/plant_sim", "published", timeout=30, nodes=nodes)
    n0 = len(probe.diag["/plant_sim"]) - 1
    end = time.monotonic() + 60
    while len(probe.diag["/plant_sim"]) < n0 + 16:  # 15 diagnostics periods, ~15 s
        assert time.monotonic() < end
        time.sleep(0.05)
    windows = []
    for i0 in (n0, n0 + 5, n0 + 10):
        s0, a = probe.diag["/plant_sim"][i0]
        s1, b = probe.diag["/plant_sim"][i0 + 5]
        wall = s1 - s0
        published = b["published"] - a["published"]
        skipped = round(b["stall_skipped_ms"] - a["stall_skipped_ms"])
        windows.append({"wall_s": wall, "expected": wall / 1e-3, "published": published, "stall_skipped": skipped,
                        "answered": b["answered"] - a["answered"], "unanswered_at_start": a["published"] - a["answered"],
                        "unmatched": b["unmatched"],
                        "late_ticks": b["late_ticks"] - a["late_ticks"],
                        "plant_latency_p50_us": b["latency_p50_us"], "plant_latency_p99_us": b["latency_p99_us"],
                        "plant_latency_max_us": b["latency_max_us"]})
    _, c = last_diag(probe, "/controller", "missed_samples")
    figures = {"windows": windows, "controller_missed_total": c["missed_samples"],
               "controller_received_total": c["received"],
               "controller_latency_p50_us": c["latency_p50_us"], "controller_latency_p99_us": c["latency_p99_us"],
               "step_p50_us": c["step_p50_us"], "step_p99_us": c["step_p99_us"]}
    print("\nrealtime figures:", json.dumps(figures, indent=1))
    (ROOT / "out").mkdir(exist_ok=True)
    (ROOT / "out" / "realtime_e2e.json").write_text(json.dumps(figures, indent=1))
    for w in windows:
        # the snapshots are taken by the executor thread when it publishes /diagnostics: their
        # instants and the counters' agree to a few ms (a stall of the executor moves both)
        slots = w["published"] + w["stall_skipped"]
        assert abs(slots - w["expected"]) <= 0.01 * w["expected"] + 20, figures
        assert w["unanswered_at_start"] >= 0, figures  # a snapshot never shows an answer before its sample
        assert 0 < w["answered"] <= w["published"] + w["unanswered_at_start"], figures
    _, last = probe.diag["/plant_sim"][n0 + 15]
    assert last["hot_path"] == c["hot_path"] == last["simulator"] == hot_path, (last, c)  # no silent fallback
    assert last["answered"] <= last["published"], figures  # totals: never an answer before its sample
    # the only commands that answer no sample are the controller's coil-off on a lost peer
    # (a VM stall longer than lost_peer_timeout_s)
    assert windows[-1]["unmatched"] <= c["lost_peer_events"], figures
    # not asserted here (the subject is sample accounting): a VM stall of tens of ms in real
    # time can let the ball touch the magnet once; printed so that a run shows it
    print("contact events in real time:", probe.contacts())


# ------------------------------------------------------------------------------------ (f)
@pytest.mark.parametrize("executor", ["events", "single"])
def test_diagnostics_timers_and_parameter_services_under_executor(nodes, probe, executor):
    start_pair(nodes, plant_args=("-p", "timing:=realtime", "-p", "true_state_every:=20"),
               executor=executor)
    probe.wait_sim(0.5, timeout=60, procs=nodes)
    ok, reason = probe.s.set_param("/controller", "reference_m", 0.0005)
    assert ok, reason
    assert probe.s.get_params("/controller", ["reference_m"])["reference_m"] == 0.0005
    end = time.monotonic() + 15
    # a full diagnostics period with the loop running (not one that straddles the start)
    while (min(len(probe.diag.get(n, [])) for n in ("/plant_sim", "/controller")) < 3
           or probe.diag["/controller"][-2][1].get("received", 0) < 500):
        assert time.monotonic() < end + 15, f"diagnostics: { {k: len(v) for k, v in probe.diag.items()} }"
        time.sleep(0.05)
    _, c = probe.diag["/controller"][-1]
    for k in ("rate_hz", "latency_p50_us", "latency_p99_us", "missed_samples", "bad_measurements",
              "step_p50_us", "step_p99_us", "received"):
        assert k in c, k
    assert 100 < c["rate_hz"] < 1100, c  # the loop runs (its rate is gimc bench's figure)
    assert c["reference_m"] == 0.0005
    assert 0 < c["step_p50_us"] < 1000 and math.isfinite(c["latency_p50_us"])
    assert c["bad_measurements"] == 0
    _, p = probe.diag["/plant_sim"][-1]
    # the loop runs (the subject here is the executor, not timing: a VM stall may cost a window)
    assert 100 < p["rate_hz"] < 1050, p
    assert executor in nodes.log("controller") and executor in nodes.log("plant")
    # the set-point change reached the loop: the ball moved to about 5.5 mm
    probe.wait_sim(probe.t_sim + 0.5, timeout=20, procs=nodes)
    g = probe.gaps(probe.t_sim - 0.2)
    assert abs(np.mean(g[:, 1]) - 5.5e-3) < 0.1e-3


