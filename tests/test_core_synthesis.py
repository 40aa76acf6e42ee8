"""H-infinity synthesis (13)-(15), margins, and the versioned artefact."""
import numpy as np
import pytest

from gimc_ros.control.design import (
    GimcDesign,
    _closed_loop_a,
    discretize_controller,
    discretize_plant,
    load_artefact,
    load_latency_budget,
    load_threshold,
    report,
    synthesize_all,
)
from gimc_ros.control.synthesis import WEIGHTS_K0, SynthesisTimeout, generalized_plant, hinfsyn_bounded
from gimc_ros.experiments.calibration import calibrate

W = np.logspace(-1, np.log10(np.pi * 1000 * 0.99), 400)


@pytest.fixture(scope="module")
def fresh():
    return synthesize_all(timeout_s=60)


@pytest.fixture(scope="module")
def rep(fresh):
    return report(fresh)


def test_problem_is_regular():
    P = generalized_plant(WEIGHTS_K0)
    D12 = P.D[:2, 1:]
    assert np.linalg.matrix_rank(D12) == 1 and abs(P.D[2, 0]) == 1.0


def test_gamma_below_one_and_low_order(rep):
    for name in ("K0", "K"):
        assert 0 < rep[name]["gamma"] < 1
        assert rep[name]["order"] == 3 and rep[name]["order_discrete"] == 2
    # K0 is the fast, high-performance design; K the slow robust one
    assert rep["K0"]["crossover_rad_s"] > 5 * rep["K"]["crossover_rad_s"]
    assert rep["K"]["delay_margin_s"] > 5 * rep["K0"]["delay_margin_s"]


def test_synthesis_is_bounded_in_time():
    with pytest.raises(SynthesisTimeout):
        hinfsyn_bounded(generalized_plant(WEIGHTS_K0), timeout_s=1e-4)


def _rho(g, k, gain=1.0, delay_samples=0):
    """Spectral radius of the sampled loop with k scaled by gain and an integer input delay."""
    from gimc_ros.control.factorization import DSS

    n = g.order
    A = np.zeros((n + delay_samples, n + delay_samples))
    A[:n, :n] = g.A
    B = np.zeros((n + delay_samples, 1))
    if delay_samples:
        A[:n, n:n + 1] = g.B
        for i in range(delay_samples - 1):
            A[n + i, n + i + 1] = 1.0
        B[-1, 0] = 1.0
    else:
        B = g.B
    C = np.hstack([g.C, np.zeros((1, delay_samples))])
    gd = DSS(A, B, C, np.zeros((1, 1)), g.dt)
    kk = DSS(k.A, k.B, gain * k.C, gain * k.D, k.dt)
    return max(abs(np.linalg.eigvals(_closed_loop_a(gd, kk))))


@pytest.mark.parametrize("name", ["K0", "K"])
def test_grid_margins_agree_with_closed_loop_poles(fresh, rep, name):
    g = discretize_plant()
    k = discretize_controller(fresh[name][0])
    m = rep[name]["sampled_1kHz"]
    assert _rho(g, k) < 1
    lo = 10 ** (m["gain_margin_lower_db"] / 20)
    assert _rho(g, k, lo * 1.02) < 1 < _rho(g, k, lo * 0.98)
    if m["gain_margin_upper_db"] is not None:
        hi = 10 ** (m["gain_margin_upper_db"] / 20)
        assert _rho(g, k, hi * 0.98) < 1 < _rho(g, k, hi * 1.02)
    # delay margin in whole samples: stable with floor(DM/Ts) samples, unstable with one more
    d = int(m["delay_margin_s"] / 1e-3)
    assert _rho(g, k, delay_samples=d) < 1 < _rho(g, k, delay_samples=d + 1)


def test_artefact_equals_fresh_synthesis(fresh):
    """`gimc design` reproduces the stored artefact: to rounding on the machine it was made on
    (this test passed at rel 1e-9 / 1e-6 until 2026-12-15); on 2026-12-17 this VM reported an AMD
    EPYC CPU, where OpenBLAS runs other kernels: slycot's gamma iteration ends 1.6e-7 away, K's
    response differs by 2.9e-5 and J_th by 3.7e-6 (relative), with the same pinned packages. The
    tolerances below are about 3-5x those."""
    stored = load_artefact()
    for name in ("K0", "K"):
        Ks, gs, ws = stored[name]
        Kf, gf, wf = fresh[name]
        assert ws == wf and gs == pytest.approx(gf, rel=1e-6)
        rs, rf = Ks(1j * W), Kf(1j * W)
        assert np.max(np.abs(rs - rf) / np.abs(rf)) <= 1e-4
    cal = calibrate(GimcDesign.build(fresh))
    assert load_threshold() == pytest.approx(cal["threshold"]["threshold"], rel=1e-5)
    assert load_latency_budget() == pytest.approx(cal["latency_budget_s"], abs=1e-9)
