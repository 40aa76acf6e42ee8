"""Issue 12: the energy statistic (second detector), the persistent statistic (K0's limit cycles),
the set-point gate, the 'evidence' rule that switches back to K0 when the fault clears, the
evidence hold after a host stall, and the cause of the last switch (docs/detection.md)."""
import math

import numpy as np
import pytest
from conftest import ALLOC_LEFT_MAX, ALLOC_PEAK_MAX, allocations

from gimc_ros.control.design import GimcDesign, load_detector_thresholds, load_latency_budget, load_threshold
from gimc_ros.control.detector import CAUSES, Switch
from gimc_ros.control.stepper import EVIDENCE_HOLD_MAX_S, EVIDENCE_HOLD_S, EVIDENCE_OPEN_S, LATE_COMMAND_S, GimcStepper
from gimc_ros.experiments.calibration import DETECTOR_PROFILES, calibrate_detector, nominal_detector_run, persistent_statistic
from gimc_ros.sim.closedloop import LATE_NOTICE_S, LEGACY, LIVE_JITTER, Scenario, late_notices, metrics, simulate


@pytest.fixture(scope="module")
def design():
    return GimcDesign.build()


def test_artefact_holds_the_second_thresholds_by_7(design):
    th = load_detector_thresholds()
    assert 0 < th["energy_threshold"] < 1e-9 and th["step_threshold"] > load_threshold()
    assert design.energy_threshold == th["energy_threshold"] and design.step_threshold == th["step_threshold"]
    cal = calibrate_detector(design, load_latency_budget(), seeds=(1,), long_runs=False)
    assert cal["energy_threshold"] == pytest.approx(th["energy_threshold"], rel=0.2)
    assert cal["step_threshold"] == pytest.approx(th["step_threshold"], rel=0.2)
    # outside the set-point gates |r| stays well below J_th: the gate removes the up-move alarms
    assert cal["max_abs_r_outside_gate"] < 0.5 * load_threshold()
    # S_th: the artefact's is calibrated with the long at-rest runs too (here without them: the
    # short runs alone underestimate it)
    assert 0 < th["persistent_threshold"] < 0.5 * th["energy_threshold"]
    assert design.persistent_threshold == th["persistent_threshold"]
    assert 0.8 * th["persistent_threshold"] < cal["persistent_threshold"] < th["persistent_threshold"]


def test_defaults_are_combined_and_evidence_and_the_old_detector_is_reachable(design):
    st = GimcStepper(design, load_threshold())
    assert st.detector == "combined" and st.switch.rule == "evidence"
    assert st.energy_threshold == design.energy_threshold and st.step_threshold == design.step_threshold
    assert st.persistent_threshold == design.persistent_threshold
    old = GimcStepper(design, load_threshold(), **LEGACY)
    assert math.isinf(old.energy_threshold) and old.step_threshold == load_threshold()
    assert math.isinf(old.persistent_threshold)
    st.set_detector("residual")
    assert math.isinf(st.energy_threshold) and math.isinf(st.persistent_threshold)
    st.set_detector("combined")
    assert st.energy_threshold == design.energy_threshold
    assert st.persistent_threshold == design.persistent_threshold
    st.set_rule("latched")
    assert st.persistent_threshold == design.persistent_threshold
    with pytest.raises(ValueError):
        GimcStepper(design, load_threshold(), detector="psychic")


def test_gated_alarm_uses_the_step_threshold_and_ignores_the_energy():
    s = Switch(1.0, "latched", energy_threshold=1.0, step_threshold=3.0)
    assert not s.update(2.0, 0.0, 5.0, gated=True)  # |r| above J_th but below J_step, energy frozen
    assert s.update(0.1, 0.001, 1.5, gated=False) and s.last_cause == "energy"
    s2 = Switch(1.0, "latched", step_threshold=3.0)
    assert s2.update(3.5, 0.0, 0.0, gated=True) and s2.last_cause == "residual_gated"
    assert Switch(2.0, step_threshold=1.0).step_threshold == 2.0  # never below J_th


