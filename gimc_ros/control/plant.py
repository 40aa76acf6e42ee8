"""Maglev plant model: the nonlinear law (8)-(9), Table I, and the linearisation (11)-(12).

Coordinates: ``x`` is the gap between magnet and ball in metres (larger = ball lower), ``i`` the
coil current in amperes. The linear model uses deviations ``dx = x - X`` and ``di = i - I``.

Table I is not self-consistent: with its I = 0.54 A, k (I/(X+x0))^2 = 3.58 N while m g = 3.50 N,
so the ball would not hang still at X = 5 mm.  We keep m, k, x0 and X and compute the true
equilibrium current from (8)-(9), I = (X + x0) sqrt(m g / k) = 0.5341 A; the controllers are
designed at, and the loop is biased with, that current.  (Keeping I = 0.54 A and moving X to
the consistent gap 4.93 mm changes the linear model by under 2 %.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

G_M_S2 = 9.81  #: gravitational acceleration (m/s^2)
TS_S = 1e-3  #: controller / sensor sample time (s): the 1 kHz loop


@dataclass(frozen=True)
class MaglevParams:
    """Physical parameters, Table I of the paper, plus the actuator and travel limits.

    ``current_max_A`` and ``gap_max_m`` are not in the paper: they describe a unipolar coil driver
    (0 <= i <= 2 A) and a ball that rests on a support 15 mm below the magnet when dropped.
    """

    mass_kg: float = 0.357
    k_Nm2_A2: float = 11.641e-4
    x0_m: float = 4.737e-3
    gap_op_m: float = 5e-3  #: operating gap X
    current_table_A: float = 0.54  #: Table I's I, kept for reference only (see module doc)
    current_min_A: float = 0.0
    current_max_A: float = 2.0
    gap_min_m: float = 0.0  #: ball touching the magnet
    gap_max_m: float = 15e-3  #: ball dropped onto its support

    def magnetic_force_N(self, gap_m: float, current_A: float) -> float:
        """f_mag = k (i / (x + x0))^2, eq. (9)."""
        return self.k_Nm2_A2 * (current_A / (gap_m + self.x0_m)) ** 2

    def equilibrium_current_A(self, gap_m: float | None = None) -> float:
        """Current that holds the ball still at ``gap_m`` (default X): m g = f_mag."""
        gap = self.gap_op_m if gap_m is None else gap_m
        return (gap + self.x0_m) * np.sqrt(self.mass_kg * G_M_S2 / self.k_Nm2_A2)

    @property
    def current_op_A(self) -> float:
        """The bias current I used everywhere: the exact equilibrium at X (0.5341 A)."""
        return self.equilibrium_current_A()


NOMINAL = MaglevParams()
#: Table II: the perturbed mass (the 1 ms delay of Table II is a simulator setting).
PERTURBED_MASS_KG = 0.197
PERTURBED_DELAY_S = 1e-3
STABILITY_DELAY_S = 1.5e-3


def linear_coefficients(p: MaglevParams = NOMINAL) -> tuple[float, float]:
    """k_x and k_i of (11) at (X, I): k_x = 2 k I^2/(X+x0)^3 (N/m), k_i = 2 k I/(X+x0)^2 (N/A)."""
    I = p.current_op_A
    d = p.gap_op_m + p.x0_m
    return 2 * p.k_Nm2_A2 * I**2 / d**3, 2 * p.k_Nm2_A2 * I / d**2


def linear_model(p: MaglevParams = NOMINAL) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of (12): state [dx, dx'], input di (A), output dx (m).

    B carries the physical sign: more current pulls the ball up, so the gap shrinks
    (B = [0, -k_i/m]); the paper prints +k_i/m with the sign folded into u.
    """
    kx, ki = linear_coefficients(p)
    A = np.array([[0.0, 1.0], [kx / p.mass_kg, 0.0]])
    B = np.array([[0.0], [-ki / p.mass_kg]])
    C = np.array([[1.0, 0.0]])
    D = np.zeros((1, 1))
    return A, B, C, D
