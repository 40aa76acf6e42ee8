"""The controller's switching parameters shown to take effect on the running loop (issue 14,
item 2): threshold, mode, rule, detector, ramp_s, switch_init, each set through the real
SetParameters service on real processes over DDS, the switch read from ``switch_state`` and the
command (tests/effects_rig.py). The plant's and the loop's parameters: tests/test_param_effects.py."""
from __future__ import annotations

import math

import numpy as np
import pytest
from effects_rig import assert_switch, rig_for_module
from effects_tap import I_NOM, TS_S, effect, eq_current


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    yield from rig_for_module(tmp_path_factory)


ARM = 500  #: the detector is armed 0.5 s after a reset (start-up transients are not faults)
MARGIN = 10  #: samples: the residual and switch_state are indexed by the sample of the command


@effect(("/controller", "threshold"))
def test_a_tiny_threshold_switches_the_nominal_loop(rig):
    """J_th = 1e-9 m, far below |r| of the nominal loop (~2e-6, with the 2 um noise; the
    baseline stays on K0 at the calibrated J_th): the detector alarms on every sample, so the switch goes
    on as soon as it is armed (0.5 s after the reset) and stays: switch_state true,
    active_controller K, /diagnostics cause 'residual'. Catches: the threshold ignored (K0 all
    along on the nominal plant)."""
    k0 = rig.reset(settle_s=0.1)
    n0 = rig.n_diag("/controller")
    k = rig.set_ctl("threshold", 1e-9)
    k_on = max(k, k0 + ARM) + MARGIN
    assert_switch(rig, k_on, k_on + 500, on=True, why=f"(reset in effect by sample {k0}, J_th by {k})")
    rig.wait_for(lambda: rig.last_active() == "K", "active_controller K")
    d = rig.diag_after("/controller", n0, "switch_on", lambda d: d["switch_on"] is True and d["threshold"] == 1e-9)
    assert d["last_cause"] == "residual", d


@effect(("/controller", "mode"))
def test_mode_k0_never_switches_and_mode_k_always_applies_q(rig):
    """mode k0: q is never applied, even with the detector alarming on every sample (J_th =
    1e-9, which switches the nominal loop in auto): switch_state stays false, active_controller
    K0. mode k: q always applied, even with no alarm possible (J_th = 1e-2), from the next
    sample on: switch_state true, active_controller K, q gain 1. Catches: mode ignored either
    way (auto would switch in the first case and not in the second)."""
    k0 = rig.reset(settle_s=0.1)
    rig.set("/controller", "mode", "k0")
    k = rig.set_ctl("threshold", 1e-9)
    k1 = max(k, k0 + ARM)
    assert_switch(rig, k1, k1 + 900, on=False)
    n0 = rig.n_diag("/controller")
    d = rig.diag_after("/controller", n0, "q_gain", lambda d: d["mode"] == "k0" and d["threshold"] == 1e-9)
    assert d["q_gain"] == 0.0 and d["switch_on"] is False and d["active_controller"] == "K0", d
    rig.set("/controller", "threshold", 1e-2)
    n0 = rig.n_diag("/controller")
    k = rig.set_ctl("mode", "k")
    assert_switch(rig, k + MARGIN, k + 700, on=True)
    rig.wait_for(lambda: rig.last_active() == "K", "active_controller K")
    d = rig.diag_after("/controller", n0, "q_gain", lambda d: d["mode"] == "k")
    assert d["q_gain"] == 1.0 and d["switch_on"] is True and d["active_controller"] == "K", d


