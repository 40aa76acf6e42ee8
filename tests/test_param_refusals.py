"""Parameters refused and applied, on real processes over real DDS: each runtime parameter's bad
values (``bad_values``: NaN, infinities, wrong types, out of range, built per spec) and the
hand-written rows below, which pin the real ranges (from the paper and docs/parameters.md, not
from the specs), refused with the value and the range and the old value kept; params files in
any namespace; the `gimc param` CLI's exit codes."""
from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml
from liveloop import X, start_pair

from gimc_ros.control.design import load_threshold

ROOT = Path(__file__).resolve().parents[1]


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