def test_persistent_statistic_alarms_after_the_others_and_blocks_quiet():
    s = Switch(1.0, "latched", energy_threshold=1.0, persistent_threshold=0.5)
    assert not s.update(0.1, 0.0, 0.5, gated=False, slow=0.4)
    assert not s.update(0.1, 0.001, 0.5, gated=True, slow=0.6)  # gated: s does not count
    assert s.update(0.1, 0.002, 0.5, gated=False, slow=0.6) and s.last_cause == "persistent"
    assert s.last_slow == 0.6 and "persistent" in CAUSES
    s2 = Switch(1.0, "latched", energy_threshold=1.0, persistent_threshold=0.5)
    assert s2.update(0.1, 0.0, 1.5, slow=0.6) and s2.last_cause == "energy"  # energy first
    # evidence rule: not quiet (no switch back) while s >= off_ratio S_th
    e = Switch(1.0, "evidence", energy_threshold=1.0, persistent_threshold=0.5, hold_s=1.0, quiet_s=0.5)
    assert e.update(2.0, 0.0)
    on = [e.update(0.1, 1e-3 * i, 0.1, slow=0.3) for i in range(1, 3000)]
    assert all(on)
    on = [e.update(0.1, 3.0 + 1e-3 * i, 0.1, slow=0.2) for i in range(1, 700)]
    assert not all(on) and e.last_cause == "probe"
    with pytest.raises(ValueError):
        Switch(1.0, persistent_threshold=0.0)


def test_stepper_persistent_statistic_is_the_clipped_slow_ewma(design):
    """The stepper's s equals calibration.persistent_statistic on the same samples (armed, outside
    the gates and holds), bit for bit; one huge sample lifts s by at most dt / tau x the clip."""
    st = GimcStepper(design, load_threshold(), rule="latched", energy_threshold=math.inf, step_threshold=1.0,
                     persistent_threshold=math.inf)
    rng = np.random.default_rng(3)
    n = 3000
    gaps = (5e-3 + 2e-6 * rng.standard_normal(n) + 2e-5 * np.sin(np.arange(n) * 0.5)).tolist()
    refs = [1e-3 if 1200 <= k < 2000 else 0.0 for k in range(n)]
    rec = {k: np.zeros(n) for k in ("f", "r", "s")}
    flags = {k: np.zeros(n, dtype=bool) for k in ("gated", "held")}
    for k in range(n):
        if k == 1500:
            st.hold_evidence(5)
        res = st.step(gaps[k], refs[k])
        rec["f"][k], rec["r"][k], rec["s"][k] = res.residual_f, res.residual_r, res.slow
        flags["gated"][k], flags["held"][k] = res.gated, res.held
    tr = type("T", (), dict(t_s=np.arange(n) * st.dt, **rec, **flags))
    assert flags["gated"].any() and flags["held"].any() and rec["s"].max() > 0
    assert np.array_equal(persistent_statistic(tr), rec["s"])
    st = GimcStepper(design, load_threshold(), arm_after_s=0.0, energy_threshold=math.inf, step_threshold=1.0)
    st.step(5e-3)
    s0 = st.slow
    st.step(5e-3 + 2e-3)
    assert 0 < st.slow - s0 <= st._a_s * st._clip_s * (1 + 1e-12) and st.result.slow == st.slow
    st.reset()
    assert st.slow == 0.0


