"""Changes at plant samples: the live twin of a scenario's events (no ROS import).

The offline loop (:func:`gimc_ros.sim.closedloop.simulate`) applies an event at time ``t_s`` at the
first sample k with ``k Ts >= t_s`` (to 1e-12 s); the nodes use the same rule through
:func:`sample_of`, so a scenario file gives the same sample indices offline and live.
"""
from __future__ import annotations

import math

from ..control.plant import TS_S

EPS_S = 1e-12  #: the tolerance of "t >= t_s" in the offline loop
NEVER = 1 << 62


def sample_of(t_s: float) -> int:
    """The first sample k with ``k * TS_S >= t_s - EPS_S``."""
    k = max(0, math.floor((t_s - EPS_S) / TS_S))
    while k * TS_S < t_s - EPS_S:
        k += 1
    while k > 0 and (k - 1) * TS_S >= t_s - EPS_S:
        k -= 1
    return k


class Schedule:
    """(sample, name, value) changes in time order; :meth:`due` runs once per sample."""

    def __init__(self, events):
        """``events``: (t_s, name, value); equal times keep the given order."""
        self.items = sorted(((sample_of(t), i, n, v) for i, (t, n, v) in enumerate(events)))
        self.items = [(k, n, v) for k, _, n, v in self.items]
        self.i = 0
        #: the sample of the next change (a large number when none is left): the once-per-sample
        #: test is ``k >= schedule.next_k``, an integer comparison
        self.next_k = self.items[0][0] if self.items else NEVER

    def pop_due(self, k: int) -> list:
        """The (name, value) changes due at or before sample k, consumed (call when
        ``k >= next_k``: it allocates the list)."""
        out = []
        while self.i < len(self.items) and self.items[self.i][0] <= k:
            _, n, v = self.items[self.i]
            self.i += 1
            out.append((n, v))
        self.next_k = self.items[self.i][0] if self.i < len(self.items) else NEVER
        return out

    def __len__(self) -> int:
        return len(self.items)
