"""The real-time GIMC stepper: one sample of K0, Q, the residual, H and the switch (Fig. 2).

Signals per sample k (deviations from the operating point X, I):
    y   = measured gap - X                       e = r_ref - y
    f   = C x_o - y                              residual (4): N~ u - M~ y, in metres
    r   = H f                                    detector output (6), (19)
    s   = switch(|r|)                            q applied or not (7)
    q   = Q f                                    Youla output (5)
    u   = C_k x_k + D_k e + g q                  K0 block, V~ u = U~ e + q   (g = 1 if s else 0)
    u_a = clip(I + u, i_min, i_max) - I          the current the coil driver can give
    x_k^+ = A_k x_k + B_k e - L_k g q            x_o^+ = (A + L C) x_o + B u_a - L y   (unsaturated)
    x_q^+ = A_q x_q + B_q f                      x_h^+ = A_h x_h + B_h f
Q's states always run; only its output is gated. At each switch-on the states are
re-initialised per ``switch_init`` (default 'bumpless': Q's states zeroed and the model observer
re-seeded at the measurement, x_o = [y, 0], so f = 0 and q = 0 at the switch instant: the
command is continuous, and K0's block keeps the integrator state that holds the ball; H keeps
its state). The observer is driven by the applied (clipped) current, so saturation itself
produces no residual.

Saturation: the K0 block is realised in observer form driven by the applied current,
x_k^+ = (A_k + L_k C_k) x_k + (B_k + L_k D_k) e - L_k u_a, which equals the block above while the
driver is not saturated and is the observer-based anti-windup otherwise. With the default
L_k = 0 it is plain K0: K0's integrator is so slow (pole at -0.01 rad/s) that the tens of
milliseconds of saturation of a catch from the support wind it up by nothing measurable
(``test_recovers_after_saturation``: back at X within 0.5 s from 15, 8 and 1 mm, coil off).
Measured with placed L_k, anti-windup removes the overshoot of large downward steps but makes
upward steps hit the magnet, so it is not the default.

All the above is two matrix-vector products on preallocated buffers: ``out = C_out v`` gives
(f, r, q, u0) from v = [x; y; r_ref; u_a], then ``x^+ = Phi v`` (q enters the states only
through u_a, see "Saturation").  No array is allocated
per step.
"""
from __future__ import annotations

import math

import numpy as np

from .design import GimcDesign
from .detector import Switch
from .factorization import DSS

MODES = ("auto", "k0", "k")
#: what a switch-on does to the states: 'running' (nothing: Q has run all along, the paper's
#: structure), 'q_reset' (zero Q's states: q starts from D_Q f), 'k_reset' (zero K0's, the
#: observer's and Q's states: with g = 1 the y -> u map is K, so the loop is K from zero state),
#: 'bumpless' (zero Q's states, observer re-seeded at the measured gap at rest: f = q = 0 at the
#: switch, K0's states kept)
SWITCH_INITS = ("running", "q_reset", "k_reset", "bumpless")


class StepResult:
    """Filled in place by :meth:`GimcStepper.step` (no allocation per step)."""

    __slots__ = ("current_A", "residual_f", "residual_r", "abs_r", "switch_on", "valid")

    def __init__(self):
        self.current_A = 0.0
        self.residual_f = 0.0
        self.residual_r = 0.0
        self.abs_r = 0.0
        self.switch_on = False
        self.valid = True