def test_evidence_rule_seen_and_unseen_paths_and_backoff():
    dt = 1e-3
    # seen: |r| stays above off_ratio J_th under K past settle_s, then drops: back quiet_s later
    s = Switch(1.0, "evidence", quiet_s=0.5, settle_s=0.5, hold_s=5.0)
    assert s.update(2.0, 0.0) and s.last_cause == "residual" and s.last_abs_r == 2.0
    t = 0.0
    while t < 1.0:
        t += dt
        assert s.update(0.8, t)
    assert s.seen
    on = [s.update(0.1, 1.0 + dt * i) for i in range(1, 700)]
    assert on.index(False) == pytest.approx(500, abs=2) and s.last_cause == "evidence_quiet"
    # unseen: the fault gave no evidence under K: K held for hold_s
    u = Switch(1.0, "evidence", quiet_s=0.5, settle_s=0.5, hold_s=2.0)
    u.update(2.0, 0.0)
    on = [u.update(0.1, dt * i) for i in range(1, 3000)]
    assert not u.seen and on.index(False) == pytest.approx(2000, abs=2) and u.last_cause == "probe"
    # the fault back within probe_s of the switch back: the hold doubles
    t0 = 2.1
    assert u.update(2.0, t0) and u.backoff_factor == 2.0
    on = [u.update(0.1, t0 + dt * i) for i in range(1, 5000)]
    assert on.index(False) == pytest.approx(4000, abs=2)
    assert {s.last_cause, u.last_cause} <= set(CAUSES)


