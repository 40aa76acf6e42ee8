"""GIMC structure (2)-(5), (17)-(19): factorisations, Q, residual, switch, real-time stepper."""
import math

import numpy as np
import pytest
from conftest import ALLOC_LEFT_MAX, ALLOC_PEAK_MAX, allocations

from gimc_ros.control.design import GimcDesign, load_threshold
from gimc_ros.control.detector import Switch
from gimc_ros.control.stepper import GimcStepper

W = np.logspace(-1, np.log10(np.pi * 1000 * 0.99), 600)
#: L_k = 0 (the default: K0 is stable) and a placed L_k, so (18) is exercised with V~ != I
LK_CASES = [None, np.exp(np.array([-300.0, -400.0]) * 1e-3)]


@pytest.fixture(scope="module", params=[0, 1], ids=["Lk=0", "Lk=placed"])
def design(request):
    return GimcDesign.build(k0_poles_z=LK_CASES[request.param])


def _rel_err(a, b):
    return float(np.max(np.abs(a - b) / np.abs(b)))


def test_switch_on_y_to_u_is_K(design):
    st = GimcStepper(design, 1.0, mode="k")
    yu = st.linear_map(1.0).freqresp(W)[:, 0, 0]
    assert _rel_err(yu, -design.k.freqresp(W)[:, 0, 0]) <= 1e-6  # u = K e, e = -y


def test_switch_off_y_to_u_is_K0(design):
    st = GimcStepper(design, 1.0, mode="k0")
    yu = st.linear_map(0.0).freqresp(W)[:, 0, 0]
    assert _rel_err(yu, -design.k0.freqresp(W)[:, 0, 0]) <= 1e-6


def test_q_is_stable_and_factorisations_are_stable(design):
    assert design.q.is_stable()
    assert max(abs(np.linalg.eigvals(design.plant.A + design.L @ design.plant.C))) < 1
    assert max(abs(np.linalg.eigvals(design.k0.A + design.Lk @ design.k0.C))) < 1
    # (3): det(V~(inf) - Q(inf) N~(inf)) = 1 - D_Q * 0 != 0 for the strictly proper ZOH plant
    assert np.all(design.plant.D == 0)


def test_coprime_factors_reproduce_the_plant(design):
    """G = M~^-1 N~ (17) on the grid."""
    G, L = design.plant, design.L
    z = np.exp(1j * W * G.dt)
    Ah = G.A + L @ G.C
    for zi, g in zip(z[::50], G.freqresp(W[::50])[:, 0, 0]):
        R = np.linalg.inv(zi * np.eye(2) - Ah)
        N = (G.C @ R @ G.B)[0, 0]
        M = 1 + (G.C @ R @ L)[0, 0]
        assert N / M == pytest.approx(g, rel=1e-9)


@pytest.mark.parametrize("mode,which", [("k", "k"), ("k0", "k0")])
def test_step_itself_is_K_or_K0_in_the_time_domain(design, mode, which):
    """The real-time step (not only linear_map): with the switch held, its u for an arbitrary y
    sequence equals K (or K0) driven by e = -y, sample by sample."""
    st = GimcStepper(design, 1.0, mode=mode, ramp_s=0.0)
    ctl = getattr(design, which)
    X, I = design.params.gap_op_m, design.params.current_op_A
    y = 1e-6 * np.random.default_rng(3).standard_normal(2000)  # small: the driver never clips
    x = np.zeros(ctl.order)
    err = umax = 0.0
    for yk in y:
        e = -yk
        u_ref = float((ctl.C @ x)[0] + ctl.D[0, 0] * e)
        x = ctl.A @ x + ctl.B[:, 0] * e
        u = st.step(X + yk, 0.0).current_A - I
        err, umax = max(err, abs(u - u_ref)), max(umax, abs(u_ref))
    assert st.saturated == 0 and umax > 1e-3
    assert err <= 1e-9 * umax


@pytest.mark.parametrize("switch_init,equals_fresh_k",
                         [("k_reset", True), ("bumpless", False), ("q_reset", False), ("running", False)])
