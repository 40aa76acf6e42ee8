"""End-to-end: plant_sim_node and controller_node as real processes over real DDS (Fast DDS,
LOCALHOST discovery, one ROS_DOMAIN_ID per test). Lockstep wherever the subject is not timing,
so the results do not depend on the machine load; one real-time run at 1 kHz."""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from gimc_ros.control.design import load_threshold

X = 5e-3
ROOT = Path(__file__).resolve().parents[1]
#: lockstep runs as fast as the round trip: the plant also waits for the probe (a second gap
#: subscriber), so the probe is matched before sample 0 and sees the whole run
LOCKSTEP = ("-p", "timing:=lockstep", "-p", "true_state_every:=5", "-p", "wait_for_subscribers:=2")


def start_pair(nodes, plant_args=LOCKSTEP, ctl_args=(), executor="single"):
    nodes.start("plant", *plant_args, executor=executor)
    nodes.start("controller", *ctl_args, executor=executor)


def assert_levitated(probe, t_from=0.0, min_samples=100):
    g = probe.gaps(t_from)
    assert len(g) > min_samples, f"only {len(g)} true_state samples"
    dev = np.max(np.abs(g[:, 1] - X))
    assert dev < 0.5e-3, f"gap left 5 mm +- 0.5 mm: max deviation {dev * 1e3:.3f} mm"
    assert not probe.contacts(), f"contact events: {probe.contacts()}"
    return dev