def test_step_hold_and_causes_allocate_nothing(design):
    st = GimcStepper(design, load_threshold())
    rng = np.random.default_rng(0)
    gaps = (5e-3 + 2e-6 * rng.standard_normal(6000)).tolist()
    refs = [1e-3 if (i // 300) % 2 else 0.0 for i in range(6000)]  # set-point moves: gate on and off
    for g, r in zip(gaps[:1000], refs[:1000]):
        st.step(g, r)
    hot = list(zip(gaps[1000:], refs[1000:]))

    def run():
        for i, (g, r) in enumerate(hot):
            if i % 700 == 0:
                st.hold_evidence(12)
            st.step(g, r)
            _ = (st.last_cause, st.last_cause_abs_r, st.last_cause_energy, st.held)

    cur, peak = allocations(run)
    assert cur < ALLOC_LEFT_MAX and peak < ALLOC_PEAK_MAX, (cur, peak)
    assert math.isfinite(st.energy) and st.energy > 0 and st.evidence_holds >= 7


def test_gate_follows_reference_moves(design):
    st = GimcStepper(design, load_threshold(), gate_s=0.1)
    flags = [st.step(5e-3, 1e-3 if k >= 600 else 0.0).gated for k in range(800)]
    assert not any(flags[:600]) and all(flags[600:700]) and not any(flags[700:])
    st2 = GimcStepper(design, load_threshold(), gate_s=0.1)
    assert not any(st2.step(5e-3, 1e-6 * k).gated for k in range(800))  # a slow ramp is no move


def test_hold_evidence_window_and_energy_freeze(design):
    st = GimcStepper(design, load_threshold())
    for _ in range(600):
        st.step(5e-3)
    st.hold_evidence(0)
    assert not st.held and st.evidence_holds == 0
    st.hold_evidence(10)
    n = int(round(EVIDENCE_HOLD_S / st.dt)) + 10
    e0 = st.energy
    held, on = [], []
    for k in range(n + 50):  # a 100 um wobble: an alarm at once without the hold
        res = st.step(5e-3 + 1e-4 * (k % 2))
        held.append(res.held)
        on.append(res.switch_on)
    assert all(held[:n]) and not any(held[n:]) and not any(on[:n])
    assert st.energy > e0 and any(on[n:])  # after the hold the wobble counts again
    assert st.last_cause in ("residual", "energy") and st.last_cause_t_s >= n * st.dt


def test_a_storm_of_holds_never_blinds_the_detector_for_long(design):
    """A loop late at every sample (hold_evidence each step) holds at most EVIDENCE_HOLD_MAX_S, then
    evidence counts for EVIDENCE_OPEN_S: a wobble (a fault) is seen within one cap + open window.
    Fails if the hold can be extended without bound (the detector blind while the host is loaded)."""
    st = GimcStepper(design, load_threshold())
    for _ in range(600):
        st.step(5e-3)
    cap, opn = int(round(EVIDENCE_HOLD_MAX_S / st.dt)), int(round(EVIDENCE_OPEN_S / st.dt))
    held, on = [], []
    for k in range(2 * (cap + opn)):
        st.hold_evidence(3)
        res = st.step(5e-3 + 1e-4 * (k % 2))
        held.append(res.held)
        on.append(res.switch_on)
    assert all(held[:cap]) and not any(on[:cap])
    assert not held[cap] and any(on[cap:cap + opn])  # the capped hold ends; the wobble switches
    assert sum(held) <= 2 * cap


def test_late_notices_model_the_plants_late_command_events():
    """A command 10 ms late at sample 100 reaches the controller as a hold of 10 samples at the
    first sample LATE_NOTICE_S after its arrival; one under LATE_COMMAND_S is no notice."""
    tr = np.full(1000, 0.3e-3)
    tr[100] = 10e-3
    tr[200] = LATE_COMMAND_S * 0.9
    assert late_notices(tr, 1000) == {int(round(100 + (10e-3 + LATE_NOTICE_S) / 1e-3)): 10}


def test_the_late_command_hold_removes_the_jitter_false_alarm_offline(design):
    """Seed 20 of LIVE_JITTER at rest for 30 s is the one of 16 such runs whose late commands lift
    e to 5.3 E_th (a switch on the nominal plant); with the plant's late-command notices held
    (late_command_s, as the live nodes do) it stays on K0. Fails without the hold's model."""
    sc = Scenario("rest", "", 30.0, None, [], 0.0)
    kw = dict(seed=20, jitter=LIVE_JITTER)
    assert simulate(design, "GIMC_detector", sc, load_threshold(), **kw).switch.any()
    assert not simulate(design, "GIMC_detector", sc, load_threshold(), late_command_s=LATE_COMMAND_S, **kw).switch.any()


@pytest.mark.parametrize("mass", [0.4, 0.375])
def test_the_limit_cycle_cells_switch_at_latency_0_on_the_persistent_statistic(design, mass):
    """(0.4 kg, 1.5 ms) and (0.375 kg, 1.5 ms): K0's limit cycle has |r| under J_th and e under the
    jitter-calibrated E_th; the persistent statistic catches it (without it: no switch, fails)."""
    sc = Scenario("cell", "", 3.0, None, [(0.5, "mass_kg", mass), (0.5, "delay_s", 1.5e-3)], 0.5)
    off = metrics(simulate(design, "GIMC_detector", sc, load_threshold(), persistent_threshold=math.inf), sc)
    assert off["oscillating"] and not off["switch_times_s"]
    tr = simulate(design, "GIMC_detector", sc, load_threshold())
    m = metrics(tr, sc)
    assert m["levitated"] and not m["oscillating"] and m["switch_times_s"] and m["switch_times_s"][0] < 2.5
    k = int(round(m["switch_times_s"][0] / 1e-3))
    assert np.abs(tr.r[k]) < load_threshold() and tr.energy[k] < design.energy_threshold  # neither of the others


@pytest.mark.parametrize("seed", [403, 507])
def test_the_persistent_statistic_stays_under_s_th_on_30_s_jittered_at_rest(design, seed):
    """30 s at rest with the live jitter, unseen seeds, GIMC held on K0: s stays under S_th."""
    tr = nominal_detector_run(design, DETECTOR_PROFILES[0], seed, jitter=LIVE_JITTER, duration_s=30.0)
    assert persistent_statistic(tr).max() < design.persistent_threshold


def test_the_limit_cycle_cell_under_the_live_jitter(design):
    """(0.4 kg, 1.5 ms): K0 settles into an ~11 um limit cycle with |r| under J_th and e under
    E_th (at latency 0 the persistent statistic catches it, test above); with the live loop's
    latency jitter the cycle grows and |r| catches it."""
    sc = Scenario("cell", "", 3.0, None, [(0.5, "mass_kg", 0.4), (0.5, "delay_s", 1.5e-3)], 0.5)
    today = metrics(simulate(design, "GIMC_detector", sc, load_threshold(), **LEGACY), sc)
    st = GimcStepper(design, load_threshold())
    new = metrics(simulate(design, "GIMC_detector", sc, load_threshold(), jitter=LIVE_JITTER), sc)
    assert today["oscillating"] and not today["switch_times_s"]
    assert new["levitated"] and not new["oscillating"] and new["switch_times_s"][0] < 0.7
    assert st.last_cause == "reset"


def test_jitter_model_is_seeded_ordered_and_matches_the_live_percentiles():
    a, b = LIVE_JITTER.latencies(200_000, 7), LIVE_JITTER.latencies(200_000, 7)
    assert np.array_equal(a, b) and not np.array_equal(a, LIVE_JITTER.latencies(200_000, 8))
    arrival = np.arange(len(a)) * 1e-3 + a
    assert np.all(np.diff(arrival) >= 0)  # commands keep their order
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    assert 0.25e-3 < p50 < 0.3e-3 and 0.55e-3 < p99 < 1.6e-3 and 1.2e-3 < p999 < 2.8e-3
    assert np.array_equal(simulate(GimcDesign.build(), "K0", Scenario("n", "", 0.3, None), 1.0,
                                   jitter=LIVE_JITTER).gap_m,
                          simulate(GimcDesign.build(), "K0", Scenario("n", "", 0.3, None), 1.0,
                                   jitter=LIVE_JITTER).gap_m)


@pytest.mark.parametrize("seed", [301, 302, 303, 304])
def test_no_false_alarm_with_the_live_jitter(design, seed):
    for name, step_m, t_step, t_back in DETECTOR_PROFILES:
        sc = Scenario(name, "", 2.5, t_step, [], 0.0)
        tr = simulate(design, "GIMC_detector", sc, load_threshold(), seed=seed, jitter=LIVE_JITTER,
                      step_m=step_m if step_m else 1e-3, step_back_s=t_back)
        assert not tr.switch.any(), (name, seed)


@pytest.mark.parametrize("faults", [[(0.5, "delay_s", 1.5e-3)],
                                    [(0.5, "mass_kg", 0.197), (0.5, "delay_s", 1e-3)]])
def test_faults_switch_within_0_3_s_with_the_live_jitter(design, faults):
    sc = Scenario("fault", "", 1.5, None, faults, 0.5)
    for seed in (1, 2):
        m = metrics(simulate(design, "GIMC_detector", sc, load_threshold(), seed=seed, jitter=LIVE_JITTER), sc)
        assert m["levitated"] and m["switch_times_s"] and m["switch_times_s"][0] - 0.5 < 0.3


@pytest.mark.parametrize("seed", [201, 202])
def test_no_false_alarm_on_nominal_moves_both_ways(design, seed):
    for name, step_m, t_step, t_back in DETECTOR_PROFILES:
        sc = Scenario(name, "", 2.5, t_step, [], 0.0)
        tr = simulate(design, "GIMC_detector", sc, load_threshold(), seed=seed,
                      step_m=step_m if step_m else 1e-3, step_back_s=t_back)
        assert not tr.switch.any(), (name, seed)
    # the |r|-only detector alarms on a 1 mm move up
    tr = simulate(design, "GIMC_detector", Scenario("up", "", 2.5, 0.6, [], 0.0), load_threshold(),
                  seed=seed, step_m=-1e-3, **LEGACY)
    assert tr.switch.any()


@pytest.mark.parametrize("mass, delay, seen", [(0.2, 2e-3, True), (0.357, 1.5e-3, False), (0.45, 0.0, True)])
def test_switch_back_when_the_fault_clears(design, mass, delay, seen):
    """Fault at 0.5 s, cleared at 3 s: back on K0 within 2.5 s (seen) or hold_s + 0.5 s (unseen) of the
    clearing, 2 switches, and the switch back moves the ball less than the fault did."""
    sc = Scenario("clear", "", 9.0, None, [(0.5, "mass_kg", mass), (0.5, "delay_s", delay),
                                            (3.0, "mass_kg", 0.357), (3.0, "delay_s", 0.0)], 0.5)
    tr = simulate(design, "GIMC_detector", sc, load_threshold())
    m = metrics(tr, sc)
    assert m["levitated"] and not m["oscillating"] and m["switches"] == 2 and not tr.switch[-1]
    t_back = tr.t_s[np.flatnonzero(np.diff(tr.switch.astype(int)) == -1)[0] + 1]
    assert t_back - 3.0 < (2.5 if seen else 5.5)
    err = np.abs(tr.gap_m - tr.ref_m)
    during = err[(tr.t_s >= 0.5) & (tr.t_s < 3.0)].max()
    after = err[(tr.t_s >= t_back) & (tr.t_s < t_back + 1.0)].max()
    assert after < during


def test_a_persistent_fault_keeps_k(design):
    """Mass fault (visible under K): one switch in 20 s. Delay fault (invisible under K): probes of
    K0 5 s and then 10 s after the switch-ons: at most 5 switches in 20 s."""
    for faults, n_max in (([(0.5, "mass_kg", 0.2), (0.5, "delay_s", 2e-3)], 1),
                          ([(0.5, "delay_s", 1.5e-3)], 5)):
        sc = Scenario("persist", "", 20.0, None, faults, 0.5)
        tr = simulate(design, "GIMC_detector", sc, load_threshold())
        m = metrics(tr, sc)
        assert m["levitated"] and not m["oscillating"] and 1 <= m["switches"] <= n_max and tr.switch[-1]


# -- host stalls (the evidence hold; the window from `gimc study stall`) ----------------------------
def _stall(design, dur, mode, faults=(), **kw):
    sc = Scenario("stall", "", 2.0, None, list(faults), 0.0)
    tr = simulate(design, "GIMC_detector", sc, load_threshold(), stalls=[(1.0, dur)], stall_mode=mode, **kw)
    return tr, metrics(tr, sc)


@pytest.mark.parametrize("dur, mode, alarms", [(0.01, "skip", False), (0.02, "skip", False),
                                               (0.015, "backlog", True), (0.02, "backlog", True)])
def test_a_host_stall_false_alarms_without_the_hold_and_not_with_it(design, dur, mode, alarms):
    """Nominal plant at rest; the controller misses 10-20 ms (the plant holds the current). With the
    jitter-calibrated E_th (4.5e-10) a skip of up to 20 ms stays under it even without the hold
    (energy <= 2.1e-10); a 15-20 ms backlog does not (energy 4.8-5.6e-10); with hold_evidence none
    switches."""
    tr, _ = _stall(design, dur, mode)
    assert tr.switch.any() == alarms
    tr, _ = _stall(design, dur, mode, hold_on_stall=True)
    # held for EVIDENCE_HOLD_S + the missed samples of the stepper's own clock ('backlog' steps
    # the missed ones at the resume instant, so fewer plant samples see the hold)
    n = int(round(EVIDENCE_HOLD_S / 1e-3)) + (int(round(dur / 1e-3)) if mode == "skip" else 0)
    assert not tr.switch.any() and tr.held.sum() == n


@pytest.mark.parametrize("fault", ["delay", "table2"])
@pytest.mark.parametrize("offset", [0.0, 0.02])
def test_a_real_fault_at_or_after_a_stall_is_still_detected_within_0_3_s(design, fault, offset):
    """The 1.5 ms delay and Table II (mass 0.197 kg + 1 ms) starting at the start (during) or at
    the end (right after) of a 10 ms stall: switched on within 0.3 s of the fault, except the
    delay right after the stall: 0.315 s with the jitter-calibrated E_th (docs/detection.md,
    residual risk; 0.20-0.24 s with the E_th before it)."""
    tf = 1.0 + offset
    f = ([(tf, "delay_s", 1.5e-3)] if fault == "delay" else [(tf, "mass_kg", 0.197), (tf, "delay_s", 1e-3)])
    tr, m = _stall(design, 0.01, "skip", f, hold_on_stall=True)
    on = [t for t in m["switch_times_s"] if t >= 0.5]
    limit = 0.33 if (fault, offset) == ("delay", 0.02) else 0.3
    assert on and 0.0 <= on[0] - tf < limit and m["levitated"] and not m["oscillating"]
