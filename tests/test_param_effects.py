"""Every runtime parameter of both nodes shown to take effect on the running loop (issue 14,
item 2): each is set through the real SetParameters service on real plant_sim_node and
controller_node processes over DDS, and the test asserts a change of a topic (or of a
diagnostic the loop computes) with a direction and a rough size, predicted independently:
from the force law (8)-(9) with Table I's constants written out in tests/effects_tap.py (not imported from gimc_ros), from the
documented timing model, or from the parameter's documented meaning (docs/parameters.md).

One node pair for the module (tests/effects_rig.py) (lockstep: deterministic in sample count, whatever the load
of the machine); every check starts from the defaults and a reset of both nodes (``~/reset``).
Topics are read by one thread of the test (a wait set over raw subscriptions, no executor) and
indexed by sample k = (stamp - stamp of sample 0) / 1 ms, so the measured gap, the true state
and the command of the same sample join exactly. No latency or rate thresholds anywhere.

``test_every_runtime_parameter_has_an_effect_check`` enumerates the non-read-only specs of both
nodes: a new runtime parameter without a check here or in tests/test_switch_params.py fails it.
The switching parameters' checks are in tests/test_switch_params.py.
"""
from __future__ import annotations

import numpy as np
import pytest
import test_switch_params  # noqa: F401 - its checks register in EFFECT_CHECKS too
from effects_rig import command_lag, dominant, eff_current, nanmean, predicted_lag, rig_for_module, runtime_params, switch_values
from effects_tap import EFFECT_CHECKS, I_NOM, X, effect, eq_current


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    yield from rig_for_module(tmp_path_factory)


def test_every_runtime_parameter_has_an_effect_check():
    """Static: a runtime (not read-only) parameter added to either node's specs without an
    effect check in this module or tests/test_switch_params.py fails here; so does a check for a parameter that is no longer
    runtime."""
    have = set(EFFECT_CHECKS)
    want = runtime_params()
    assert want - have == set(), f"runtime parameters without an effect check: {sorted(want - have)}"
    assert have - want == set(), f"effect checks for parameters that are not runtime: {sorted(have - want)}"


# ------------------------------------------------------------------------------------ nominal
BASE = {}  #: the nominal loop's figures, for the checks that compare with it


def test_nominal_baseline(rig):
    """The reference every check is compared with: at the defaults the ball is held at X, the
    magnetic force balances m g (the force law at Table I), the sensor noise is the default 2 um,
    the command of sample k is on the coil at t_{k+1} (0.2 ms latency), K0 is the controller."""
    k0 = rig.reset(settle_s=0.3)
    w = rig.window(k0 + 300, k0 + 1000)
    BASE["mean_i"] = nanmean(w["i"])
    assert abs(nanmean(w["x"]) - X) < 20e-6
    assert eff_current(w) == pytest.approx(I_NOM, rel=0.01)
    assert np.nanstd(w["y"] - w["x"]) == pytest.approx(2e-6, rel=0.2)
    assert dominant(command_lag(rig, k0 + 300, k0 + 1000)) == predicted_lag(0.0002, 0.0)
    assert not switch_values(w).any()
    rig.wait_for(lambda: rig.last_active() == "K0", "active_controller K0")


# ------------------------------------------------------------------------------------ plant: sensor
@effect(("/plant_sim", "sensor_bias_m"))
def test_sensor_bias_moves_the_true_gap_by_minus_the_bias(rig):
    """measured = x + b: the loop holds the measured gap at X, so the true gap goes to X - b.
    b = -0.4 mm (the ball moves down, away from the magnet). Catches: a bias not added to the
    measurement (the true gap would stay at X), a bias of the wrong sign (X - 0.4 mm)."""
    rig.reset()
    b = -0.4e-3
    k = rig.set_plant("sensor_bias_m", b)
    w = rig.window(k + 600, k + 1300)
    assert nanmean(w["x"]) - X == pytest.approx(-b, rel=0.1)
    assert nanmean(w["y"]) == pytest.approx(X, abs=20e-6)  # what the loop regulates


@effect(("/plant_sim", "sensor_gain"))
def test_sensor_gain_moves_the_true_gap_to_x_over_gain(rig):
    """measured = g x: the loop holds g x at X, so x = X / g = 5.556 mm for g = 0.9 (down).
    Catches: a gain not applied (x stays at 5 mm), applied as a division (x = 0.9 X)."""
    rig.reset()
    g = 0.9
    k = rig.set_plant("sensor_gain", g)
    w = rig.window(k + 600, k + 1300)
    assert nanmean(w["x"]) - X == pytest.approx(X / g - X, rel=0.1)
    assert nanmean(w["y"]) == pytest.approx(X, abs=20e-6)


