"""Detector switch: decides from the detection statistics whether q = Q f is applied (Section II,
Fig. 2, eq. (7)).

``alarm = |r| > (J_step if gated else J_th) or (not gated and (e > E_th or s > S_th))``: r = H f
(6), (19), the energy e, an EWMA of (f - r)^2, and the persistent statistic s, a slow EWMA of
(f - r)^2 clipped at PERSIST_CLIP_M2 (all computed by :class:`gimc_ros.control.stepper.GimcStepper`);
``gated``: the set-point gate or an evidence hold, during which e and s are frozen. ``quiet = not
gated and |r| < off_ratio J_th and e < off_ratio E_th and s < off_ratio S_th``. Rules (``update`` is scalar arithmetic only,
fit for the 1 kHz path): ``memoryless`` (the paper: q while alarm), ``latched`` (on at the first
alarm until :meth:`Switch.reset`), ``hysteresis`` (off once quiet and on for ``dwell_s``),
``backoff`` (hysteresis whose dwell doubles when the fault returns within ``probe_s``) and
``evidence`` (the default: back to K0 when the fault clears, seen under K or probed after
``hold_s``). The reasoning and the measurements: docs/detection.md.
"""
from __future__ import annotations

import math

SWITCH_RULES = ("memoryless", "latched", "hysteresis", "backoff", "evidence")
#: time constant of the energy statistic (s): longer than a step transient (~0.13 s)
ENERGY_TAU_S = 0.3
#: the persistent statistic s (issue 12): time constant (s) and the clip of (f - r)^2 (m^2, about
#: E_th / 2: one late command cannot lift s, a sustained limit cycle does; docs/detection.md)
PERSIST_TAU_S = 1.0
PERSIST_CLIP_M2 = 2e-10
#: after a reference change larger than GATE_STEP_M in one sample, the detector is gated for GATE_S
GATE_S = 0.25
GATE_STEP_M = 50e-6
#: 'evidence' rule: least time on K before probing K0 when the fault left no evidence under K
HOLD_S = 5.0
#: what caused the last change of the switch (``Switch.last_cause``)
CAUSES = ("none", "residual", "energy", "persistent", "residual_gated", "evidence_quiet", "probe", "quiet_dwell",
          "below_threshold", "reset")


