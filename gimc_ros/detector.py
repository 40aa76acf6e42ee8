"""Detector switch: decides from |r| whether q = Q f is applied (Section II, Fig. 2, eq. (7)).

Every rule is a small object with ``update(abs_r, t_s) -> bool`` using only scalar arithmetic, so
it can sit on the 1 kHz path.

* ``memoryless`` -- the paper's literal rule: q applied while |r| > J_th.
* ``latched``    -- switches on the first time |r| > J_th and stays on until :meth:`reset`.
* ``hysteresis`` -- on when |r| > J_th; off only once |r| < ``off_ratio`` J_th *and* it has been on
  for at least ``dwell_s``; no chattering around J_th.
"""
from __future__ import annotations

import math

SWITCH_RULES = ("memoryless", "latched", "hysteresis")


class Switch:
    def __init__(self, threshold: float, rule: str = "hysteresis", off_ratio: float = 0.5,
                 dwell_s: float = 0.5):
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
        self.off_ratio = off_ratio
        self.dwell_s = dwell_s
        self.reset()

    def reset(self) -> None:
        self.on = False
        self.on_since_s = 0.0
        self.switches = 0

    def update(self, abs_r: float, t_s: float) -> bool:
        was = self.on
        if self._memoryless:
            on = abs_r > self.threshold
        elif self._latched:
            on = was or abs_r > self.threshold
        elif not was:
            on = abs_r > self.threshold
        else:
            on = not (abs_r < self.off_ratio * self.threshold and t_s - self.on_since_s >= self.dwell_s)
        if on != was:
            self.switches += 1
            if on:
                self.on_since_s = t_s
        self.on = on
        return on