def test_k_reset_switch_on_is_k_from_zero_state(design, switch_init, equals_fresh_k):
    """After 600 samples of K0 on an arbitrary y sequence, the switch goes on (hard). With
    'k_reset' the step's u from that sample on equals K started from zero state at that sample,
    sample by sample; the other inits carry K0's history into the first samples."""
    st = GimcStepper(design, 1.0, mode="k0", ramp_s=0.0, switch_init=switch_init)
    K = design.k
    X, I = design.params.gap_op_m, design.params.current_op_A
    y = 5e-6 * np.random.default_rng(5).standard_normal(1200)
    for yk in y[:600]:  # past arm_after_s
        st.step(X + yk, 0.0)
    st.mode = "auto"
    st.switch.threshold = 1e-12  # latched: on at the next sample (the detector is armed by now)
    x = np.zeros(K.order)
    err = umax = 0.0
    for yk in y[600:]:
        e = -yk
        u_ref = float((K.C @ x)[0] + K.D[0, 0] * e)
        x = K.A @ x + K.B[:, 0] * e
        res = st.step(X + yk, 0.0)
        assert res.switch_on
        u = res.current_A - I
        err, umax = max(err, abs(u - u_ref)), max(umax, abs(u_ref))
    assert st.saturated == 0 and umax > 1e-3
    assert (err <= 1e-9 * umax) == equals_fresh_k, (switch_init, err, umax)


def test_bumpless_switch_on_keeps_the_command_continuous(design):
    """'bumpless': at the switch-on sample f = q = 0, so the command equals K0's (a stepper held
    on K0 next to it, same measurements); from the next sample on, q acts."""
    y = 5e-6 * np.random.default_rng(7).standard_normal(900)
    X = design.params.gap_op_m
    a = GimcStepper(design, 1.0, mode="k0")  # switch_init default: bumpless
    b = GimcStepper(design, 1.0, mode="k0")
    for yk in y[:600]:
        a.step(X + yk, 1e-4)
        b.step(X + yk, 1e-4)
    a.mode = "auto"
    a.switch.threshold = 1e-12
    ra = a.step(X + y[600], 1e-4)
    rb = b.step(X + y[600], 1e-4)
    assert ra.switch_on and not rb.switch_on
    assert ra.residual_f == 0.0 and ra.current_A == pytest.approx(rb.current_A, abs=1e-15)
    diffs = [abs(a.step(X + yk, 1e-4).current_A - b.step(X + yk, 1e-4).current_A) for yk in y[601:]]
    assert max(diffs) > 1e-4  # q acts after the switch


def test_switch_ons_allocate_nothing(design):
    """The switch-on branches too: toggling k0/k every sample re-initialises at every switch-on."""
    X = design.params.gap_op_m
    modes = ["k" if i % 2 else "k0" for i in range(3000)]
    for init in ("bumpless", "k_reset", "q_reset"):
        st = GimcStepper(design, 1.0, mode="k0", switch_init=init)
        gaps = (X + 2e-6 * np.random.default_rng(1).standard_normal(3000)).tolist()
        for m, g in zip(modes[:1000], gaps[:1000]):
            st.mode = m
            st.step(g, 0.0)
        hot = list(zip(modes[1000:], gaps[1000:]))

        def run(st=st, hot=hot):
            for m, g in hot:
                st.mode = m
                st.step(g, 0.0)

        cur, peak = allocations(run)
        assert st.q_gain == 1.0 or st.q_gain == 0.0
        assert cur < ALLOC_LEFT_MAX and peak < ALLOC_PEAK_MAX, (init, cur, peak)


def test_switch_init_is_validated(design):
    st = GimcStepper(design, 1.0)
    assert st.switch_init == "bumpless"
    st.switch_init = "running"
    assert st.switch_init == "running"
    with pytest.raises(ValueError, match="switch_init 'fresh'"):
        st.switch_init = "fresh"
    assert st.switch_init == "running"


@pytest.mark.parametrize("mode", ["k0", "k", "auto"])
def test_residual_is_zero_on_the_linear_nominal_zoh_plant(design, mode):
    G = design.plant
    st = GimcStepper(design, 1e-12, mode=mode, rule="memoryless")
    x = np.zeros(2)
    X, I = design.params.gap_op_m, design.params.current_op_A
    fmax = ymax = 0.0
    for k in range(1500):
        y = float((G.C @ x)[0])
        res = st.step(X + y, 1e-3 if k >= 100 else 0.0)
        fmax, ymax = max(fmax, abs(res.residual_f)), max(ymax, abs(y))
        x = G.A @ x + G.B[:, 0] * (res.current_A - I)
    assert ymax > 0.9e-3  # the step really moved the plant
    assert fmax < 1e-12 * 1e3 * ymax  # zero to rounding
    if mode == "auto":  # threshold 1e-12: any residual above rounding would switch
        assert st.switch.switches == 0


