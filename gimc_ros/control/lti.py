"""A plain discrete controller u = K e (:class:`LtiStepper`): the K0-only and K-only comparisons of
the studies, with the stepper interface of :class:`gimc_ros.control.stepper.GimcStepper`."""
from __future__ import annotations

import numpy as np

from .design import GimcDesign
from .stepper import StepResult


class LtiStepper:
    """A plain discrete controller u = K e (for the K0-only and K-only comparisons), with the same
    ``step`` interface, output limits and bad-measurement handling as :class:`GimcStepper`."""

    def __init__(self, design: GimcDesign, which: str = "k"):
        ctl = {"k": design.k, "k0": design.k0}[which]
        p = design.params
        self.dt = design.dt
        self.gap_op_m = p.gap_op_m
        self.current_op_A = p.current_op_A
        self.gap_lo_m, self.gap_hi_m = p.gap_min_m, p.gap_max_m
        self.u_lo = p.current_min_A - self.current_op_A
        self.u_hi = p.current_max_A - self.current_op_A
        n = ctl.order
        self._M = np.zeros((n + 1, n + 1))  # [x+; u] = M [x; e]
        self._M[:n, :n] = ctl.A
        self._M[:n, n] = ctl.B[:, 0]
        self._M[n, :n] = ctl.C[0]
        self._M[n, n] = ctl.D[0, 0]
        self.n = n
        self._v = np.zeros(n + 1)
        self._o = np.zeros(n + 1)
        self.result = StepResult()
        self.result.current_A = self.current_op_A
        self.bad_measurements = 0
        self.saturated = 0

    def step(self, gap_m: float, reference_m: float = 0.0) -> StepResult:
        """Once per sample: u = K e; allocates nothing."""
        res = self.result
        if not (self.gap_lo_m <= gap_m <= self.gap_hi_m):
            self.bad_measurements += 1
            res.valid = False
            return res
        res.valid = True
        self._v[self.n] = reference_m - (gap_m - self.gap_op_m)
        np.dot(self._M, self._v, out=self._o)
        u = float(self._o[self.n])
        if u < self.u_lo:
            u = self.u_lo
            self.saturated += 1
        elif u > self.u_hi:
            u = self.u_hi
            self.saturated += 1
        self._v[: self.n] = self._o[: self.n]
        res.current_A = self.current_op_A + u
        return res
