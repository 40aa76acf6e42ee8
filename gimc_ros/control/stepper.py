"""The real-time GIMC stepper: one sample of K0, Q, the residual f (4), H (6), (19), the
detection statistics and the switch (7), (Fig. 2), all on preallocated buffers.

Per sample: ``out = C_out v`` gives (f, r, q, u0) from v = [x; y; r_ref; u_a], the switch decides
g, u = u0 + g q (5), then ``x^+ = Phi v``. Signals, the saturation/anti-windup realisation, the
switch-on initialisations and the detector: docs/design.md and docs/detection.md.
"""
from __future__ import annotations

import math

import numpy as np

from .design import GimcDesign, stepper_matrices
from .detector import ENERGY_TAU_S, GATE_S, GATE_STEP_M, PERSIST_CLIP_M2, PERSIST_TAU_S, Switch
from .factorization import DSS

MODES = ("auto", "k0", "k")
#: what a switch-on does to the states: 'running' (nothing: Q has run all along, the paper's
#: structure), 'q_reset' (zero Q's states: q starts from D_Q f), 'k_reset' (zero K0's, the
#: observer's and Q's states: with g = 1 the y -> u map is K, so the loop is K from zero state),
#: 'bumpless' (zero Q's states, observer re-seeded at the measured gap at rest: f = q = 0 at the
#: switch, K0's states kept)
SWITCH_INITS = ("running", "q_reset", "k_reset", "bumpless")


#: the detection statistics: 'combined' (|r| > J_th or energy > E_th or persistent s > S_th,
#: set-point gate, the default) or 'residual' (|r| > J_th only: the detector before issue 12)
DETECTORS = ("combined", "residual")
#: evidence hold after the loop itself was late (``GimcStepper.hold_evidence``), s: chosen by
#: ``gimc study stall`` (docs/detection.md)
EVIDENCE_HOLD_S = 0.2
#: a command whose transport (sample instant -> taken by the plant, the injected ``delay_s`` not
#: included) took longer than this is a late loop, not a plant change: the plant announces it (a
#: ``late_command`` event) and the controller holds its evidence. 3 ms: over 16 jittered 30-s
#: runs at rest (LIVE_JITTER, seeds 11-26) 0 exceed a threshold with 7.8 % of the samples held;
#: 2 ms held 38.7 %, 5 ms left one run over E_th (docs/detection.md)
LATE_COMMAND_S = 3e-3
#: the detector is never blind for long: a hold (extended by late samples in a row) ends after
#: EVIDENCE_HOLD_MAX_S, and for EVIDENCE_OPEN_S after such a capped hold nothing holds, so on a
#: loop that is late all the time (a loaded host) a fault is still seen within about 1.3 s, and
#: the statistics may switch to K, the robust controller (docs/detection.md)
EVIDENCE_HOLD_MAX_S = 1.0
EVIDENCE_OPEN_S = 0.3


class StepResult:
    """Filled in place by :meth:`GimcStepper.step` (no allocation per step)."""

    __slots__ = ("current_A", "residual_f", "residual_r", "abs_r", "energy", "slow", "gated", "held",
                 "switch_on", "valid")

    def __init__(self):
        self.current_A = 0.0
        self.residual_f = 0.0
        self.residual_r = 0.0
        self.abs_r = 0.0
        self.energy = 0.0
        self.slow = 0.0  #: the persistent statistic s (m^2)
        self.gated = False
        self.held = False
        self.switch_on = False
        self.valid = True