def test_step_allocates_nothing():
    st = GimcStepper(GimcDesign.build(), load_threshold())
    rng = np.random.default_rng(0)
    gaps = (5e-3 + 2e-6 * rng.standard_normal(3000)).tolist()
    warm, hot = gaps[:1000], gaps[1000:]
    for g in warm:
        st.step(g, 1e-3)
    def run():
        for g in hot:
            st.step(g, 1e-3)

    cur, peak = allocations(run)
    # no array per step: a leak of one 8-byte float per step would already be 16 kB
    assert cur < ALLOC_LEFT_MAX and peak < ALLOC_PEAK_MAX, (cur, peak)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), -1e-3, 0.5])
def test_bad_measurement_is_not_fed_to_the_states(bad):
    st = GimcStepper(GimcDesign.build(), load_threshold())
    for _ in range(50):
        st.step(5.01e-3, 0.0)
    before = st.state
    held = st.result.current_A
    res = st.step(bad, 0.0)
    assert not res.valid and res.current_A == held and st.bad_measurements == 1
    assert np.array_equal(st.state, before)
    assert math.isfinite(st.step(5.01e-3, 0.0).current_A)


def test_current_command_respects_the_driver_range():
    d = GimcDesign.build()
    st = GimcStepper(d, load_threshold(), mode="k0")
    for _ in range(20):
        res = st.step(d.params.gap_max_m, -2e-3)  # ball far too low: controller wants a lot
        assert d.params.current_min_A <= res.current_A <= d.params.current_max_A
    assert st.saturated > 0


def test_switch_rules():
    m = Switch(1.0, "memoryless")
    assert [m.update(r, 0.001 * i) for i, r in enumerate([0.5, 1.5, 0.5, 1.5])] == [False, True, False, True]
    lat = Switch(1.0, "latched")
    assert [lat.update(r, 0.001 * i) for i, r in enumerate([0.5, 1.5, 0.1, 0.1])] == [False, True, True, True]
    h = Switch(1.0, "hysteresis", off_ratio=0.5, dwell_s=0.01)
    seq = [h.update(r, 0.001 * i) for i, r in enumerate([1.5] + [0.8] * 5 + [0.2] * 20)]
    assert seq[0] and all(seq[:6])  # 0.8 is above the off level: stays on
    assert seq.index(False) == 10  # off once below 0.5 J_th *and* 10 ms after switching on
    assert h.switches == 2
    for bad in [0.0, -1.0, float("nan"), float("inf")]:
        with pytest.raises(ValueError, match="threshold"):
            Switch(bad)
    with pytest.raises(ValueError, match="rule"):
        Switch(1.0, "sometimes")


def test_ramp_moves_q_gain_gradually():
    st = GimcStepper(GimcDesign.build(), 1e-12, mode="k", ramp_s=0.01)
    gains = []
    for _ in range(15):
        st.step(5.0e-3, 0.0)
        gains.append(st.q_gain)
    assert gains[0] == pytest.approx(0.1) and gains[9] == pytest.approx(1.0) and gains[-1] == 1.0


@pytest.mark.parametrize("gap0_m", [15e-3, 8e-3, 1e-3])
@pytest.mark.parametrize("mode", ["k0", "auto"])
def test_recovers_after_saturation(gap0_m, mode):
    """Ball dropped on its support (15 mm), far below (8 mm) or near the magnet (1 mm), coil off:
    the controller saturates the driver, then levitates the ball at X without windup."""
    from gimc_ros.sim.simulator import MaglevSimulator, SimConfig

    d = GimcDesign.build()
    sim = MaglevSimulator(SimConfig(seed=1), gap_m=gap0_m)
    sim.current_A = 0.0
    st = GimcStepper(d, load_threshold(), mode=mode)
    gaps = []
    for _ in range(1500):
        res = st.step(sim.measure(), 0.0)
        sim.command(res.current_A)
        sim.advance()
        gaps.append(sim.gap_m)
    gaps = np.array(gaps)
    assert st.saturated > 5  # it really saturated
    assert np.max(np.abs(gaps[500:] - d.params.gap_op_m)) < 50e-6  # back at X within 0.5 s, and stays
    assert sim.contact is None