class GimcStepper:
    """GIMC controller with detector and switch, stepped once per 1 ms sample.

    ``mode``: 'auto' (switch decides), 'k0' (q never applied), 'k' (q always applied: the plain
    GIMC of Fig. 1, whose y -> u map is K).

    Switching (defaults measured by ``gimc study switching``): ``rule`` of :mod:`detector`;
    ``ramp_s``, the time over which q's gain moves between 0 and 1; ``switch_init``, what a
    switch-on does to the states (:data:`SWITCH_INITS`). By the time |r| crosses J_th, K0 has
    had the faulty loop for tens of milliseconds and the states of the K0 block, the observer
    and Q hold that history; the same realisation with g = 1 equals K only in its transfer
    function, and from those states its first milliseconds kick the ball (measured: with a
    light mass and 2.5-3 ms delay, a touch within 10 ms of the switch, while K started fresh at
    the same instant recovers). The fault's history sits in the observer (its prediction has
    drifted from the measurement: f is large, and q = D_Q f + ... kicks) and in Q. 'bumpless'
    (the default) re-seeds the observer at the measured gap, at rest, and zeroes Q: f = q = 0
    at the switch instant, so the command is continuous, and K0's block keeps the integrator
    state that holds the ball at the set-point. 'k_reset' zeroes K0's states too: with the
    hard switch the loop is then exactly K from zero state (tested), which is as good after a
    fault at X but has to rebuild the holding current at any other set-point (measured: a 1 mm
    step, then the 1.5 ms delay: 0.43 mm excursion after the switch, 0.26 mm with 'bumpless').
    Both fix the switch-on kick (`gimc study sweep`, `gimc study switching`). States are
    re-initialised only at a switch-on from g = 0 (a rule that switches back and forth, e.g.
    memoryless, re-initialises at each full switch-on). ``arm_after_s``: the detector ignores
    |r| for this long after start or reset (measured: start-up transients of the live service
    otherwise latch the switch before any fault). The paper's hard switch is
    ``rule='memoryless', ramp_s=0, switch_init='running'``.

    ``step(gap_m, reference_m)``: ``gap_m`` is the measured absolute gap (m); ``reference_m`` the
    set-point as an offset from the operating gap X (m, positive = lower). Returns a
    :class:`StepResult` whose ``current_A`` is the absolute coil current command (A).

    A measurement that is not finite or lies outside the physical gap range is not fed to the
    states: the step holds the previous current command (the documented safe output), counts
    it in ``bad_measurements`` and returns with ``valid = False``.
    """

    def __init__(self, design: GimcDesign, threshold: float, mode: str = "auto",
                 rule: str = "latched", off_ratio: float = 0.5, dwell_s: float = 0.5,
                 ramp_s: float = 0.0, switch_init: str = "bumpless", arm_after_s: float = 0.5):
        self.design = d = design
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} is not one of {MODES}")
        self.mode = mode
        self.switch = Switch(threshold, rule, off_ratio, dwell_s)
        p = d.params
        self.dt = d.dt
        self.ramp_s = ramp_s
        self.switch_init = switch_init
        #: the detector is armed only this long after start or reset: the model observer and H
        #: start from the operating point, and start-up transients are not faults
        self._arm_k = int(round(arm_after_s / self.dt))
        self.gap_op_m = p.gap_op_m
        self.current_op_A = p.current_op_A
        self.gap_lo_m, self.gap_hi_m = p.gap_min_m, p.gap_max_m
        self.u_lo = p.current_min_A - self.current_op_A
        self.u_hi = p.current_max_A - self.current_op_A

        G, K0, Q, H = d.plant, d.k0, d.q, d.h
        nk, no, nq, nh = K0.order, G.order, Q.order, H.order
        n = nk + no + nq + nh
        sk = slice(0, nk)
        so = slice(nk, nk + no)
        sq = slice(nk + no, nk + no + nq)
        sh = slice(nk + no + nq, n)
        iy, ir, iu = n, n + 1, n + 2
        self.n = n
        self._iy, self._ir, self._iu = iy, ir, iu

        Cout = np.zeros((4, n + 3))
        # f = C xo - y
        Cout[0, so] = G.C[0]
        Cout[0, iy] = -1.0
        # r = C_h xh (ZOH H has D = 0)
        Cout[1, sh] = H.C[0]
        # q = C_q xq + D_q f
        Cout[2, sq] = Q.C[0]
        Cout[2, :] += Q.D[0, 0] * Cout[0, :]
        # u0 = C_k xk + D_k (r_ref - y)
        Cout[3, sk] = K0.C[0]
        Cout[3, iy] = -K0.D[0, 0]
        Cout[3, ir] = K0.D[0, 0]

        Phi = np.zeros((n, n + 3))
        # K0 block in observer form, driven by the *applied* current (anti-windup, see class doc):
        # x_k^+ = (A_k + L_k C_k) x_k + (B_k + L_k D_k) e - L_k u_a
        Bkh = K0.B[:, 0] + d.Lk[:, 0] * K0.D[0, 0]
        Phi[sk, sk] = K0.A + d.Lk @ K0.C
        Phi[sk, iy] = -Bkh
        Phi[sk, ir] = Bkh
        Phi[sk, iu] = -d.Lk[:, 0]
        Ah = G.A + d.L @ G.C
        Phi[so, so] = Ah
        Phi[so, iu] = G.B[:, 0]
        Phi[so, iy] = -d.L[:, 0]
        # xq+ = Aq xq + Bq f ; xh+ = Ah xh + Bh f, with f = Cout[0] v
        Phi[sq, :] = np.outer(Q.B[:, 0], Cout[0])
        Phi[sq, sq] += Q.A
        Phi[sh, :] = np.outer(H.B[:, 0], Cout[0])
        Phi[sh, sh] += H.A
        self._Cout = Cout
        self._Phi = Phi
        self._v = [np.zeros(n + 3), np.zeros(n + 3)]
        self._x_next = [self._v[1][:n], self._v[0][:n]]  # views: x^+ of buffer i goes to the other
        self._sq = sq
        self._skoq = slice(0, nk + no + nq)  # K0 block, observer and Q: zeroed by 'k_reset'
        self._so = so
        #: 'bumpless' re-seeds the observer at x_o = c y with C c = 1 (C = [1, 0]: position y, at rest)
        self._xo_seed = G.C[0] / float(G.C[0] @ G.C[0])
        self._qd = float(Q.D[0, 0])
        self._out = np.zeros(4)
        self._cur = 0
        self.result = StepResult()
        self.k = 0
        self.bad_measurements = 0
        self.saturated = 0
        self.reset()

    # ----------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Zero all states (ball assumed at the operating point) and the switch."""
        for v in self._v:
            v[:] = 0.0
        self.switch.reset()
        self.q_gain = 0.0
        self.k = 0
        self.result.current_A = self.current_op_A
        self.result.switch_on = False

    @property
    def switch_init(self) -> str:
        """What a switch-on does to the states, one of :data:`SWITCH_INITS`."""
        return SWITCH_INITS[self._init]

    @switch_init.setter
    def switch_init(self, value: str) -> None:
        if value not in SWITCH_INITS:
            raise ValueError(f"switch_init {value!r} is not one of {SWITCH_INITS}")
        self._init = SWITCH_INITS.index(value)

    @property
    def ramp_s(self) -> float:
        """Time over which q's gain g moves between 0 and 1 when the switch changes (0: at once)."""
        return self._ramp_s

    @ramp_s.setter
    def ramp_s(self, value: float) -> None:
        if not (0.0 <= value <= 10.0):
            raise ValueError(f"ramp_s {value!r} must be in [0, 10] s")
        self._ramp_s = float(value)
        self._ramp_rate = 1.0 if value < self.dt else self.dt / value

    @property
    def threshold(self) -> float:
        return self.switch.threshold

    @threshold.setter
    def threshold(self, value: float) -> None:
        if not (value > 0 and math.isfinite(value)):
            raise ValueError(f"threshold {value!r} must be finite and > 0")
        self.switch.threshold = float(value)

    def set_rule(self, rule: str) -> None:
        """Change the switch rule (re-arms the switch: it starts off)."""
        sw = self.switch
        self.switch = Switch(sw.threshold, rule, sw.off_ratio, sw.dwell_s, sw.probe_s, sw.max_dwell_s)

    def set_mode(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} is not one of {MODES}")
        self.mode = mode

    @property
    def state(self) -> np.ndarray:
        """Copy of the state vector [x_k, x_o, x_q, x_h]."""
        return self._v[self._cur][: self.n].copy()

    def linear_map(self, g: float) -> DSS:
        """The stepper's own matrices as one LTI system [y, r_ref] -> [u, f] with the switch held
        at gain ``g`` (0: K0, 1: K) and no current limit: what the tests check against (2)."""
        n, iy, ir, iu = self.n, self._iy, self._ir, self._iu
        C, P = self._Cout, self._Phi
        cu = C[3] + g * C[2]  # u as a row over v
        A = P[:, :n] + np.outer(P[:, iu], cu[:n])
        B = np.column_stack([P[:, j] + P[:, iu] * cu[j] for j in (iy, ir)])
        Cm = np.vstack([cu[:n], C[0, :n]])
        D = np.array([[cu[iy], cu[ir]], [C[0, iy], C[0, ir]]])
        return DSS(A, B, Cm, D, self.dt)

    # ----------------------------------------------------------------------------------------
    def step(self, gap_m: float, reference_m: float = 0.0) -> StepResult:
        res = self.result
        if not (self.gap_lo_m <= gap_m <= self.gap_hi_m):  # NaN fails too
            self.bad_measurements += 1
            res.valid = False
            return res
        res.valid = True
        v = self._v[self._cur]
        v[self._iy] = gap_m - self.gap_op_m
        v[self._ir] = reference_m
        out = self._out
        np.dot(self._Cout, v, out=out)
        f = float(out[0])
        r = float(out[1])
        q = float(out[2])
        abs_r = r if r >= 0.0 else -r
        t = self.k * self.dt
        mode = self.mode
        if mode == "auto":
            on = self.switch.update(abs_r, t) if self.k >= self._arm_k else False
        else:
            on = mode == "k"
        # once per switch-on, and only from the loop fully on K0 (g = 0): a switch-on in the
        # middle of a ramp back keeps the states (a reset with q partly applied would kick);
        # not at sample 0 (mode 'k' from start or reset: the states are fresh already)
        if on and not self.result.switch_on and self._init and self.q_gain == 0.0 and self.k:
            if self._init >= 2:
                if self._init == 2:  # k_reset: K from zero state (H keeps its state)
                    v[self._skoq] = 0.0
                else:  # bumpless: observer at the measurement, Q from zero: f = q = 0
                    v[self._sq] = 0.0
                    np.multiply(self._xo_seed, v[self._iy], out=v[self._so])
                np.dot(self._Cout, v, out=out)
                f = float(out[0])
                q = float(out[2])
            else:  # q_reset: q starts from D_Q f
                v[self._sq] = 0.0
                q = self._qd * f
        g = self.q_gain
        if on:
            g = g + self._ramp_rate if g + self._ramp_rate < 1.0 else 1.0
        else:
            g = g - self._ramp_rate if g - self._ramp_rate > 0.0 else 0.0
        u = float(out[3]) + g * q
        if u < self.u_lo:
            u = self.u_lo
            self.saturated += 1
        elif u > self.u_hi:
            u = self.u_hi
            self.saturated += 1
        v[self._iu] = u
        np.dot(self._Phi, v, out=self._x_next[self._cur])
        self._cur ^= 1
        self.k += 1
        self.q_gain = g
        res.current_A = self.current_op_A + u
        res.residual_f = f
        res.residual_r = r
        res.abs_r = abs_r
        res.switch_on = on
        return res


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
