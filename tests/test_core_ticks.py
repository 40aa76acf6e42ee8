"""The plant's tick scheduler and the recording check, driven deterministically (no clock, no ROS)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from gimc_ros.ros.recording import Bag, completeness
from gimc_ros.sim.ticks import LEAD_MAX_NS, LEAD_MIN_NS, SPIN_BUDGET, TickSchedule

P = 1_000_000


class FakeClock:
    """A clock that sleeps by jumping, plus stalls injected at given deadlines."""

    def __init__(self, stalls=None):
        self.t = 0
        self.stalls = dict(stalls or {})  # deadline index k -> extra ns before the wake-up returns
        self.k = 0

    def now(self):  # time passes by 1 us per reading (a busy-wait terminates)
        self.t += 1000
        return self.t

    def sleep_until(self, deadline):
        if deadline > self.t:
            self.t = deadline
        self.t += self.stalls.pop(self.k, 0)


def run(clock, n, lead=150_000, adapt=False):
    ts = TickSchedule(P, lead_ns=lead, clock=clock.now, sleep_until_ns=clock.sleep_until, adapt=adapt)
    ts.start(10 * P)
    out = []
    for _ in range(n):
        clock.k = ts.k
        skip = ts.wake()
        late = ts.spin_to_deadline()
        out.append((ts.k, ts.deadline_ns(), skip, late))
        ts.advance()
    return ts, out


def test_on_time_ticks_publish_on_the_deadline():
    ts, out = run(FakeClock(), 5)
    assert [d for _, d, _, _ in out] == [(10 + k) * P for k in range(5)]
    assert all(skip == 0 and 0 <= late <= 1000 for _, _, skip, late in out)
    assert ts.skips == 0


def test_a_stall_moves_the_schedule_on_by_whole_periods_and_is_counted():
    # sample 3 wakes 7.3 ms late (the process stalled): no burst of 7 replayed ticks; the schedule
    # moves on by 8 periods, sample 3 is published at its new deadline, and later ones follow
    clock = FakeClock({3: 7_300_000 + 150_000})
    ts, out = run(clock, 6)
    k3 = out[3]
    assert k3[2] == 8 * P and ts.skips == 1 and ts.skipped_ns == 8 * P
    assert k3[1] == (10 + 3 + 8) * P  # its deadline after the shift
    assert k3[3] == pytest.approx(7_300_000, abs=5000)  # lateness reported = the stall
    assert [d for _, d, _, _ in out[4:]] == [(10 + k + 8) * P for k in (4, 5)]
    assert all(skip == 0 for _, _, skip, _ in out[4:])


def test_a_late_wake_below_the_stall_limit_is_not_a_skip():
    ts, out = run(FakeClock({2: 4_000_000 + 150_000}), 4)
    assert ts.skips == 0 and out[2][3] == pytest.approx(4_000_000, abs=5000)  # late, counted, not skipped


class JitterClock(FakeClock):
    """Every sleep wakes late by a draw from ``late_ns`` (a wake-up's lateness on a VM)."""

    def __init__(self, late_ns):
        super().__init__()
        self.late = iter(late_ns)

    def sleep_until(self, deadline):
        self.t = max(self.t, deadline) + int(next(self.late))


def test_the_lead_settles_where_about_5_percent_of_wake_ups_are_late():
    rng = np.random.default_rng(3)
    late = 30_000 + rng.exponential(10_000, 40_000)  # p95 = 30 + 30 = 60 us
    ts, out = run(JitterClock(late), 20_000, adapt=True)
    tail = out[10_000:]
    share = np.mean([d > 2_500 for *_, d in tail])  # published after its deadline (not a fake-clock read)
    assert 0.02 < share < 0.10, share
    assert 45_000 < ts.lead_ns < 80_000, ts.lead_ns  # from 150 us down to about the p95
    assert all(skip == 0 for _, _, skip, _ in out)


def test_on_a_noisy_host_the_busy_wait_keeps_to_its_budget():
    # the sleep wakes 30 us late, but one in eight wake-ups 0-2 ms late (a noisy VM): the p95 is
    # far over the cap, and tracking it alone spun 222 us a sample (22 % of a core; measured with
    # SPIN_BUDGET set to 10)
    rng = np.random.default_rng(4)
    late = 30_000 + np.where(rng.random(40_000) < 0.125, rng.uniform(0, 2_000_000, 40_000), 0)
    clock = JitterClock(late)
    ts = TickSchedule(P, clock=clock.now, sleep_until_ns=clock.sleep_until)
    ts.start(10 * P)
    spins = []
    for _ in range(20_000):
        ts.wake()
        spins.append(max(0, -ts.over_ns))  # the wait from the wake-up to the deadline
        ts.spin_to_deadline()
        ts.advance()
    mean_spin = np.mean(spins[5_000:])
    assert mean_spin < 1.3 * SPIN_BUDGET * P, mean_spin  # 33 us; the old rule 222 us
    assert ts.lead_ns > 40_000, ts.lead_ns  # still ahead of the usual 30 us: not collapsed to the floor
    assert np.mean(np.array(spins[5_000:]) > 0) > 0.5  # most samples still published on t_k


def test_the_lead_stays_within_its_bounds_and_a_stall_does_not_move_it():
    ts, _ = run(FakeClock(), 3_000, adapt=True)  # never late: down to the floor
    assert ts.lead_ns == LEAD_MIN_NS
    ts, _ = run(JitterClock([900_000] * 3_000), 3_000, adapt=True)  # always 0.9 ms late: up to the cap
    assert ts.lead_ns == min(LEAD_MAX_NS, P // 2)
    clock = FakeClock({3: 7_300_000})
    ts, out = run(clock, 5, adapt=True)
    assert ts.skips == 1 and ts.lead_ns == 150_000 - 4 * 100  # four on-time wake-ups; the stall left it alone


def _bag(gap_stamps, cmd_stamps, residuals):
    def msgs(stamps):
        return [SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=s // 10**9, nanosec=s % 10**9)))
                for s in stamps]
    b = Bag(path=None)
    for name, m in (("/gap", msgs(gap_stamps)), ("/coil_current", msgs(cmd_stamps)),
                    ("/residual", [SimpleNamespace(data=0.0)] * residuals)):
        b.messages[name] = m
        b.counts[name] = len(m)
    return b


def test_completeness_finds_dropped_and_mismatched_samples():
    stamps = [10**9 + k * P for k in range(100)]
    whole = _bag(stamps, stamps, 100)
    res = completeness(whole, {"published": 100}, {"published": 100})
    assert res["complete"] is False  # residual_f and switch_state were not recorded at all
    assert res["topics"]["gap"]["missing"] == 0 and res["topics"]["residual_f"]["missing"] == 100
    dropped = _bag(stamps[:50] + stamps[53:], stamps, 97)
    res = completeness(dropped, {"published": 100}, {"published": 100})
    assert res["topics"]["gap"]["missing"] == 3 and res["topics"]["residual"]["missing"] == 3
    assert res["commands_echo_recorded_samples"] == 97  # 3 commands name samples not in the bag
    shuffled = _bag(stamps[:10] + [stamps[5]] + stamps[10:], stamps, 100)
    assert completeness(shuffled, {"published": 101}, {"published": 100})["gap_stamps_increasing"] is False
    wrong = _bag(stamps, [s + 400_000 for s in stamps], 100)  # commands echo no recorded stamp
    assert completeness(wrong, {"published": 100}, {"published": 100})["commands_echo_recorded_samples"] == 0
    assert np.all(np.diff(whole.stamps_ns("gap")) == P)


def test_a_tuned_thread_carries_its_python_name_to_the_os():
    """ps -L / top -H show the loop threads by name (PR_SET_NAME), truncated to 15 bytes."""
    import threading

    from gimc_ros.sim.realtime import tune_thread_for_latency

    seen = {}

    def body():
        tune_thread_for_latency(0)
        with open(f"/proc/self/task/{threading.get_native_id()}/comm") as f:
            seen["comm"] = f.read().strip()
    t = threading.Thread(target=body, name="controller_loop_and_more")
    t.start()
    t.join()
    assert seen["comm"] == "controller_loop"