def last_diag(probe, node, key=None, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with probe.lock:
            lst = list(probe.diag.get(node, []))
        if lst and (key is None or key in lst[-1][1]):
            return lst[-1]
        time.sleep(0.05)
    raise AssertionError(f"no /diagnostics from {node} within {timeout} s (have {list(probe.diag)})")


def fault_time(probe, name, timeout=20.0):
    """Simulation time at which the plant applied the change (its 'param' event). In lockstep
    the simulation runs faster than the wall clock, so this is later than the request by a
    load-dependent amount: everything after it is measured from this time."""
    end = time.monotonic() + timeout
    while True:
        with probe.lock:
            ev = [e for e in probe.events if e.get("kind") == "param" and e.get("name") == name]
        if ev:
            return ev[-1]["t_s"]
        assert time.monotonic() < end, f"no 'param' event for {name}: {probe.events}"
        time.sleep(0.02)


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
    _, c = last_diag(probe, "/controller", "switches")
    assert c["switches"] == 0 and c["switch_on"] is False
    _, p = last_diag(probe, "/plant_sim", "timeouts")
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


# ------------------------------------------------------------------------------------ (d)
PLANT_BAD = [
    ("mass_kg", -0.3, ["-0.3", "[0.05, 2]"]),
    ("mass_kg", float("nan"), ["nan", "[0.05, 2]"]),
    ("mass_kg", float("inf"), ["inf", "[0.05, 2]"]),
    ("mass_kg", 5.0, ["5.0", "[0.05, 2]"]),
    ("mass_kg", "heavy", ["'heavy'", "[0.05, 2]", "str"]),
    ("mass_kg", 1, ["1", "[0.05, 2]", "int"]),
    ("delay_s", 0.02, ["0.02", "[0, 0.01]"]),
    ("delay_s", -1e-3, ["-0.001", "[0, 0.01]"]),
    ("noise_std_m", 1.0, ["1.0", "[0, 0.0001]"]),
    ("force_disturbance_N", float("-inf"), ["-inf", "[-5, 5]"]),
    ("sensor_gain", float("nan"), ["nan", "[0.5, 1.5]"]),
    ("sensor_gain", 3.0, ["3.0", "[0.5, 1.5]"]),
    ("sensor_bias_m", 0.01, ["0.01", "[-0.002, 0.002]"]),
    ("coil_gain", 0.0, ["0.0", "[0.3, 1.5]"]),
    ("coil_gain", 1e300, ["1e+300", "[0.3, 1.5]"]),
    ("timing", "realtime", ["read-only"]),
    ("rate_hz", 2000.0, ["read-only"]),
]
CTL_BAD = [
    ("mode", "turbo", ["'turbo'", "'auto', 'k0', 'k'"]),
    ("mode", 3, ["3", "'auto', 'k0', 'k'"]),
    ("threshold", 0.0, ["0.0", "(0, 0.01]"]),
    ("threshold", -1e-5, ["-1e-05", "(0, 0.01]"]),
    ("threshold", float("nan"), ["nan", "(0, 0.01]"]),
    ("reference_m", 0.01, ["0.01", "[-0.002, 0.003]"]),
    ("rule", "sometimes", ["'sometimes'", "'memoryless', 'latched', 'hysteresis'"]),
    ("ramp_s", float("inf"), ["inf", "[0, 10]"]),
    ("ramp_s", True, ["True", "[0, 10]"]),
    ("switch_init", "maybe", ["'maybe'", "'running', 'q_reset', 'k_reset'"]),
    ("lost_peer_timeout_s", 0.3, ["read-only"]),
]


def bad_values(spec):
    """The matrix of issue 5 for one parameter: negative, zero (where invalid), NaN, +-inf,
    wrong types, below / above the range and absurdly large, as (class, value) pairs."""
    wrong = [("wrong type str", "abc"), ("wrong type bool", True), ("wrong type array", [1.0, 2.0])]
    if spec.kind == "float":
        lo, hi = spec.lo, spec.hi
        span = hi - lo
        out = [("nan", float("nan")), ("+inf", float("inf")), ("-inf", float("-inf")),
               ("below range", lo - span), ("above range", hi + span),
               ("absurdly large", 1e300), ("absurdly negative", -1e300), ("wrong type int", 1)]
        if lo >= 0:
            out.append(("negative", -hi))
        if lo > 0 or (lo == 0 and spec.lo_open):
            out.append(("zero", 0.0))
        return out + wrong
    if spec.kind == "int":
        out = [("below range", int(spec.lo) - 1), ("above range", int(spec.hi) + 1),
               ("absurdly large", 2 ** 62), ("wrong type float", 1.5), ("nan", float("nan"))]
        if spec.lo >= 0:
            out.append(("negative", -5))
        return out + wrong
    if spec.kind == "str":
        return [("not a choice", "bogus"), ("empty", ""), ("wrong type int", 3), ("wrong type float", 1.5),
                ("nan", float("nan")), ("wrong type bool", True), ("wrong type array", ["auto"])]
    assert spec.kind == "bool", spec
    return [("wrong type str", "yes"), ("wrong type int", 1), ("wrong type float", 0.0), ("nan", float("nan"))]


def test_invalid_parameters_refused_with_reason_and_old_value_kept(nodes, probe):
    """Every parameter of both nodes against the whole matrix of bad values, through the real
    SetParameters service; each refusal names the value and the allowed range, and a get
    afterwards shows the old value. Read-only ones are refused as read-only."""
    from gimc_ros.ros.specs import controller_specs, plant_specs

    start_pair(nodes)
    probe.wait_sim(0.2, timeout=60, procs=nodes)
    tried = {}
    for node, specs, spot in (("/plant_sim", plant_specs(), PLANT_BAD),
                              ("/controller", controller_specs(load_threshold()), CTL_BAD)):
        names = [sp.name for sp in specs]
        before = probe.s.get_params(node, names)
        for sp in specs:
            if sp.read_only:
                cases = [("read-only", sp.default)]
            else:
                cases = bad_values(sp)
            for cls, value in cases:
                ok, reason = probe.s.set_param(node, sp.name, value)
                what = f"{node} {sp.name} = {value!r} ({cls})"
                assert not ok, f"{what} was accepted"
                assert sp.name in reason, f"{what}: name not in {reason!r}"
                if sp.read_only:
                    assert "read-only" in reason, f"{what}: {reason!r}"
                    continue
                assert repr(value) in reason, f"{what}: value not named in {reason!r}"
                assert sp.allowed() in reason, f"{what}: range {sp.allowed()!r} not in {reason!r}"
                if cls.startswith("wrong type"):
                    assert f"got type {type(value).__name__}" in reason, f"{what}: {reason!r}"
            tried[(node, sp.name)] = len(cases)
            assert probe.s.get_params(node, [sp.name]) == {sp.name: before[sp.name]}, \
                f"{node} {sp.name} changed after refusals"
        # the hand-written spot checks pin the exact wording of a few reasons
        for name, value, must in spot:
            ok, reason = probe.s.set_param(node, name, value)
            assert not ok, f"{node} {name} = {value!r} was accepted"
            for m in must:
                assert m in reason, f"{node} {name}={value!r}: {m!r} not in reason {reason!r}"
        assert probe.s.get_params(node, names) == before, f"{node}: refused values changed parameters"
    runtime = sum(n for (node, name), n in tried.items() if n > 1)
    print(f"parameter matrix: {len(tried)} parameters, {sum(tried.values())} refused values "
          f"({runtime} on runtime parameters)")
    # the same path accepts a valid value, and the nodes are still running
    ok, reason = probe.s.set_param("/controller", "mode", "k0")
    assert ok, reason
    assert probe.s.get_params("/controller", ["mode"])["mode"] == "k0"
    ok, reason = probe.s.set_param("/plant_sim", "noise_std_m", 1e-6)
    assert ok, reason
    nodes.alive()


def test_params_files_apply_in_any_namespace(nodes, probe, tmp_path):
    """The shipped params files (keyed '/**') apply to a rig started under -r __ns:=/rig2, and a
    modified copy proves the values come from the file; the rig levitates there."""
    plant_yaml = yaml.safe_load((ROOT / "params/plant_sim.yaml").read_text())["/**"]["ros__parameters"]
    ctl_yaml = yaml.safe_load((ROOT / "params/controller.yaml").read_text())["/**"]["ros__parameters"]
    mod = dict(plant_yaml, timing="lockstep", seed=7, noise_std_m=3e-6, lockstep_latency_s=0.0003,
               true_state_every=5)
    f = tmp_path / "plant.yaml"
    f.write_text(yaml.safe_dump({"/**": {"ros__parameters": mod}}))
    ns = ("-r", "__ns:=/rig2")
    nodes.start("plant", *ns, "--params-file", str(f))
    nodes.start("controller", *ns, "--params-file", str(ROOT / "params/controller.yaml"))
    got = probe.s.get_params("/rig2/plant_sim", sorted(mod), timeout=20)
    assert got == mod
    got = probe.s.get_params("/rig2/controller", sorted(ctl_yaml) + ["threshold"], timeout=20)
    assert {k: got[k] for k in ctl_yaml} == ctl_yaml
    assert got["threshold"] == pytest.approx(load_threshold())
    # nothing of the rig is on the root namespace: the probe's relative topics stay silent, and
    # the rig's own diagnostics show it levitating at 1 s of simulated time and beyond
    end = time.monotonic() + 60
    while True:
        nodes.alive()
        with probe.lock:
            d = [v for _, v in probe.diag.get("/rig2/plant_sim", [])]
        if d and d[-1]["t_sim_s"] > 1.0:
            break
        assert time.monotonic() < end, "rig2's plant did not reach t_sim = 1 s"
        time.sleep(0.1)
    assert abs(d[-1]["gap_m"] - X) < 0.5e-3 and d[-1]["contact"] == "none", d[-1]
    assert not probe.states, "rig2 published on the root namespace"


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
    last_diag(probe, "/plant_sim", "published")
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


# ------------------------------------------------------------------------------- gimc CLI
def _cli(args, domain, timeout):
    import subprocess
    import sys

    from conftest import node_env

    return subprocess.run([sys.executable, "-m", "gimc_ros.cli", *args], env=node_env(domain),
                          capture_output=True, text=True, timeout=timeout, start_new_session=True)


def test_cli_param_get_set_and_refusal_exit_codes(nodes, ros_domain):
    start_pair(nodes)
    r = _cli(["param", "set", "/plant_sim", "delay_s", "0.001", "--timeout", "20"], ros_domain, 60)
    assert r.returncode == 0, r.stdout + r.stderr
    r = _cli(["param", "get", "/plant_sim", "delay_s"], ros_domain, 60)
    assert r.returncode == 0 and "0.001" in r.stdout, r.stdout + r.stderr
    r = _cli(["param", "set", "/plant_sim", "mass_kg", "nan"], ros_domain, 60)
    assert r.returncode == 1 and "nan" in r.stderr and "[0.05, 2]" in r.stderr, r.stdout + r.stderr
    r = _cli(["param", "set", "/controller", "mode", "turbo"], ros_domain, 60)
    assert r.returncode == 1 and "'turbo'" in r.stderr, r.stdout + r.stderr
    r = _cli(["echo", "gap", "--count", "3", "--timeout", "20"], ros_domain, 60)
    assert r.returncode == 0 and r.stdout.count("range=") == 3, r.stdout + r.stderr


@pytest.mark.parametrize("after_s", [0.5, 3.0])
def test_cli_up_stops_both_nodes_on_sigterm(ros_domain, after_s):
    """``timeout``/``kill`` of ``gimc up`` stops its nodes, as Ctrl-C does (they run in their own
    process groups, so nothing else would: before the fix a killed ``up`` left both nodes running),
    and cleanly (exit 0) also while they are still starting: a signal during a node's start-up
    used to exit 2 (rclpy shut down under its constructor), seen in a CI run on a loaded machine."""
    import re
    import signal
    import subprocess
    import sys

    from conftest import node_env

    up = subprocess.Popen([sys.executable, "-m", "gimc_ros.cli", "up", "--domain", str(ros_domain)],
                          env=node_env(ros_domain), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          start_new_session=True)
    pids = []
    try:
        line = up.stdout.readline()
        pids = [int(x) for x in re.findall(r"pid (\d+)", line)]
        assert len(pids) == 2, line
        time.sleep(after_s)
        assert all(_alive(p) for p in pids), "a node ended by itself"
        up.send_signal(signal.SIGTERM)
        assert up.wait(30) == 0, up.stdout.read()
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in pids), f"nodes {pids} still running after gimc up got SIGTERM"
    finally:
        for pid in [up.pid] * (up.poll() is None) + [p for p in pids if _alive(p)]:
            os.killpg(pid, signal.SIGKILL)


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_controller_lifecycle_through_the_standard_services(nodes, probe):
    """autostart:=false: unconfigured and silent; configure -> inactive (still silent: the plant waits
    in its warm-up, sample 0 not yet taken); activate
    -> commands flow and the plant's ball is held; deactivate -> a coil-off command, 'SAFE', no
    more commands; a transition that is not allowed from a state is refused."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    def state():
        return probe.s.call(GetState, "/controller/get_state", GetState.Request(), 20).current_state.label

    def change(tid):
        return probe.s.call(ChangeState, "/controller/change_state",
                            ChangeState.Request(transition=Transition(id=tid)), 20).success

    cmds = []
    probe.s.subscribe("coil_current", lambda m: cmds.append((time.monotonic(), m.effort[0])))
    nodes.start("controller", "-p", "autostart:=false")
    nodes.start("plant", "-p", "timing:=realtime", "-p", "true_state_every:=5")
    assert state() == "unconfigured"
    assert not change(Transition.TRANSITION_ACTIVATE)  # not from unconfigured
    assert change(Transition.TRANSITION_CONFIGURE) and state() == "inactive"
    time.sleep(1.5)  # an inactive controller answers nothing: the plant stays in its warm-up
    assert not cmds, f"{len(cmds)} commands while not active"
    assert not probe.t_sim > 0.0, f"the plant ran to t = {probe.t_sim} s without an answering controller"
    assert change(Transition.TRANSITION_ACTIVATE) and state() == "active"
    probe.wait_sim(0.5, timeout=60, procs=nodes)  # now sample 0 and on
    assert probe.s.wait_for(lambda: len(cmds) > 500, 20.0), f"only {len(cmds)} commands when active"
    n_active = len(cmds)
    assert change(Transition.TRANSITION_DEACTIVATE) and state() == "inactive"
    t_off = time.monotonic()
    time.sleep(0.5)
    after = [c for t, c in cmds if t > t_off + 0.05]
    assert after == [] or set(after) == {0.0}, after[:5]  # at most the coil-off command itself
    assert any(c == 0.0 for _, c in cmds[n_active - 5:]), "no coil-off command at deactivate"
    assert probe.s.wait_for(lambda: probe.active and probe.active[-1][1] == "SAFE", 10.0), probe.active
    assert change(Transition.TRANSITION_CLEANUP) and state() == "unconfigured"
    nodes.alive()