@effect(("/controller", "rule"))
def test_rules_latched_evidence_and_memoryless(rig):
    """The switch rule on the nominal loop, with an alarm on every sample (J_th = 1e-9) that is
    then taken away (J_th back to the calibrated value, which the nominal |r| never reaches),
    as docs/detection.md and the parameter's description say:
    latched: on at the first alarm and still on 1.2 s after the alarm has gone (until a reset);
    evidence (the default): back to K0 once the residual has been quiet (< J_th / 2) for
    quiet_s = 0.5 s after the alarm went: the switch-off 0.5 s (0.45-0.55 s) after the change;
    memoryless (the paper): on exactly while |r| > J_th: off at the first sample without the
    alarm.
    Catches: any of the three ignored (latched behaving as evidence switches off after 0.5 s;
    evidence as memoryless at once, as latched never; memoryless as either late or never)."""
    from gimc_ros.control.design import load_threshold

    jth = load_threshold()

    def off_after_alarm_goes():
        """J_th back to the calibrated value; the sample at which the switch went off (from
        /diagnostics: the stamp of the measurement that switched), and samples before and
        after which the change was made."""
        n0 = rig.n_diag("/controller")
        kb = rig.fence()
        ka = rig.set_ctl("threshold", jth)
        d = rig.diag_after("/controller", n0, "last_switch_stamp_ns", lambda d: d["switch_on"] is False
                           and d["threshold"] == pytest.approx(jth, rel=1e-4)
                           and d["last_switch_stamp_ns"] >= rig.stamp_ns(kb))
        return rig.sample_of(d["last_switch_stamp_ns"]), kb, ka, d

    k0 = rig.reset(settle_s=0.1)
    # latched
    rig.set("/controller", "rule", "latched")
    k = rig.set_ctl("threshold", 1e-9)
    rig.wait_k(max(k, k0 + ARM) + 700)  # on for longer than evidence needs to have seen the alarm
    rig.wait_for(lambda: rig.last_active() == "K", "latched: active_controller K")
    k = rig.set_ctl("threshold", jth)
    assert_switch(rig, k, k + 1200, on=True, why="latched switched off without a reset")
    assert rig.last_active() == "K"
    # evidence (re-armed by the change: off), on at the alarm, the residual seen above J_th / 2
    # for settle_s = 0.5 s
    rig.set("/controller", "rule", "evidence")
    k = rig.set_ctl("threshold", 1e-9)
    rig.wait_k(k + 700)
    rig.wait_for(lambda: rig.last_active() == "K", "evidence: active_controller K")
    k_off, kb, ka, d = off_after_alarm_goes()
    assert d["last_cause"] == "evidence_quiet", d
    assert kb + 450 <= k_off <= ka + 550, (kb, ka, k_off)
    # memoryless
    rig.set("/controller", "rule", "memoryless")
    k = rig.set_ctl("threshold", 1e-9)
    rig.wait_k(k + 100)
    rig.wait_for(lambda: rig.last_active() == "K", "memoryless: active_controller K")
    k_off, kb, ka, d = off_after_alarm_goes()
    assert d["last_cause"] == "below_threshold", d
    assert kb <= k_off <= ka + 1, (kb, ka, k_off)
    rig.wait_for(lambda: rig.last_active() == "K0", "memoryless: active_controller K0")


@effect(("/controller", "detector"))
def test_detector_residual_ignores_the_energy_and_combined_uses_it(rig):
    """With J_th at its maximum (1e-2 m: |r| alone can never switch) and 20 um of sensor noise
    (ten times the default), the energy statistic, the EWMA of (f - r)^2, is far above E_th:
    'residual' (|r| > J_th only) keeps K0 although /diagnostics shows energy > E_th;
    'combined' (|r| > J_th or energy > E_th) switches at once, cause 'energy'. Catches: the
    detector ignored either way."""
    k0 = rig.reset(settle_s=0.1)
    e_th = rig.s.get_params("/controller", ["energy_threshold"])["energy_threshold"]  # calibrated
    rig.set("/controller", "threshold", 1e-2)
    rig.set("/controller", "detector", "residual")
    n0 = rig.n_diag("/controller")
    k = max(rig.set_plant("noise_std_m", 20e-6), k0 + ARM)
    assert_switch(rig, k, k + 700, on=False)
    d = rig.diag_after("/controller", n0, "energy", lambda d: d["detector"] == "residual"
                       and d["energy"] > e_th, timeout=30)
    assert d["switch_on"] is False
    n0 = rig.n_diag("/controller")
    k = rig.set_ctl("detector", "combined")
    assert_switch(rig, k + MARGIN, k + 500, on=True)
    d = rig.diag_after("/controller", n0, "switch_on", lambda d: d["switch_on"] is True and d["detector"] == "combined")
    assert d["last_cause"] == "energy"


