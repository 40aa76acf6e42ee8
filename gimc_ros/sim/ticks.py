"""The real-time tick scheduler of the plant, with no ROS: absolute deadlines, an adaptive
wake-up lead, and stall skips.

Sample k is due at t_k = t0 + k P on CLOCK_MONOTONIC (never chained relative sleeps, so the
schedule cannot drift). :meth:`TickSchedule.wake` sleeps to ``lead_ns`` before t_k and
:meth:`TickSchedule.spin_to_deadline` busy-waits the rest, so the sample is published on t_k
sharp. The lead adapts (:meth:`TickSchedule.woke`): it tracks the 95th percentile of how late
the sleeps wake, so the busy-wait is as short as the host allows (it was a fixed 150 us: about
10 % of a core at 1 kHz), within a budget: on a noisy host the p95 ran to the 300 us cap and the
plant busy-waited about 30 % of a core, so while the mean busy-wait is over SPIN_BUDGET of the
period the lead only comes down (the samples are then published up to the sleep's lateness after
t_k, as a plain sleep would). If the process itself stalled (woke more than ``stall_ns`` late: the
host, not the plant), the missed ticks are not replayed in a burst the controller could not
follow: the schedule moves on by whole periods and the skip is counted.
"""
from __future__ import annotations

import time

from .realtime import DeadlineSleeper

#: at 1 kHz the plant stops waiting for a sample's command this long before the next deadline,
#: to integrate the sample (at other rates in proportion: :attr:`TickSchedule.cutoff_ns`); a command
#: that arrives later is applied at the next sample instant (an error of at most this much, for
#: commands already ~0.85 ms late)
ADVANCE_LEAD_NS = 150_000
#: the wake-up lead starts here and adapts within [LEAD_MIN_NS, LEAD_MAX_NS]: clock_nanosleep wakes
#: 30-100 us late at p50 on these VMs (timer slack 1 ns; measured)
LEAD_START_NS = 150_000
LEAD_MIN_NS = 20_000
LEAD_MAX_NS = 300_000
#: quantile tracking of the wake-up lateness: up by LEAD_UP_NS when a wake-up came after the
#: deadline, down by LEAD_DOWN_NS otherwise: the lead settles where 5 % of wake-ups are late
LEAD_DOWN_NS = 100
LEAD_UP_NS = 1_900
#: the busy-wait's mean (over about 64 samples) may use this share of the period: 3 %, 30 us at
#: 1 kHz (the p95 tracking spent about 10 us a sample on a quiet host, 250 us on a noisy one)
SPIN_BUDGET = 0.03
#: a wake-up this late means the process stalled: the schedule skips instead of replaying
STALL_NS = 5_000_000


class TickSchedule:
    """Deadlines t_k = t0 + k P with an adaptive lead and stall skips. ``clock`` and
    ``sleep_until_ns`` are injectable (the tests drive a stall deterministically); ``adapt``
    False keeps the lead fixed."""

    def __init__(self, period_ns: int, lead_ns: int | None = None, stall_ns: int = STALL_NS,
                 clock=time.monotonic_ns, sleep_until_ns=None, adapt: bool = True):
        if lead_ns is None:
            lead_ns = min(LEAD_START_NS, period_ns // 2)
        if period_ns <= 0 or not (0 <= lead_ns < period_ns):
            raise ValueError(f"period_ns {period_ns} must be > 0 and lead_ns {lead_ns} in [0, period)")
        self.period_ns = period_ns
        self.lead_ns = lead_ns
        #: stop waiting for a sample's command this long before the next deadline
        self.cutoff_ns = ADVANCE_LEAD_NS * period_ns // 1_000_000
        self.stall_ns = stall_ns
        self.adapt = adapt
        self.lead_max_ns = max(lead_ns, min(LEAD_MAX_NS, period_ns // 2))
        self.lead_min_ns = min(LEAD_MIN_NS, lead_ns)
        self.spin_budget_ns = int(SPIN_BUDGET * period_ns)
        self.spin_ns = 0  #: the busy-wait before the deadline, a running mean over about 64 samples, ns
        self._clock = clock
        self._sleep = sleep_until_ns or DeadlineSleeper().sleep_until_ns
        self.t0_ns = 0
        self.k = 0
        self.skips = 0
        self.skipped_ns = 0
        self.over_ns = 0  #: how late the last wake-up was after its deadline (before any skip), ns

    def start(self, t0_ns: int) -> None:
        """Sample 0 at ``t0_ns``."""
        self.t0_ns, self.k = t0_ns, 0

    def deadline_ns(self, k: int | None = None) -> int:
        return self.t0_ns + (self.k if k is None else k) * self.period_ns

    def wake_ns(self) -> int:
        """Once per sample: when to wake for t_k (the deadline minus the lead)."""
        return self.t0_ns + self.k * self.period_ns - self.lead_ns

    def woke(self, now_ns: int) -> int:
        """Once per sample: a wake-up for t_k happened at ``now_ns``. Adapts the lead and returns
        the schedule shift (ns, 0 if none: no stall)."""
        dl = self.t0_ns + self.k * self.period_ns
        over = now_ns - dl
        self.over_ns = over
        if over <= self.stall_ns:
            if self.adapt:
                self.spin_ns += ((-over if over < 0 else 0) - self.spin_ns) >> 6
                up = over > 0 and self.spin_ns <= self.spin_budget_ns
                lead = self.lead_ns + (LEAD_UP_NS if up else -LEAD_DOWN_NS)
                self.lead_ns = self.lead_min_ns if lead < self.lead_min_ns else (self.lead_max_ns if lead > self.lead_max_ns else lead)
            return 0
        skip = (over // self.period_ns + 1) * self.period_ns
        self.t0_ns += skip
        self.skips += 1
        self.skipped_ns += skip
        return skip

    def wake(self) -> int:
        """Once per sample: sleep to t_k - lead; returns the schedule shift (ns, 0 if none)."""
        self._sleep(self.wake_ns())
        skip = self.woke(self._clock())
        if skip:
            self._sleep(self.wake_ns())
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
