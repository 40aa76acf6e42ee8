"""Plant model (8)-(12) and the nonlinear simulator."""
import math

import numpy as np
import pytest

from gimc_ros.control.plant import G_M_S2, NOMINAL, linear_coefficients, linear_model
from gimc_ros.sim.simulator import H_S, SUBSTEPS, MaglevSimulator, SimConfig


def test_equilibrium_current_balances_gravity():
    p = NOMINAL
    I = p.current_op_A
    assert I == pytest.approx(0.5341, abs=1e-4)
    assert p.magnetic_force_N(p.gap_op_m, I) == pytest.approx(p.mass_kg * G_M_S2, rel=1e-12)
    # Table I's 0.54 A is not an equilibrium: 3.58 N against 3.50 N
    assert p.magnetic_force_N(p.gap_op_m, p.current_table_A) == pytest.approx(3.58, abs=0.01)


def test_linearisation_matches_finite_differences_and_sign():
    p = NOMINAL
    kx, ki = linear_coefficients(p)
    I, X, e = p.current_op_A, p.gap_op_m, 1e-7
    assert kx == pytest.approx(-(p.magnetic_force_N(X + e, I) - p.magnetic_force_N(X - e, I)) / (2 * e), rel=1e-6)
    assert ki == pytest.approx((p.magnetic_force_N(X, I + e) - p.magnetic_force_N(X, I - e)) / (2 * e), rel=1e-6)
    A, B, C, D = linear_model(p)
    assert B[1, 0] < 0  # more current, smaller gap
    assert max(np.linalg.eigvals(A).real) == pytest.approx(44.9, abs=0.1)


def test_free_fall_is_integrated_exactly():
    sim = MaglevSimulator(SimConfig(noise_std_m=0.0), gap_m=1e-3)
    sim.current_A = 0.0
    sim.advance(200)  # 20 ms with no current: constant acceleration g, RK4 is exact
    t = 200 * H_S
    assert sim.gap_m == pytest.approx(1e-3 + 0.5 * G_M_S2 * t**2, rel=1e-12)


@pytest.mark.parametrize("delay_s", [0.0, 1e-3, 1.5e-3, 0.3e-3])
def test_delay_line_is_exact_at_0p1ms(delay_s):
    sim = MaglevSimulator(SimConfig(noise_std_m=0.0, delay_s=delay_s))
    i0 = sim.current_A
    sim.command(1.0, latency_s=0.2e-3)
    expected = round((0.2e-3 + delay_s) / H_S)
    seen = []
    for _ in range(40):
        sim.advance(1)
        seen.append(sim.current_A)
    # applied during the substep that starts at t = latency + delay, and not before
    assert seen.index(1.0) == expected
    assert all(c == i0 for c in seen[:expected])


def test_shrinking_delay_lets_newer_command_supersede():
    sim = MaglevSimulator(SimConfig(noise_std_m=0.0, delay_s=3e-3))
    sim.command(0.7)  # due at 3 ms
    sim.delay_s = 0.0
    sim.command(0.6)  # due now: supersedes the older one
    sim.advance(50)
    assert sim.current_A == 0.6


def test_current_is_clipped_and_counted_nan_included():
    sim = MaglevSimulator(SimConfig(noise_std_m=0.0))
    for cmd, applied in [(-1.0, 0.0), (5.0, NOMINAL.current_max_A), (float("nan"), 0.0)]:
        sim.command(cmd)
        sim.advance(1)
        assert sim.current_A == applied
    assert sim.saturated_commands == 3


def test_touch_and_drop_are_events_not_nans():
    sim = MaglevSimulator(SimConfig(noise_std_m=0.0))
    sim.command(NOMINAL.current_max_A)
    sim.advance(SUBSTEPS * 200)
    assert sim.contact == "touch" and sim.gap_m == NOMINAL.gap_min_m
    sim.command(0.0)
    sim.advance(SUBSTEPS * 300)
    assert sim.contact == "drop" and sim.gap_m == NOMINAL.gap_max_m
    kinds = [e.kind for e in sim.events]
    assert kinds == ["touch", "release", "drop"]
    assert math.isfinite(sim.vel_m_s) and math.isfinite(sim.measure())