@effect(("/controller", "ramp_s"))
def test_ramp_s_spreads_the_switch_over_its_time(rig):
    """ramp_s = 10 s (the top of its range): after the switch goes on (J_th = 1e-9), q's gain
    moves from 0 to 1 at dt / ramp_s per sample: every /diagnostics during the ramp has
    0 < q_gain < 1, and between two of them q_gain grew by (measurements between them) x 1 ms /
    10 s (+-5 %); then active_controller K. With ramp_s = 0
    (test_a_tiny_threshold_switches_the_nominal_loop) q_gain goes from 0 to 1 at once.
    Catches: ramp_s ignored (no diagnostics inside a ramp), taken in other units.
    The rig runs lockstep, as fast as the round trip (10-12 kHz seen), and /diagnostics comes
    every 0.2 s of wall time: a 3 s ramp lasted 0.25-0.3 s and once had its only two
    diagnostics 663 measurements apart (hog run 15 on 6d912df); 10 s spans 0.5 s even at 20 kHz."""
    ramp_s = 10.0
    k0 = rig.reset(settle_s=0.1)
    rig.set("/controller", "ramp_s", ramp_s)
    n0 = rig.n_diag("/controller")
    k = rig.set_ctl("threshold", 1e-9)
    rig.wait_k(max(k, k0 + ARM) + int(ramp_s * 1000) + 100)
    rig.diag_after("/controller", n0, "q_gain", lambda d: d["threshold"] == 1e-9 and d["q_gain"] == 1.0)
    with rig.lock:
        ramp = [d for _, d in rig.diag["/controller"][n0:] if d.get("threshold") == 1e-9 and 0.0 < d["q_gain"] < 1.0]
    seen = [(d["received"], d["q_gain"]) for d in ramp]
    assert len(ramp) >= 2, f"{len(ramp)} diagnostics inside the ramp: {seen}"
    a, b = ramp[0], ramp[-1]
    assert b["received"] - a["received"] >= 1000, f"the ramp's diagnostics (received, q_gain): {seen}"
    slope = (b["q_gain"] - a["q_gain"]) / (b["received"] - a["received"])  # per measurement
    assert TS_S / slope == pytest.approx(ramp_s, rel=0.05), seen
    assert all(d2["q_gain"] >= d1["q_gain"] for d1, d2 in zip(ramp, ramp[1:]))
    # (active_controller, depth 1, says 'K0->K' during the ramp, but a reader may get only the
    # latest state: not asserted)
    rig.wait_for(lambda: rig.last_active() == "K", "active_controller K after the ramp")


@effect(("/controller", "switch_init"))
def test_switch_init_what_the_switch_on_does_to_the_command(rig):
    """A noise-free plant with F = +0.5 N held by K0 (the coil carries I_F = 0.5709 A by the
    force law, K0's integral part holding I_F - I), then the switch goes on (mode auto, J_th =
    1e-9) with each switch_init; the command of the switching sample against the one before:
    'bumpless' (f = q = 0, K0's states kept): continuous (within 1 mA);
    'k_reset' (K from zero state): the integral part is gone, the command is the bias current
    I = 0.5341 A at the operating point (a jump of I - I_F = -0.037 A, +-15 %);
    'running' and 'q_reset' (Q has run, or q starts from D_Q f, on the disturbed plant's
    residual): a kick far beyond the integral part (> 3 |I_F - I|).
    Catches: switch_init ignored (all four would behave as 'bumpless')."""
    rig.reset(settle_s=0.1)
    i_f = eq_current(force=0.5)
    rig.set_plant("noise_std_m", 0.0)
    rig.set_plant("force_disturbance_N", 0.5)
    rig.set("/controller", "mode", "k0")
    k = rig.set_ctl("threshold", 1e-9)
    jumps = {}
    for init in ("bumpless", "k_reset", "running", "q_reset"):
        for _ in range(8):  # again if the tap lost the command of the switching sample
            rig.wait_k(k + 900)  # K0 holds the disturbed ball at rest
            rig.set("/controller", "switch_init", init)
            n0 = rig.n_diag("/controller")
            rig.set("/controller", "mode", "auto")
            d = rig.diag_after("/controller", n0, "last_switch_stamp_ns", lambda d, k=k: d["switch_on"] is True
                               and d["mode"] == "auto" and d["last_switch_stamp_ns"] > rig.stamp_ns(k))
            ks = rig.sample_of(d["last_switch_stamp_ns"])
            rig.wait_k(ks + 30)
            k = rig.set_ctl("mode", "k0")
            # the command of sample j: coil_current, or the coil's current at t_{j+1}
            # (test_nominal_baseline); noise-free and at rest, the commands before the switch
            # are all the same
            t = rig.tap
            first = t.u[ks] if math.isfinite(t.u[ks]) else t.i[ks + 1]
            before = np.concatenate([t.u[ks - 30:ks], t.i[ks - 29:ks + 1]])
            before = before[np.isfinite(before)]
            if math.isfinite(first) and len(before):
                break
        else:
            raise AssertionError(f"{init}: the command of the switching sample never received")
        assert np.ptp(before) < 1e-4 and before[-1] == pytest.approx(i_f, rel=2e-3), \
            f"{init}: K0 did not hold the disturbed ball at rest: {before}"
        jumps[init] = (float(before[-1]), float(first))
    print("switch-on command (before, at the switch):", jumps)
    b, f = jumps["bumpless"]
    assert abs(f - b) < 1e-3, jumps
    b, f = jumps["k_reset"]
    assert f == pytest.approx(I_NOM, abs=0.15 * (i_f - I_NOM)), jumps
    for init in ("running", "q_reset"):
        b, f = jumps[init]
        assert abs(f - b) > 3 * (i_f - I_NOM), (init, jumps)
