"""Detector switch: decides from |r| whether q = Q f is applied (Section II, Fig. 2, eq. (7)).

Every rule is a small object with ``update(abs_r, t_s) -> bool`` using only scalar arithmetic, so
it can sit on the 1 kHz path.

* ``memoryless`` -- the paper's literal rule: q applied while |r| > J_th.
* ``latched``    -- switches on the first time |r| > J_th and stays on until :meth:`reset`.
* ``hysteresis`` -- on when |r| > J_th; off only once |r| < ``off_ratio`` J_th *and* it has been on
  for at least ``dwell_s``; no chattering around J_th.
* ``backoff``    -- hysteresis whose dwell doubles (up to ``max_dwell_s``) each time the fault comes
  back within ``probe_s`` of a switch back to K0, and resets once K0 has held for ``probe_s``.
  This is the switch-back rule for faults that hide under K: a delay shows in f only while the
  loop oscillates, so under K the residual decays, the rule returns to K0, the oscillation
  returns and the plain hysteresis rule cycles for ever; with back-off the number of switches
  grows only with the logarithm of the time the fault lasts.
"""
from __future__ import annotations

import math

SWITCH_RULES = ("memoryless", "latched", "hysteresis", "backoff")


class Switch:
    def __init__(self, threshold: float, rule: str = "hysteresis", off_ratio: float = 0.5,
                 dwell_s: float = 0.5, probe_s: float = 2.0, max_dwell_s: float = 60.0):
        if rule not in SWITCH_RULES:
            raise ValueError(f"switch rule {rule!r} is not one of {SWITCH_RULES}")
        if not (threshold > 0 and math.isfinite(threshold)):
            raise ValueError(f"threshold {threshold!r} must be finite and > 0")
        if not (0.0 < off_ratio <= 1.0):
            raise ValueError(f"off_ratio {off_ratio!r} must be in (0, 1]")
        if not (dwell_s >= 0.0 and math.isfinite(dwell_s)):
            raise ValueError(f"dwell_s {dwell_s!r} must be finite and >= 0")
        self.threshold = float(threshold)
        self.rule = rule
        self._memoryless = rule == "memoryless"
        self._latched = rule == "latched"
        self._backoff = rule == "backoff"
        self.probe_s = probe_s
        self.max_dwell_s = max_dwell_s
        self.off_ratio = off_ratio
        self.dwell_s = dwell_s
        self.reset()

    def reset(self) -> None:
        self.on = False
        self.on_since_s = 0.0
        self.off_since_s = -1e9
        self.switches = 0
        self.current_dwell_s = self.dwell_s

    def update(self, abs_r: float, t_s: float) -> bool:
        was = self.on
        if self._memoryless:
            on = abs_r > self.threshold
        elif self._latched:
            on = was or abs_r > self.threshold
        elif not was:
            on = abs_r > self.threshold
            if self._backoff and not on and t_s - self.off_since_s >= self.probe_s:
                self.current_dwell_s = self.dwell_s  # K0 has held: forget the back-off
        else:
            on = not (abs_r < self.off_ratio * self.threshold and t_s - self.on_since_s >= self.current_dwell_s)
        if on != was:
            self.switches += 1
            if on:
                if self._backoff and t_s - self.off_since_s < self.probe_s:
                    d = 2.0 * self.current_dwell_s
                    self.current_dwell_s = d if d < self.max_dwell_s else self.max_dwell_s
                self.on_since_s = t_s
            else:
                self.off_since_s = t_s
        self.on = on
        return on