def test_mass_change_mid_run_changes_dynamics():
    a = MaglevSimulator(SimConfig(noise_std_m=0.0))
    b = MaglevSimulator(SimConfig(noise_std_m=0.0))
    b.mass_kg = 0.197  # same current now lifts a lighter ball
    a.advance(200)
    b.advance(200)
    assert a.gap_m == pytest.approx(NOMINAL.gap_op_m, abs=1e-12)
    assert b.gap_m < NOMINAL.gap_op_m - 1e-4


def test_sensor_noise_model_is_seeded_gaussian():
    s1 = MaglevSimulator(SimConfig(noise_std_m=2e-6, seed=7))
    s2 = MaglevSimulator(SimConfig(noise_std_m=2e-6, seed=7))
    m1 = np.array([s1.measure() for _ in range(5000)]) - NOMINAL.gap_op_m
    m2 = np.array([s2.measure() for _ in range(5000)]) - NOMINAL.gap_op_m
    assert np.array_equal(m1, m2)
    assert np.std(m1) == pytest.approx(2e-6, rel=0.05)


def _acc(x, g0, km, i, x0):
    """(8)-(9): x'' = g + F_d/m - (k/m) i^2 / (x + x0)^2."""
    return g0 - km * (i * i) / (x + x0) ** 2


def _reference_rk4_run(cfg, commands):
    """A plain transcription of eq. (8)-(9) under RK4 with the stops, step by step (no fast
    paths): the independent expectation for MaglevSimulator.advance."""
    p = cfg.params
    x, v = p.gap_op_m, 0.0
    i = (x + p.x0_m) * math.sqrt(p.mass_kg * G_M_S2 / p.k_Nm2_A2)
    contact, rows = None, []
    for u in commands:
        for _ in range(SUBSTEPS):
            g0 = G_M_S2 + cfg.force_disturbance_N / p.mass_kg
            km = p.k_Nm2_A2 / p.mass_kg
            a1 = _acc(x, g0, km, i, p.x0_m)
            x2, v2 = x + 0.5 * H_S * v, v + 0.5 * H_S * a1
            a2 = _acc(x2, g0, km, i, p.x0_m)
            x3, v3 = x + 0.5 * H_S * v2, v + 0.5 * H_S * a2
            a3 = _acc(x3, g0, km, i, p.x0_m)
            x4, v4 = x + H_S * v3, v + H_S * a3
            a4 = _acc(x4, g0, km, i, p.x0_m)
            x, v = x + H_S / 6.0 * (v + 2 * v2 + 2 * v3 + v4), v + H_S / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
            if x <= p.gap_min_m:
                x, v, contact = p.gap_min_m, 0.0, "touch"
            elif x >= p.gap_max_m:
                x, v, contact = p.gap_max_m, 0.0, "drop"
            else:
                contact = None
            if contact == "touch" and a4 > 0 or contact == "drop" and a4 < 0:
                x += 1e-9 if contact == "touch" else -1e-9
        i = min(max(u, p.current_min_A), p.current_max_A)  # applied at the next sample (latency 1 Ts)
        rows.append((x, v))
    return rows


def test_advance_equals_a_plain_rk4_through_touches_and_drops():
    """advance() equals a plain transcription of RK4 with the stops bit for bit, also while the
    ball sits on a stop, is pulled off it, and falls onto the other one (a fast path that skips
    the stops while the ball rests on one, tried by hand, differs at the first contact)."""
    cfg = SimConfig(noise_std_m=0.0)
    cmds = [2.0 if k % 700 < 40 else (0.0 if k % 900 < 60 else 0.9) for k in range(3000)]
    ref = _reference_rk4_run(cfg, cmds)
    s = MaglevSimulator(cfg)
    got = []
    for u in cmds:
        s.advance()
        s.command(u, 0.0)
        got.append((s.gap_m, s.vel_m_s))
    kinds = {e.kind for e in s.events}
    assert {"touch", "drop", "release"} <= kinds, kinds
    assert got == ref
