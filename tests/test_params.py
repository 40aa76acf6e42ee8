"""Parameter ranges pinned by an independent table (written from the paper, the README and the
physics, not from gimc_ros.ros.specs), boundary values both sides, and descriptors that say
exactly what the validators accept. No ROS processes: the end-to-end refusals through the real
parameter service are tests/test_param_refusals.py."""
from __future__ import annotations

import math

import pytest

from gimc_ros.control.design import load_threshold
from gimc_ros.ros.specs import controller_specs, plant_specs

# name: (low, high, low open, runtime); why each range is what it is, in the last column
EXPECTED = {
    "plant_sim": {
        "rate_hz": (100.0, 20000.0, False, False),  # timing benchmarks only
        "lockstep_timeout_s": (1e-3, 10.0, False, False),
        "lockstep_latency_s": (0.0, 0.01, False, True),
        "seed": (0, 2**31 - 1, False, False),  # a ROS integer the generator takes
        "true_state_every": (1, 1000, False, False),
        "wait_for_subscribers": (1, 100, False, False),
        "rt_priority": (0, 99, False, False),  # SCHED_FIFO's range
        "mass_kg": (0.05, 2.0, False, True),  # Table I 0.357, Table II 0.197
        "delay_s": (0.0, 0.01, False, True),  # stability experiment: 1.5e-3
        "noise_std_m": (0.0, 1e-4, False, True),
        "force_disturbance_N": (-5.0, 5.0, False, True),  # m g = 3.5 N
        "sensor_gain": (0.5, 1.5, False, True),
        "sensor_bias_m": (-2e-3, 2e-3, False, True),
        "coil_gain": (0.3, 1.5, False, True),
    },
    "controller": {
        "threshold": (0.0, 1e-2, True, True),  # J_th > 0 (7)
        "reference_m": (-2e-3, 3e-3, False, True),  # the 1 mm step fits; the ball stays off the stops
        "ramp_s": (0.0, 10.0, False, True),
        "rt_priority": (0, 99, False, False),
        "stale_after_s": (0.002, 0.5, False, False),
        "lost_peer_timeout_s": (0.002, 1.0, False, False),
        "diagnostics_period_s": (0.1, 60.0, False, False),
        "energy_threshold": (0.0, 1e-6, True, False),
        "evidence_hold_s": (0.0, 2.0, False, False),
    },
}
CHOICES = {"timing": {"realtime", "lockstep"}, "mode": {"auto", "k0", "k"},
           "switch_init": {"running", "q_reset", "k_reset", "bumpless"}, "detector": {"combined", "residual"},
           "rule": {"memoryless", "latched", "hysteresis", "backoff", "evidence"},
           "hot_path": {"native", "python"}}  # both nodes


def specs():
    return {"plant_sim": {s.name: s for s in plant_specs()},
            "controller": {s.name: s for s in controller_specs(load_threshold())}}


@pytest.mark.parametrize("node,name", [(n, p) for n, t in EXPECTED.items() for p in t])
def test_range_matches_the_independent_table_at_both_boundaries(node, name):
    s = specs()[node][name]
    lo, hi, lo_open, runtime = EXPECTED[node][name]
    assert (s.lo, s.hi, s.lo_open, not s.read_only) == (lo, hi, lo_open, runtime)
    if s.kind == "int":
        assert s.check(lo) is None and s.check(hi) is None
        for bad in (lo - 1, hi + 1):
            assert s.check(bad) and str(bad) in s.check(bad) and f"[{lo}, {hi}]" in s.check(bad)
        return
    assert s.check(float(hi)) is None
    assert s.check(math.nextafter(float(hi), math.inf)) is not None
    below = math.nextafter(float(lo), -math.inf)
    assert s.check(below) is not None
    if lo_open:
        assert s.check(float(lo)) is not None and s.check(math.nextafter(float(lo), math.inf)) is None
    else:
        assert s.check(float(lo)) is None


@pytest.mark.parametrize("name", sorted(CHOICES))
def test_choices_match(name):
    assert any(name in specs()[node] for node in ("plant_sim", "controller")), name
    for node in ("plant_sim", "controller"):
        if name in specs()[node]:
            assert set(specs()[node][name].choices) == CHOICES[name], node
            assert specs()[node][name].check("nope") is not None


def test_descriptors_say_exactly_what_the_validators_accept():
    for node in specs().values():
        for s in node.values():
            d = s.descriptor()
            if s.kind == "float" and s.lo is not None:
                r = d.floating_point_range[0]
                assert s.check(r.from_value) is None and s.check(r.to_value) is None, s.name
                assert s.check(math.nextafter(r.from_value, -math.inf)) is not None, s.name
                assert s.check(math.nextafter(r.to_value, math.inf)) is not None, s.name
            elif s.kind == "int" and s.lo is not None:
                r = d.integer_range[0]
                assert isinstance(r.from_value, int) and s.check(r.from_value) is None and s.check(r.to_value) is None
                assert s.check(r.from_value - 1) is not None and s.check(r.to_value + 1) is not None
                assert "e+" not in s.allowed(), s.allowed()  # integers shown as integers
            assert d.read_only == s.read_only