class Switch:
    def __init__(self, threshold: float, rule: str = "hysteresis", off_ratio: float = 0.5,
                 dwell_s: float = 0.5, probe_s: float = 2.0, max_dwell_s: float = 60.0,
                 energy_threshold: float = math.inf, step_threshold: float | None = None,
                 hold_s: float = HOLD_S, quiet_s: float = 0.5, settle_s: float = 0.5,
                 persistent_threshold: float = math.inf):
        if rule not in SWITCH_RULES:
            raise ValueError(f"switch rule {rule!r} is not one of {SWITCH_RULES}")
        if not (threshold > 0 and math.isfinite(threshold)):
            raise ValueError(f"threshold {threshold!r} must be finite and > 0")
        if not (energy_threshold > 0):  # inf: the energy statistic is off
            raise ValueError(f"energy_threshold {energy_threshold!r} must be > 0")
        if not (persistent_threshold > 0):  # inf: the persistent statistic is off
            raise ValueError(f"persistent_threshold {persistent_threshold!r} must be > 0")
        if step_threshold is not None and not (step_threshold > 0):
            raise ValueError(f"step_threshold {step_threshold!r} must be > 0")
        if not (0.0 < off_ratio <= 1.0):
            raise ValueError(f"off_ratio {off_ratio!r} must be in (0, 1]")
        if not (dwell_s >= 0.0 and math.isfinite(dwell_s)):
            raise ValueError(f"dwell_s {dwell_s!r} must be finite and >= 0")
        self.threshold = float(threshold)
        self.energy_threshold = float(energy_threshold)
        self.persistent_threshold = float(persistent_threshold)
        self._step_threshold = step_threshold
        self.rule = rule
        self._memoryless = rule == "memoryless"
        self._latched = rule == "latched"
        self._backoff = rule == "backoff"
        self._evidence = rule == "evidence"
        self.probe_s = probe_s
        self.max_dwell_s = max_dwell_s
        self.off_ratio = off_ratio
        self.dwell_s = dwell_s
        self.hold_s = hold_s
        self.quiet_s = quiet_s
        self.settle_s = settle_s
        self.reset()

    @property
    def step_threshold(self) -> float:
        """|r| threshold while gated: J_step, never below J_th (None given: J_th, no gate on |r|)."""
        s = self._step_threshold
        return self.threshold if s is None else max(float(s), self.threshold)

    def set_thresholds(self, threshold: float | None = None, energy_threshold: float | None = None,
                       persistent_threshold: float | None = None) -> None:
        """Change J_th, E_th and/or S_th (J_step stays, never below J_th)."""
        if threshold is not None:
            if not (threshold > 0 and math.isfinite(threshold)):
                raise ValueError(f"threshold {threshold!r} must be finite and > 0")
            self.threshold = float(threshold)
        if energy_threshold is not None:
            if not (energy_threshold > 0):
                raise ValueError(f"energy_threshold {energy_threshold!r} must be > 0")
            self.energy_threshold = float(energy_threshold)
        if persistent_threshold is not None:
            if not (persistent_threshold > 0):
                raise ValueError(f"persistent_threshold {persistent_threshold!r} must be > 0")
            self.persistent_threshold = float(persistent_threshold)
        self._jstep = self.step_threshold

    def reset(self) -> None:
        self.on = False
        self.on_since_s = 0.0
        self.off_since_s = -1e9
        self.quiet_since_s = 0.0
        self.seen = False
        self.switches = 0
        self.current_dwell_s = self.dwell_s
        self.backoff_factor = 1.0
        self._jstep = self.step_threshold
        #: the last change of the switch: its cause (one of :data:`CAUSES`), time and statistics
        self.last_cause = "reset"
        self.last_t_s = 0.0
        self.last_abs_r = 0.0
        self.last_energy = 0.0
        self.last_slow = 0.0

    def _off(self, quiet: bool, gated: bool, abs_r: float, t_s: float) -> bool:
        """Once per sample (while on, evidence rule): whether to stay on K."""
        if not quiet:
            self.quiet_since_s = t_s
            if not gated and abs_r > self.off_ratio * self.threshold and t_s - self.on_since_s >= self.settle_s:
                self.seen = True
        b = self.backoff_factor
        if t_s - self.quiet_since_s >= self.quiet_s * b and (self.seen or t_s - self.on_since_s >= self.hold_s * b):
            self.last_cause = "evidence_quiet" if self.seen else "probe"
            return False
        return True

    # long: the once-per-sample decision in one frame (scalar branches only)
    def update(self, abs_r: float, t_s: float, energy: float = 0.0, gated: bool = False,
               slow: float = 0.0) -> bool:
        """Once per sample: the switch state after this sample's statistics (nothing allocated)."""
        was = self.on
        if gated:
            alarm = abs_r > self._jstep
            cause = "residual_gated"
        elif abs_r > self.threshold:
            alarm, cause = True, "residual"
        elif energy > self.energy_threshold:
            alarm, cause = True, "energy"
        elif slow > self.persistent_threshold:
            alarm, cause = True, "persistent"
        else:
            alarm, cause = False, "energy"
        if self._memoryless:
            on = alarm
            if was and not on:
                self.last_cause = "below_threshold"
        elif self._latched:
            on = was or alarm
        elif not was:
            on = alarm
            if not on and t_s - self.off_since_s >= self.probe_s:
                self.current_dwell_s = self.dwell_s  # K0 has held: forget the back-off
                self.backoff_factor = 1.0
        else:
            quiet = (not gated and abs_r < self.off_ratio * self.threshold
                     and energy < self.off_ratio * self.energy_threshold
                     and slow < self.off_ratio * self.persistent_threshold)
            if self._evidence:
                on = self._off(quiet, gated, abs_r, t_s)
            else:
                on = not (quiet and t_s - self.on_since_s >= self.current_dwell_s)
                if not on:
                    self.last_cause = "quiet_dwell"
        if on != was:
            self.switches += 1
            self.last_t_s = t_s
            self.last_abs_r = abs_r
            self.last_energy = energy
            self.last_slow = slow
            if on:
                self.last_cause = cause
                if t_s - self.off_since_s < self.probe_s:
                    if self._backoff:
                        d = 2.0 * self.current_dwell_s
                        self.current_dwell_s = d if d < self.max_dwell_s else self.max_dwell_s
                    elif self._evidence:
                        b = 2.0 * self.backoff_factor
                        lim = self.max_dwell_s / self.hold_s
                        self.backoff_factor = b if b < lim else lim
                self.on_since_s = t_s
                self.quiet_since_s = t_s
                self.seen = False
            else:
                self.off_since_s = t_s
        self.on = on
        return on