@effect(("/plant_sim", "noise_std_m"))
def test_noise_std_is_the_spread_of_measured_minus_true_gap(rig):
    """The measured gap of sample k minus the true gap of the same sample is the sensor noise:
    its standard deviation is the set value (20 um; 2 um at the default, test_nominal_baseline),
    its mean zero. Catches: noise_std_m ignored (2 um), scaled wrongly, or biased."""
    rig.reset()
    s = 20e-6
    k = rig.set_plant("noise_std_m", s)
    w = rig.window(k, k + 700)
    d = w["y"] - w["x"]
    d = d[np.isfinite(d)]
    assert len(d) >= 100
    assert float(np.std(d)) == pytest.approx(s, rel=0.2)
    assert abs(float(np.mean(d))) < 0.2 * s


# ------------------------------------------------------------------------------------ plant: force law
def _current_after(rig, name, value):
    rig.reset()
    k = rig.set_plant(name, value)
    # after the fault: K0's transient, the switch to K (the detector armed) and K's transient
    w = rig.window(k + 600, k + 1300)
    # the loop integrates: the ball is back at X, so the force law alone sets the current
    assert nanmean(w["x"]) == pytest.approx(X, abs=20e-6)
    return w


def _assert_current(w, predicted):
    """The magnetic force balances the new load: the effective current within 10 % of the
    predicted change from the nominal one, the plain mean current within 20 % of it."""
    change = predicted - I_NOM
    assert eff_current(w) - I_NOM == pytest.approx(change, rel=0.1), (eff_current(w), predicted)
    assert nanmean(w["i"]) - BASE.get("mean_i", I_NOM) == pytest.approx(change, rel=0.2)


@effect(("/plant_sim", "force_disturbance_N"))
def test_force_disturbance_raises_the_current_as_the_force_law_says(rig):
    """F = +1 N pushes the ball down: held at X, k (i/(X+x0))^2 = m g + F, i = 0.6055 A
    (+0.0715 A). Catches: F ignored (0.534 A), F of the wrong sign (0.4515 A)."""
    w = _current_after(rig, "force_disturbance_N", 1.0)
    _assert_current(w, eq_current(force=1.0))


@effect(("/plant_sim", "mass_kg"))
def test_mass_scales_the_current_like_its_square_root(rig):
    """m = 0.45 kg, the ball held at X: k (i/(X+x0))^2 = m g, i = I sqrt(m / m0) = 0.5997 A
    (+0.0656 A). Catches: the mass ignored (0.534 A), or a force law other than (8)-(9)
    (e.g. i linear in m: 0.673 A)."""
    w = _current_after(rig, "mass_kg", 0.45)
    _assert_current(w, eq_current(mass=0.45))


@effect(("/plant_sim", "coil_gain"))
def test_coil_gain_scales_the_current_like_one_over_its_square_root(rig):
    """c = 0.8 (a coil 20 % weaker): c k (i/(X+x0))^2 = m g, i = I / sqrt(c) = 0.5971 A
    (+0.063 A). Catches: the coil gain ignored, or applied to the current (i = I / c: 0.668 A)."""
    w = _current_after(rig, "coil_gain", 0.8)
    _assert_current(w, eq_current(coil=0.8))


# ------------------------------------------------------------------------------------ plant: timing
@effect(("/plant_sim", "delay_s"))
def test_delay_puts_an_older_command_on_the_coil(rig):
    """delay_s = 1 ms on top of the 0.2 ms lockstep latency: the command of sample k takes effect
    1.2 ms after t_k, so at t_j the coil carries the command of sample j - 2 (nominal: j - 1).
    Catches: the delay ignored (lag 1), applied twice or in samples instead of seconds (lag >= 3)."""
    rig.reset()
    k = rig.set_plant("delay_s", 0.001)
    assert dominant(command_lag(rig, k + 20, k + 520)) == predicted_lag(0.0002, 0.001) == 2


@effect(("/plant_sim", "lockstep_latency_s"))
def test_lockstep_latency_puts_an_older_command_on_the_coil(rig):
    """lockstep_latency_s = 1.1 ms (no delay): the command of sample k takes effect 1.1 ms after
    t_k: at t_j the coil carries the command of sample j - 2. Catches: the runtime value ignored
    (the start-up 0.2 ms kept: lag 1)."""
    rig.reset()
    rig.set("/plant_sim", "lockstep_latency_s", 0.0011)
    k = rig.fence()
    assert dominant(command_lag(rig, k + 20, k + 520)) == predicted_lag(0.0011, 0.0) == 2


# ------------------------------------------------------------------------------------ controller
@effect(("/controller", "reference_m"))
def test_reference_moves_the_true_gap_to_x_plus_reference(rig):
    """reference_m = +0.5 mm: the set-point is X + 0.5 mm (positive = bigger gap, down), so the
    true gap goes to 5.5 mm and the measured one with it. Catches: the reference ignored, of the
    wrong sign (4.5 mm), or in other units."""
    rig.reset()
    k = rig.set_ctl("reference_m", 0.5e-3)
    w = rig.window(k + 500, k + 1200)
    assert nanmean(w["x"]) - X == pytest.approx(0.5e-3, rel=0.1)
    assert nanmean(w["y"]) - X == pytest.approx(0.5e-3, rel=0.1)


