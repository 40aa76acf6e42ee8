"""Designed controllers: synthesis, the versioned artefact, discretisation and the design report.

``gimc design`` synthesises K0 and K (``synthesis``), writes the full-order continuous
controllers to ``gimc_ros/control/data/controllers.npz`` (the versioned artefact every node and
simulation loads; a test proves it equals a fresh synthesis), and prints the report.

Discretisation at Ts = 1 ms (measured, see ``gimc design`` and the README):

* ZOH of the full-order controller turns its ~-5e7 rad/s pole into z = 0, i.e. the direct
  feed-through becomes a one-sample delay: K0's sampled phase margin drops to 20 deg;
* Tustin of the full-order controller maps that pole to z = -0.9999, a mode that rings at the
  Nyquist frequency;
* ZOH of the residualised controller costs a half-sample of phase at crossover (25 deg left);
* Tustin of the residualised controller keeps 43 deg at 549 rad/s, closest to the continuous
  59 deg at 545 rad/s.  **This is the choice** (:func:`discretize_controller`).

The plant model for the factorisations is the ZOH discretisation of (12), exact for a
piecewise-constant current, so f = 0 (to rounding) on the ZOH linear plant.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import control as ct
import numpy as np

from .factorization import DSS, OBSERVER_POLES_RAD_S, detector_filter, place_observer_gain, plant_observer_gain, youla_q
from .margins import margins
from .plant import NOMINAL, TS_S, MaglevParams, linear_model
from .synthesis import WEIGHTS_K, WEIGHTS_K0, Weights, residualize_fast, synthesize

ARTEFACT = Path(__file__).resolve().parent / "data" / "controllers.npz"
ARTEFACT_VERSION = 1


def synthesize_all(p: MaglevParams = NOMINAL, timeout_s: float = 60.0) -> dict:
    """{'K0': (ss, gamma, weights), 'K': ...} by (14) and (15)."""
    out = {}
    for name, w in (("K0", WEIGHTS_K0), ("K", WEIGHTS_K)):
        K, gam = synthesize(w, p, timeout_s)
        out[name] = (K, gam, w)
    return out




def save_artefact(designs: dict, threshold: float, latency_budget_s: float, detector: dict,
                  path: Path = ARTEFACT) -> None:
    """Write K0, K, J_th, the latency budget and the detector's E_th, S_th and J_step (``detector``:
    :func:`gimc_ros.experiments.calibration.calibrate_detector`, which ``gimc design`` runs)."""
    arrays = {"version": np.array(ARTEFACT_VERSION), "Ts_s": np.array(TS_S),
              "threshold": np.array(threshold), "latency_budget_s": np.array(latency_budget_s),
              "energy_threshold": np.array(float(detector["energy_threshold"])),
              "step_threshold": np.array(float(detector["step_threshold"])),
              "persistent_threshold": np.array(float(detector.get("persistent_threshold", math.inf)))}
    for name, (K, gam, w) in designs.items():
        for m in "ABCD":
            arrays[f"{name}_{m}"] = getattr(K, m)
        arrays[f"{name}_gamma"] = np.array(gam)
        arrays[f"{name}_weights"] = np.array([w.ws_gain, w.ws_pole, w.wt_gain, w.wt_zero1, w.wt_zero2])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)


def load_threshold(path: Path = ARTEFACT) -> float:
    """The calibrated detector threshold J_th (7) stored with the controllers by ``gimc design``."""
    with np.load(path) as z:
        return float(z["threshold"])


def load_detector_thresholds(path: Path = ARTEFACT) -> dict:
    """E_th (energy statistic), S_th (persistent statistic) and J_step (|r| inside the set-point
    gate), all by (7), stored by ``gimc design``. An artefact without them gives inf, inf and None
    (energy off, persistent statistic off, no gate on |r|)."""
    with np.load(path) as z:
        return {"energy_threshold": float(z["energy_threshold"]) if "energy_threshold" in z else math.inf,
                "persistent_threshold": (float(z["persistent_threshold"]) if "persistent_threshold" in z
                                         else math.inf),
                "step_threshold": float(z["step_threshold"]) if "step_threshold" in z else None}


def load_latency_budget(path: Path = ARTEFACT) -> float:
    """The loop-latency budget (s) found by the timing model (``gimc_ros.calibration``)."""
    with np.load(path) as z:
        return float(z["latency_budget_s"])


def load_artefact(path: Path = ARTEFACT) -> dict:
    with np.load(path) as z:
        if int(z["version"]) != ARTEFACT_VERSION:
            raise ValueError(f"{path}: artefact version {int(z['version'])}, expected {ARTEFACT_VERSION}")
        out = {}
        for name in ("K0", "K"):
            K = ct.ss(*(z[f"{name}_{m}"] for m in "ABCD"))
            out[name] = (K, float(z[f"{name}_gamma"]), Weights(*map(float, z[f"{name}_weights"])))
    return out


def discretize_controller(K: ct.StateSpace, dt: float = TS_S) -> DSS:
    """Residualise modes beyond 1e6 rad/s, then Tustin (see the module docstring for why)."""
    Kd = ct.c2d(residualize_fast(K), dt, "tustin")
    return DSS(Kd.A, Kd.B, Kd.C, Kd.D, dt)


def discretize_plant(p: MaglevParams = NOMINAL, dt: float = TS_S) -> DSS:
    Gd = ct.c2d(ct.ss(*linear_model(p)), dt, "zoh")
    return DSS(Gd.A, Gd.B, Gd.C, Gd.D, dt)


@dataclass
class GimcDesign:
    """Everything the GIMC stepper needs, all discrete at ``dt``.

    plant: ZOH model of (12); L: its observer gain (17); k0, k: discretised K0 and K;
    Lk: K0's factorisation gain (18); q: Q of (5); h: the detector filter H (19);
    energy_threshold E_th, persistent_threshold S_th and step_threshold J_step: the detector's
    other thresholds by (7) (docs/detection.md), from the artefact.
    """

    params: MaglevParams
    dt: float
    plant: DSS
    L: np.ndarray
    k0: DSS
    Lk: np.ndarray
    k: DSS
    q: DSS
    h: DSS
    gamma: dict
    energy_threshold: float = math.inf
    step_threshold: float | None = None
    persistent_threshold: float = math.inf

    @classmethod
    def build(cls, designs: dict | None = None, p: MaglevParams = NOMINAL, dt: float = TS_S,
              k0_poles_z=None) -> GimcDesign:
        """From the artefact (default) or fresh ``designs``. ``k0_poles_z``: place eig(A_k + L_k C_k)
        there instead of the default L_k = 0 (valid because K0 is stable)."""
        designs = designs or load_artefact()
        plant = discretize_plant(p, dt)
        L = plant_observer_gain(plant.A, plant.C, dt)
        k0 = discretize_controller(designs["K0"][0], dt)
        k = discretize_controller(designs["K"][0], dt)
        if k0_poles_z is None:
            if not k0.is_stable():
                raise ValueError("K0 is unstable: give k0_poles_z for its factorisation")
            Lk = np.zeros((k0.order, 1))
        else:
            Lk = place_observer_gain(k0.A, k0.C, k0_poles_z)
        q = youla_q(plant, L, k0, Lk, k)
        th = load_detector_thresholds() if ARTEFACT.exists() else {}
        return cls(p, dt, plant, L, k0, Lk, k, q, detector_filter(dt),
                   {n: designs[n][1] for n in ("K0", "K")}, **th)


def stepper_matrices(d: GimcDesign) -> dict:
    """C_out (rows f, r, q, u0 over v = [x_k, x_o, x_q, x_h, y, r_ref, u_a]) and Phi (x^+ = Phi v)
    of the stepper, with the slices of the state blocks (docs/design.md, "The stepper")."""
    G, K0, Q, H = d.plant, d.k0, d.q, d.h
    nk, no, nq, nh = K0.order, G.order, Q.order, H.order
    n = nk + no + nq + nh
    sk, so, sq, sh = (slice(0, nk), slice(nk, nk + no), slice(nk + no, nk + no + nq),
                      slice(nk + no + nq, n))
    iy, ir, iu = n, n + 1, n + 2
    Cout = np.zeros((4, n + 3))
    Cout[0, so] = G.C[0]  # f = C xo - y
    Cout[0, iy] = -1.0
    Cout[1, sh] = H.C[0]  # r = C_h xh (ZOH H has D = 0)
    Cout[2, sq] = Q.C[0]  # q = C_q xq + D_q f
    Cout[2, :] += Q.D[0, 0] * Cout[0, :]
    Cout[3, sk] = K0.C[0]  # u0 = C_k xk + D_k (r_ref - y)
    Cout[3, iy] = -K0.D[0, 0]
    Cout[3, ir] = K0.D[0, 0]
    Phi = np.zeros((n, n + 3))
    # K0 block in observer form, driven by the *applied* current (anti-windup):
    # x_k^+ = (A_k + L_k C_k) x_k + (B_k + L_k D_k) e - L_k u_a
    Bkh = K0.B[:, 0] + d.Lk[:, 0] * K0.D[0, 0]
    Phi[sk, sk] = K0.A + d.Lk @ K0.C
    Phi[sk, iy] = -Bkh
    Phi[sk, ir] = Bkh
    Phi[sk, iu] = -d.Lk[:, 0]
    Phi[so, so] = G.A + d.L @ G.C
    Phi[so, iu] = G.B[:, 0]
    Phi[so, iy] = -d.L[:, 0]
    # xq+ = Aq xq + Bq f ; xh+ = Ah xh + Bh f, with f = Cout[0] v
    Phi[sq, :] = np.outer(Q.B[:, 0], Cout[0])
    Phi[sq, sq] += Q.A
    Phi[sh, :] = np.outer(H.B[:, 0], Cout[0])
    Phi[sh, sh] += H.A
    return {"Cout": Cout, "Phi": Phi, "n": n, "iy": iy, "ir": ir, "iu": iu, "sq": sq, "so": so,
            "skoq": slice(0, nk + no + nq), "xo_seed": G.C[0] / float(G.C[0] @ G.C[0]),
            "qd": float(Q.D[0, 0])}


def report(designs: dict | None = None, p: MaglevParams = NOMINAL, dt: float = TS_S) -> dict:
    """The design report: gamma, orders, poles, closed-loop poles and margins (continuous and
    sampled at ``dt``), for K0 and K, plus the order of Q."""
    designs = designs or load_artefact()
    G = ct.ss(*linear_model(p))
    gd = discretize_plant(p, dt)
    w_c = np.logspace(-2, 6, 40000)
    w_d = np.logspace(-2, np.log10(np.pi / dt * 0.9999), 40000)
    out = {}
    for name in ("K0", "K"):
        K, gam, _ = designs[name]
        kd = discretize_controller(K, dt)
        Lc = lambda w, K=K: np.atleast_1d(K(1j * w) * G(1j * w))
        Ld = lambda w, kd=kd: kd.freqresp(w)[:, 0, 0] * gd.freqresp(w)[:, 0, 0]
        cl = ct.feedback(K * G)
        Acl_d = _closed_loop_a(gd, kd)
        out[name] = {
            "gamma": gam,
            "order": K.nstates,
            "order_discrete": kd.order,
            "poles": _cplx(np.linalg.eigvals(K.A)),
            "closed_loop_poles": _cplx(np.linalg.eigvals(cl.A)),
            "closed_loop_poles_z_max_abs": float(np.max(np.abs(np.linalg.eigvals(Acl_d)))),
            "continuous": margins(Lc, w_c),
            "sampled_1kHz": margins(Ld, w_d),
        }
        for key in ("crossover_rad_s", "phase_margin_deg", "delay_margin_s",
                    "gain_margin_lower_db", "gain_margin_upper_db"):
            out[name][key] = out[name]["continuous"][key]
        out[name]["delay_margin_sampled_s"] = out[name]["sampled_1kHz"]["delay_margin_s"]
    gd_ = GimcDesign.build(designs, p, dt)
    out["Q"] = {"order": gd_.q.order, "stable": gd_.q.is_stable(),
                "poles_z_max_abs": float(np.max(np.abs(np.linalg.eigvals(gd_.q.A))))}
    out["observer_poles_rad_s"] = list(OBSERVER_POLES_RAD_S)
    out["equilibrium_current_A"] = p.current_op_A
    return out


def _closed_loop_a(g: DSS, k: DSS) -> np.ndarray:
    """A of the discrete negative-feedback loop u = k(-y), y = g u (g strictly proper)."""
    n, m = g.order, k.order
    A = np.zeros((n + m, n + m))
    A[:n, :n] = g.A - g.B @ k.D @ g.C
    A[:n, n:] = g.B @ k.C
    A[n:, :n] = -k.B @ g.C
    A[n:, n:] = k.A
    return A


def _cplx(v) -> list:
    v = np.sort_complex(np.asarray(v, dtype=complex))
    return [[float(x.real), float(x.imag)] for x in v]