class GimcStepper:
    """GIMC controller with detector and switch, stepped once per 1 ms sample (Fig. 2).

    ``mode``: 'auto' (switch decides), 'k0' (q never applied), 'k' (q always applied: the plain
    GIMC of Fig. 1, whose y -> u map is K). ``detector``: one of :data:`DETECTORS`; 'combined' takes E_th, S_th and J_step
    from the design (the artefact) unless ``energy_threshold``, ``persistent_threshold``, ``step_threshold`` are given.
    ``rule`` and ``switch_kw`` (hold_s, quiet_s, settle_s, probe_s, max_dwell_s) go to :class:`~gimc_ros.control.detector.Switch`;
    ``ramp_s``, ``switch_init`` (:data:`SWITCH_INITS`) and ``arm_after_s`` as in docs/design.md. The paper's
    hard switch is ``detector='residual', rule='memoryless', ramp_s=0, switch_init='running'``.

    ``step(gap_m, reference_m)``: measured absolute gap (m), set-point as an offset from X (m,
    positive = lower); returns the :class:`StepResult` (``current_A``: absolute command, A). A
    measurement that is not finite or outside the physical range is not fed to the states: the
    previous command is held, counted in ``bad_measurements``, ``valid = False``.
    ``hold_evidence(n)``: the loop was late; see its docstring. ``last_cause`` and friends: why
    the switch last changed.
    """

    def __init__(self, design: GimcDesign, threshold: float, mode: str = "auto",
                 rule: str = "evidence", off_ratio: float = 0.5, dwell_s: float = 0.5,
                 ramp_s: float = 0.0, switch_init: str = "bumpless", arm_after_s: float = 0.5,
                 detector: str = "combined", energy_threshold: float | None = None,
                 step_threshold: float | None = None, energy_tau_s: float = ENERGY_TAU_S,
                 gate_s: float = GATE_S, gate_step_m: float = GATE_STEP_M,
                 evidence_hold_s: float = EVIDENCE_HOLD_S, persistent_threshold: float | None = None,
                 **switch_kw):
        self.design = d = design
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} is not one of {MODES}")
        if detector not in DETECTORS:
            raise ValueError(f"detector {detector!r} is not one of {DETECTORS}")
        if not (energy_tau_s >= d.dt and gate_s >= 0.0 and gate_step_m > 0.0 and evidence_hold_s >= 0.0):
            raise ValueError("energy_tau_s must be >= dt, gate_s and evidence_hold_s >= 0, gate_step_m > 0")
        self.mode = mode
        self.detector = detector
        self._given = dict(energy_threshold=energy_threshold, step_threshold=step_threshold,
                           persistent_threshold=persistent_threshold)  # kept across set_detector
        self._switch_kw = dict(switch_kw, **self._thresholds(detector, **self._given))
        self.switch = Switch(threshold, rule, off_ratio, dwell_s, **self._switch_kw)
        p = d.params
        self.dt = d.dt
        self._a_e = d.dt / energy_tau_s
        self._a_s, self._clip_s = d.dt / PERSIST_TAU_S, PERSIST_CLIP_M2  # the persistent statistic s
        self._gate_n = int(round(gate_s / d.dt))
        self._hold_n = int(round(evidence_hold_s / d.dt))
        self._hold_max_n = int(round(EVIDENCE_HOLD_MAX_S / d.dt))
        self._open_n = int(round(EVIDENCE_OPEN_S / d.dt))
        self.gate_step_m = float(gate_step_m)
        self.ramp_s = ramp_s
        self.switch_init = switch_init
        #: the detector is armed only this long after start or reset: the model observer and H
        #: start from the operating point, and start-up transients are not faults
        self.arm_k = int(round(arm_after_s / self.dt))
        self.gap_op_m = p.gap_op_m
        self.current_op_A = p.current_op_A
        self.gap_lo_m, self.gap_hi_m = p.gap_min_m, p.gap_max_m
        self.u_lo = p.current_min_A - self.current_op_A
        self.u_hi = p.current_max_A - self.current_op_A
        m = stepper_matrices(d)
        self.n, n = m["n"], m["n"]
        self._iy, self._ir, self._iu = m["iy"], m["ir"], m["iu"]
        self._Cout, self._Phi = m["Cout"], m["Phi"]
        self._v = [np.zeros(n + 3), np.zeros(n + 3)]
        self._x_next = [self._v[1][:n], self._v[0][:n]]  # views: x^+ of buffer i goes to the other
        self._sq, self._so, self._skoq = m["sq"], m["so"], m["skoq"]  # 'k_reset' zeroes skoq
        #: 'bumpless' re-seeds the observer at x_o = c y with C c = 1 (C = [1, 0]: position y, at rest)
        self._xo_seed = m["xo_seed"]
        self._qd = m["qd"]
        self._out = np.zeros(4)
        self._cur = 0
        self.result = StepResult()
        self.k = 0
        self.bad_measurements = 0
        self.saturated = 0
        self.evidence_holds = 0  #: calls of hold_evidence that started or extended a hold
        self.held_samples = 0  #: steps taken during an evidence hold (its share of the run: held_samples / k)
        self.reset()

    # ----------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Zero all states (ball assumed at the operating point), the statistics and the switch."""
        for v in self._v:
            v[:] = 0.0
        self.switch.reset()
        self.q_gain = 0.0
        self.k = 0
        self.energy = self.slow = 0.0  # energy statistic e, persistent statistic s
        self._ref_prev = 0.0
        self._gate_until_k = 0
        self._hold_until_k = 0
        self._hold_start_k = 0
        self._open_until_k = 0
        self.result.current_A = self.current_op_A
        self.result.switch_on = False

    def hold_evidence(self, n_samples: int) -> None:
        """Once per sample at most, when the loop itself was late (``n_samples`` missed or late samples, a
        stall event, a late command). For the next ``evidence_hold_s`` plus ``n_samples`` samples neither
        statistic can switch q on, the energy is frozen and a switch-back waits (the states,
        the observer, H and Q keep running). Extends a running hold, but never beyond
        EVIDENCE_HOLD_MAX_S from its start; after a hold so capped, requests are ignored for
        EVIDENCE_OPEN_S. n_samples <= 0: nothing. Scalar, allocates nothing."""
        k = self.k
        if n_samples <= 0 or k < self._open_until_k:
            return
        if k >= self._hold_until_k:  # a new hold
            self._hold_start_k = k
        until = k + self._hold_n + n_samples
        cap = self._hold_start_k + self._hold_max_n
        if until >= cap:
            until = cap
            self._open_until_k = cap + self._open_n
        if until > self._hold_until_k:
            self._hold_until_k = until
            self.evidence_holds += 1

    @property
    def held(self) -> bool:
        """An evidence hold (:meth:`hold_evidence`) is running."""
        return self.k < self._hold_until_k

    @property
    def last_cause(self) -> str:
        """Why the switch last changed, one of :data:`~gimc_ros.control.detector.CAUSES`
        (meanings: docs/detection.md); 'reset' until the first change."""
        return self.switch.last_cause

    @property
    def last_cause_abs_r(self) -> float:
        """|r| (m) at the sample of the last switch change."""
        return self.switch.last_abs_r

    @property
    def last_cause_energy(self) -> float:
        """Energy statistic e (m^2) at the sample of the last switch change."""
        return self.switch.last_energy

    @property
    def last_cause_t_s(self) -> float:
        """Stepper time (s since start or reset) of the last switch change."""
        return self.switch.last_t_s

    energy_threshold = property(lambda self: self.switch.energy_threshold, doc="E_th (m^2)")
    persistent_threshold = property(lambda self: self.switch.persistent_threshold, doc="S_th (m^2)")
    step_threshold = property(lambda self: self.switch.step_threshold, doc="J_step (m)")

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
        self.switch.set_thresholds(threshold=value)

    def set_rule(self, rule: str) -> None:
        """Change the switch rule (re-arms the switch: it starts off)."""
        sw = self.switch
        self._switch_kw.update(probe_s=sw.probe_s, max_dwell_s=sw.max_dwell_s, energy_threshold=sw.energy_threshold,
                               persistent_threshold=sw.persistent_threshold)
        self.switch = Switch(sw.threshold, rule, sw.off_ratio, sw.dwell_s, **self._switch_kw)

    def set_detector(self, detector: str) -> None:
        """Change the detection statistics (:data:`DETECTORS`; 'combined': E_th, S_th, J_step as built)."""
        if detector not in DETECTORS:
            raise ValueError(f"detector {detector!r} is not one of {DETECTORS}")
        self._switch_kw.update(self._thresholds(detector, **self._given))
        self.detector = detector
        sw = self.switch
        self.switch = Switch(sw.threshold, sw.rule, sw.off_ratio, sw.dwell_s, **self._switch_kw)

    def _thresholds(self, detector: str, **given) -> dict:
        """E_th, J_step and S_th: all off for 'residual'; else ``given`` (not None) or the design's."""
        d = self.design
        if detector == "residual":
            return dict(energy_threshold=math.inf, step_threshold=None, persistent_threshold=math.inf)
        th = dict(energy_threshold=d.energy_threshold, step_threshold=d.step_threshold, persistent_threshold=d.persistent_threshold)
        return {k: v if given.get(k) is None else given[k] for k, v in th.items()}

    def set_mode(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} is not one of {MODES}")
        self.mode = mode

    def export(self) -> dict:
        """Once (a native hot path's set-up): what :meth:`step` uses ('Cout', 'Phi', 'xo_seed', 'ints',
        'doubles': gimc_ros/ros/hotloop.c, ``gh_load``) and the configuration ('config')."""
        so, sq, skoq = self._so, self._sq, self._skoq
        sw = self.switch
        return {
            "n": self.n, "Cout": np.ascontiguousarray(self._Cout), "Phi": np.ascontiguousarray(self._Phi),
            "xo_seed": np.ascontiguousarray(self._xo_seed, dtype=float),
            "ints": [self._iy, self._ir, self._iu, so.start, so.stop, sq.start, sq.stop, skoq.stop, self._gate_n,
                     self._hold_n, self._hold_max_n, self._open_n, self.arm_k],
            "doubles": [self.dt, self.gap_lo_m, self.gap_hi_m, self.gap_op_m, self.current_op_A, self.u_lo, self.u_hi,
                        self._a_e, self._a_s, self._clip_s, self.gate_step_m, self._qd],
            "config": {"threshold": sw.threshold, "energy_threshold": sw.energy_threshold,
                       "persistent_threshold": sw.persistent_threshold,
                       "step_threshold": math.nan if sw._step_threshold is None else float(sw._step_threshold),
                       "rule": sw.rule, "off_ratio": sw.off_ratio, "dwell_s": sw.dwell_s, "probe_s": sw.probe_s,
                       "max_dwell_s": sw.max_dwell_s, "hold_s": sw.hold_s, "quiet_s": sw.quiet_s,
                       "settle_s": sw.settle_s, "mode": self.mode, "switch_init": self._init,
                       "ramp_rate": self._ramp_rate},
        }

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
    # long: the once-per-sample path in one frame (no Python calls)
    def step(self, gap_m: float, reference_m: float = 0.0) -> StepResult:
        """Once per sample: f (4), r (6), the energy and s, the switch (7), u = u0 + g q (5); allocates
        nothing (``tests/test_core_gimc.py``, ``tests/test_core_detection.py``)."""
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
        k = self.k
        t = k * self.dt
        # set-point gate: a commanded move excites the nonlinearity the linear residual cannot
        # tell from a fault (docs/detection.md)
        dref = reference_m - self._ref_prev
        self._ref_prev = reference_m
        if dref > self.gate_step_m or dref < -self.gate_step_m:
            self._gate_until_k = k + self._gate_n
        gated = k < self._gate_until_k
        held = k < self._hold_until_k
        if held:
            self.held_samples += 1
        armed = k >= self.arm_k
        e, s = self.energy, self.slow  # the energy and the persistent statistic s
        if armed and not gated and not held:
            dfr = f - r
            z = dfr * dfr
            e = e + self._a_e * (z - e)
            s = s + self._a_s * ((z if z < self._clip_s else self._clip_s) - s)  # clipped (docs/detection.md)
            self.energy, self.slow = e, s
        mode = self.mode
        if mode == "auto":
            sw = self.switch
            if not armed or (held and not sw.on):
                on = sw.on  # a hold: nothing counts toward switching on
            else:
                on = sw.update(abs_r, t, e, gated or held, s)
        else:
            on = mode == "k"
        # once per switch-on, and only from the loop fully on K0 (g = 0): a switch-on in the
        # middle of a ramp back keeps the states (a reset with q partly applied would kick);
        # not at sample 0 (mode 'k' from start or reset: the states are fresh already)
        if on and not res.switch_on and self._init and self.q_gain == 0.0 and k:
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
        self.k = k + 1
        self.q_gain = g
        res.current_A = self.current_op_A + u
        res.residual_f = f
        res.residual_r = r
        res.abs_r = abs_r
        res.energy, res.slow = e, s
        res.gated = gated
        res.held = held
        res.switch_on = on
        return res
