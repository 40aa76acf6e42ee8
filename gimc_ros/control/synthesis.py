"""H-infinity mixed-sensitivity synthesis of K0 and K, eq. (13)-(15).

Problem (13): find K with || [W_S S ; W_T T] ||_inf < gamma, S = 1/(1 + G K), T = G K S, for the
negative-feedback loop u = K e, e = r - y.

W_T of (14)-(15) is a polynomial (improper). Dividing it by far poles leaves D12 = 0, a singular
problem on which slycot can run for minutes or fail. Instead we use that T's weighted output
z2 = W_T T w = W_T G u: with G strictly proper of relative degree 2 and W_T of degree 2, W_T G is
biproper and is realised on the plant's own states,

    W_T(s) y = c (s^2 + a s + b) y = c [(C A^2 + a C A + b C) x + C A B u],

so the generalised plant has 3 states (the plant's 2 and W_S's 1), D12 = [0, c C A B]^T of full
column rank and D21 = 1: a regular problem that slycot (SB10AD) solves in milliseconds.

Every slycot call runs in a child process with a time limit (:func:`hinfsyn_bounded`).

The synthesised controllers have one pole far beyond any physical bandwidth (about -5e7 rad/s for
K0), an artefact of the small D12. :func:`residualize_fast` removes it by singular perturbation
(the DC gain of the fast part is kept as a direct feed-through), which changes the frequency
response by less than 1e-4 below the Nyquist frequency of 1 kHz sampling.
"""
from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass

import control as ct
import numpy as np

from .plant import NOMINAL, MaglevParams, linear_model


@dataclass(frozen=True)
class Weights:
    """W_S = ws_gain/(s + ws_pole); W_T = wt_gain (s + wt_zero1)(s + wt_zero2)."""

    ws_gain: float
    ws_pole: float
    wt_gain: float
    wt_zero1: float
    wt_zero2: float


#: (14): the high-performance design K0
WEIGHTS_K0 = Weights(400.0, 0.01, 1e-6, 0.02, 0.1)
#: (15): the high-robustness design K
WEIGHTS_K = Weights(10.0, 0.01, 1e-5, 0.02, 800.0)


def generalized_plant(w: Weights, p: MaglevParams = NOMINAL) -> ct.StateSpace:
    """Generalised plant of Fig. 4: inputs [w, u], outputs [z1 = W_S e, z2 = W_T G u, e], e = w - G u."""
    A, B, C, _ = linear_model(p)
    a = w.wt_zero1 + w.wt_zero2
    b = w.wt_zero1 * w.wt_zero2
    Ap = np.zeros((3, 3))
    Ap[:2, :2] = A
    Ap[2, :2] = -C[0]
    Ap[2, 2] = -w.ws_pole
    B1 = np.array([[0.0], [0.0], [1.0]])
    B2 = np.vstack([B, [[0.0]]])
    C1 = np.zeros((2, 3))
    C1[0, 2] = w.ws_gain
    C1[1, :2] = w.wt_gain * (C @ A @ A + a * C @ A + b * C)[0]
    D12 = np.array([[0.0], [w.wt_gain * (C @ A @ B)[0, 0]]])
    C2 = np.hstack([-C, [[0.0]]])
    Bp = np.hstack([B1, B2])
    Cp = np.vstack([C1, C2])
    Dp = np.block([[np.zeros((2, 1)), D12], [np.ones((1, 1)), np.zeros((1, 1))]])
    return ct.ss(Ap, Bp, Cp, Dp)


def _hinf_child(conn, P_mats):
    try:
        P = ct.ss(*P_mats)
        K, _, gam, _ = ct.hinfsyn(P, 1, 1)
        conn.send(("ok", (K.A, K.B, K.C, K.D), float(gam)))
    except Exception as exc:  # report any slycot failure to the parent
        conn.send(("err", repr(exc), None))
    finally:
        conn.close()


class SynthesisTimeout(RuntimeError):
    pass


def hinfsyn_bounded(P: ct.StateSpace, timeout_s: float = 60.0) -> tuple[ct.StateSpace, float]:
    """``control.hinfsyn(P, 1, 1)`` in a child process, killed after ``timeout_s``.

    Returns (K, gamma). Raises :class:`SynthesisTimeout` or ``RuntimeError`` on failure.
    """
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_hinf_child, args=(child, (P.A, P.B, P.C, P.D)), daemon=True)
    proc.start()
    child.close()
    try:
        if not parent.poll(timeout_s):
            proc.kill()
            raise SynthesisTimeout(f"hinfsyn did not finish within {timeout_s} s")
        try:
            status, payload, gam = parent.recv()
        except EOFError:  # the child died without a word (e.g. a crash inside slycot)
            status, payload, gam = "err", f"child process ended with code {proc.exitcode}", None
    finally:
        proc.join(5)
        if proc.is_alive():
            proc.kill()
    if status != "ok":
        raise RuntimeError(f"hinfsyn failed: {payload}")
    return ct.ss(*payload), gam


def residualize_fast(K: ct.StateSpace, limit_rad_s: float = 1e6) -> ct.StateSpace:
    """Remove modes faster than ``limit_rad_s`` by singular perturbation (keeps DC gain)."""
    ev, T = np.linalg.eig(K.A)
    if np.all(np.abs(ev) <= limit_rad_s):
        return K
    # real modal form: the eigenvalues are real here; complex fast modes are refused
    order = np.argsort(np.abs(ev))
    if np.iscomplexobj(ev) and np.any(np.abs(ev.imag) > 0):
        raise ValueError("complex fast modes are not handled")
    T = np.real(T[:, order])
    ev = np.real(ev[order])
    Ti = np.linalg.inv(T)
    A = Ti @ K.A @ T
    B = Ti @ K.B
    C = K.C @ T
    D = K.D
    s = int(np.sum(np.abs(ev) <= limit_rad_s))
    A11, A12, A21, A22 = A[:s, :s], A[:s, s:], A[s:, :s], A[s:, s:]
    B1, B2, C1, C2 = B[:s], B[s:], C[:, :s], C[:, s:]
    A22i = np.linalg.inv(A22)
    return ct.ss(A11 - A12 @ A22i @ A21, B1 - A12 @ A22i @ B2,
                 C1 - C2 @ A22i @ A21, D - C2 @ A22i @ B2)


def synthesize(w: Weights, p: MaglevParams = NOMINAL, timeout_s: float = 60.0):
    """Full-order controller and gamma for weights ``w``."""
    return hinfsyn_bounded(generalized_plant(w, p), timeout_s)
