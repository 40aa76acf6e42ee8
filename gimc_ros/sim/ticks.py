"""The real-time tick scheduler of the plant, with no ROS: absolute deadlines and stall skips.

Sample k is due at t_k = t0 + k P on CLOCK_MONOTONIC (never chained relative sleeps, so the
schedule cannot drift). :meth:`TickSchedule.wake` sleeps to ``lead_ns`` before t_k (time to
integrate the sample), :meth:`TickSchedule.spin_to_deadline` busy-waits the rest so the sample
is published on t_k sharp. If the process itself stalled (woke more than ``stall_ns`` late: the
host, not the plant), the missed ticks are not replayed in a burst the controller could not
follow: the schedule moves on by whole periods and the skip is counted.
"""
from __future__ import annotations

import time

from .realtime import DeadlineSleeper

#: sleep until this long before a deadline, integrate, then busy-wait to the deadline: clock_nanosleep
#: wakes 50-100 us late at p50 on these VMs (timer slack 1 ns; measured), so the sample is published
#: on t_k and not after it. A command of the previous sample that arrives in the last ADVANCE_LEAD_NS
#: before t_k is applied at t_k (an error of at most this much, for commands already ~0.85 ms late).
ADVANCE_LEAD_NS = 150_000
#: a wake-up this late means the process stalled: the schedule skips instead of replaying
STALL_NS = 5_000_000


class TickSchedule:
    """Deadlines t_k = t0 + k P with stall skips. ``clock`` and ``sleep_until_ns`` are injectable
    (the tests drive a stall deterministically)."""

    def __init__(self, period_ns: int, lead_ns: int = ADVANCE_LEAD_NS, stall_ns: int = STALL_NS,
                 clock=time.monotonic_ns, sleep_until_ns=None):
        if period_ns <= 0 or not (0 <= lead_ns < period_ns):
            raise ValueError(f"period_ns {period_ns} must be > 0 and lead_ns {lead_ns} in [0, period)")
        self.period_ns = period_ns
        self.lead_ns = lead_ns
        self.stall_ns = stall_ns
        self._clock = clock
        self._sleep = sleep_until_ns or DeadlineSleeper().sleep_until_ns
        self.t0_ns = 0
        self.k = 0
        self.skips = 0
        self.skipped_ns = 0
        self.over_ns = 0  #: how late the last wake-up was (before any skip), ns

    def start(self, t0_ns: int) -> None:
        """Sample 0 at ``t0_ns``."""
        self.t0_ns, self.k = t0_ns, 0

    def deadline_ns(self, k: int | None = None) -> int:
        return self.t0_ns + (self.k if k is None else k) * self.period_ns

    def wake(self) -> int:
        """Once per sample: sleep to t_k - lead; returns the schedule shift (ns, 0 if none)."""
        dl = self.t0_ns + self.k * self.period_ns
        self._sleep(dl - self.lead_ns)
        over = self._clock() - dl
        self.over_ns = over
        if over <= self.stall_ns:
            return 0
        skip = (over // self.period_ns + 1) * self.period_ns
        self.t0_ns += skip
        self.skips += 1
        self.skipped_ns += skip
        self._sleep(dl + skip - self.lead_ns)
        return skip

    def spin_to_deadline(self) -> int:
        """Once per sample: busy-wait to t_k (a few microseconds); returns the lateness (ns), which
        after a stall is the stall itself."""
        dl = self.t0_ns + self.k * self.period_ns
        clock = self._clock
        while clock() < dl:
            pass
        return self.over_ns if self.over_ns > self.stall_ns else clock() - dl

    def advance(self) -> None:
        """Once per sample: on to sample k + 1."""
        self.k += 1
