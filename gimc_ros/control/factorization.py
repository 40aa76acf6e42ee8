"""Discrete left coprime factorisations (17)-(18), the Youla parameter Q (5), and H (19).

All blocks are discrete-time at Ts = 1 ms and use the same plant model, the ZOH discretisation of
(12), so that the residual f = N~ u - M~ y (4) is zero (to rounding) on the ZOH linear plant.

Conventions (derived, and proved by ``tests/test_core_gimc.py``):

* negative feedback, e = r - y, u = K0 e; the plant is y = G u with the physical sign of B;
* G = M~^-1 N~ with [N~ M~] = [A + L C | B + L D, L ; C | D, I]   (17);
  realised as the observer x^+ = (A + L C) x + B u - L y, f = C x + D u - y,
  i.e. f is the prediction error of a model of the plant;
* K0 = V~^-1 U~ with [U~ V~] = [A_k + L_k C_k | B_k + L_k D_k, L_k ; C_k | D_k, I]   (18);
  the paper prints the pair as [V~ U~]: V~ is the block whose input matrix is L_k (it acts on
  u, as M~ acts on y), U~ the one with B_k + L_k D_k (it acts on e, as N~ acts on u);
* the GIMC controller is V~ u = U~ e + q, q = Q f, whose y -> u map is
  (V~ - Q N~)^-1 (U~ + Q M~) = K, eq. (2), when Q is given by (5).

Choice of L and L_k: pole placement. L puts the model observer's poles at the images of
s = -150 and -200 rad/s (about 3-4 times the open-loop unstable pole, below K0's 545 rad/s
crossover, so f keeps the model mismatch in the loop's band). L_k = 0 when K0 is itself stable
(V~ = I, U~ = K0), which is the case for both designs here; a non-zero L_k is supported and
tested.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal as sig

OBSERVER_POLES_RAD_S = (-150.0, -200.0)
DETECTOR_FS_HZ = 2.0  #: f_s of H(s), eq. (19)


@dataclass
class DSS:
    """A discrete state-space block x^+ = A x + B u, y = C x + D u (plain numpy)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float

    @property
    def order(self) -> int:
        return self.A.shape[0]

    def freqresp(self, omega_rad_s: np.ndarray) -> np.ndarray:
        """Frequency response at z = exp(j w dt) by direct solve (no realisation reduction)."""
        n = self.order
        out = np.empty((len(omega_rad_s),) + self.D.shape, dtype=complex)
        eye = np.eye(n)
        for i, w in enumerate(omega_rad_s):
            z = np.exp(1j * w * self.dt)
            out[i] = self.C @ np.linalg.solve(z * eye - self.A, self.B) + self.D if n else self.D
        return out

    def is_stable(self) -> bool:
        return self.order == 0 or bool(np.max(np.abs(np.linalg.eigvals(self.A))) < 1.0)


def place_observer_gain(A: np.ndarray, C: np.ndarray, poles_z) -> np.ndarray:
    """L such that eig(A + L C) = poles_z (discrete)."""
    res = sig.place_poles(A.T, C.T, np.asarray(poles_z))
    return -res.gain_matrix.T


def plant_observer_gain(A: np.ndarray, C: np.ndarray, dt: float,
                        poles_rad_s=OBSERVER_POLES_RAD_S) -> np.ndarray:
    return place_observer_gain(A, C, np.exp(np.asarray(poles_rad_s) * dt))


def youla_q(plant: DSS, L: np.ndarray, k0: DSS, Lk: np.ndarray, k: DSS) -> DSS:
    """Q = V~ (K - K0)(N~ K + M~)^-1, eq. (5), as a stable realisation of order n_K + n + n_K0.

    Write Q = (V~ K - U~)(N~ K + M~)^-1 and let w be the input of the inverse: f = (N~K + M~) w,
    q = (V~ K - U~) w, v = K w.  With D = 0 (ZOH plant), f = C x_o + w, so w = f - C x_o and
        x_K^+ = A_K x_K + B_K w,                 v = C_K x_K + D_K w,
        x_o^+ = (A + L C) x_o + B v + L w,
        x_v^+ = (A_k + L_k C_k) x_v + L_k v - (B_k + L_k D_k) w,
        q     = C_k x_v + v - D_k w.
    (x_K, x_o) is the loop of K around the plant model (stable because K stabilises G) and x_v
    is driven by it through A_k + L_k C_k (stable by the choice of L_k), so the realisation is
    stable whatever the poles of K and K0 themselves.
    """
    if np.any(plant.D != 0):
        raise ValueError("youla_q assumes a strictly proper plant model (D = 0)")
    A, B, C = plant.A, plant.B, plant.C
    AK, BK, CK, DK = k.A, k.B, k.C, k.D
    Ak, Bk, Ck, Dk = k0.A, k0.B, k0.C, k0.D
    nK, n, nk = AK.shape[0], A.shape[0], Ak.shape[0]
    Ah = A + L @ C
    Akh = Ak + Lk @ Ck
    Bkh = Bk + Lk @ Dk
    # w = f - C x_o ; v = CK xK + DK w
    # state order [xK, xo, xv]
    AQ = np.zeros((nK + n + nk, nK + n + nk))
    BQ = np.zeros((nK + n + nk, 1))
    sK, so, sv = slice(0, nK), slice(nK, nK + n), slice(nK + n, nK + n + nk)
    # xK+ = AK xK + BK (f - C xo)
    AQ[sK, sK] = AK
    AQ[sK, so] = -BK @ C
    BQ[sK] = BK
    # xo+ = Ah xo + B (CK xK + DK (f - C xo)) + L (f - C xo)
    AQ[so, sK] = B @ CK
    AQ[so, so] = Ah - B @ DK @ C - L @ C
    BQ[so] = B @ DK + L
    # xv+ = Akh xv + Lk (CK xK + DK w) - Bkh w
    AQ[sv, sK] = Lk @ CK
    AQ[sv, so] = -(Lk @ DK - Bkh) @ C
    AQ[sv, sv] = Akh
    BQ[sv] = Lk @ DK - Bkh
    # q = Ck xv + CK xK + (DK - Dk) w
    CQ = np.zeros((1, nK + n + nk))
    CQ[:, sv] = Ck
    CQ[:, sK] = CK
    CQ[:, so] = -(DK - Dk) @ C
    DQ = DK - Dk
    return DSS(AQ, BQ, CQ, DQ, plant.dt)


def detector_filter(dt: float, fs_hz: float = DETECTOR_FS_HZ) -> DSS:
    """H(s) = 1/(1 + s/(2 pi f_s)), eq. (19), ZOH-discretised: r_k = a r_{k-1} + (1-a) f_{k-1}."""
    a = float(np.exp(-2 * np.pi * fs_hz * dt))
    return DSS(np.array([[a]]), np.array([[1.0 - a]]), np.array([[1.0]]), np.zeros((1, 1)), dt)
