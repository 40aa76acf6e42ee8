"""The plant's native sample loop (plantio.c ``pio_run``, issue 10: the plant's CPU) against the
Python that it replaces: the wake-up lead's rule (``pio_tick_woke`` against
:meth:`TickSchedule.woke`), the sensor (``pio_measure`` against :meth:`MaglevSimulator.measure`)
and the next sample (``pio_next`` against the plant's Python sample) step by step and bit for
bit; then the real plant and controller over real DDS on both real-time paths, every sample of
the plant's own trace against the seeded sensor model, across a scenario file's event and a
parameter change made through the parameter service while the C loop runs (it must hand those
samples back to Python).

Tried by hand, each fails here: the spin mean's shift by 5 instead of 6, either of the lead's
clamps dropped, the budget ignored, the noise index not written back (a block's samples
measured twice), the forces read once (a mass change never reaches C), the answered flag not
cleared, ``poke`` not set on a change, the scenario's sample not handed back, a hand-back every
sample."""
from __future__ import annotations

import ctypes
import random
import time

import numpy as np
import pytest

from gimc_ros.control.plant import NOMINAL
from gimc_ros.ros import plant_native as pn
from gimc_ros.ros.sim_native import NativeMaglev
from gimc_ros.sim import trace
from gimc_ros.sim.simulator import MaglevSimulator, SimConfig
from gimc_ros.sim.ticks import TickSchedule

P = 1_000_000


def _schedule() -> TickSchedule:
    return TickSchedule(P, clock=lambda: 0, sleep_until_ns=lambda t: None)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_tick_woke_in_c_is_the_schedules_rule(seed):
    """Quiet and noisy stretches (the busy-wait over its budget, so the lead only comes down),
    every wake-up early (the lead down to its floor) or late (up to its cap): after every sample the C lead, spin mean
    and lateness equal TickSchedule's; a stall changes only the lateness in C (the schedule
    skips in Python)."""
    lib = pn.load()
    rnd = random.Random(seed)
    ticks = _schedule()
    ticks.start(10 * P)
    run = pn.Run.for_schedule(ticks, 1, 10)
    run.lead_ns, run.spin_ns = ticks.lead_ns, ticks.spin_ns
    budget_hit, leads = False, set()
    for k in range(12_000):
        stretch = (k // 1500) % 4
        dl = ticks.deadline_ns()
        if stretch == 0:  # a quiet host: the sleeps 20-120 us late
            now = dl - ticks.lead_ns + rnd.randint(20_000, 120_000)
        elif stretch == 1:  # every wake-up early: the lead comes down to its floor
            now = dl - rnd.randint(1_000, 5_000)
        elif stretch == 2:  # a noisy host: 0-600 us late
            now = dl - ticks.lead_ns + rnd.randint(0, 600_000)
        else:  # every wake-up after the deadline: the lead goes up to its cap
            now = dl + rnd.randint(1_000, 50_000)
        run.t0_ns, run.k = ticks.t0_ns, ticks.k
        assert lib.pio_tick_woke(ctypes.byref(run), now) == 0
        assert ticks.woke(now) == 0
        assert (run.lead_ns, run.spin_ns, run.over_ns) == (ticks.lead_ns, ticks.spin_ns, ticks.over_ns), k
        budget_hit |= ticks.spin_ns > ticks.spin_budget_ns
        leads.add(ticks.lead_ns)
        ticks.advance()
    assert budget_hit and {ticks.lead_min_ns, ticks.lead_max_ns} <= leads, "a clamp or the budget never acted"
    before = (run.lead_ns, run.spin_ns)
    run.t0_ns, run.k = ticks.t0_ns, ticks.k
    assert lib.pio_tick_woke(ctypes.byref(run), ticks.deadline_ns() + ticks.stall_ns + 1) == 1
    assert (run.lead_ns, run.spin_ns, run.over_ns) == (*before, ticks.stall_ns + 1)


def test_measure_in_c_is_the_simulators_sensor():
    """Two twins driven alike, sample by sample: the C sensor (the Run filled as the plant fills
    it before each pio_run) reads what MaglevSimulator.measure reads, bit for bit, while the
    sensor's gain, bias and noise change, at both saturations, and across the noise block's end
    (where the plant measures in Python: the block refilled)."""
    lib = pn.load()
    cfg = SimConfig(seed=11)
    py, c = MaglevSimulator(cfg), NativeMaglev(cfg)
    ticks = _schedule()
    run = pn.Run.for_schedule(ticks, 1, 10)
    run.sim = ctypes.addressof(c._s)
    python_reads = 0
    for k in range(9000):
        if k % 1500 == 0:  # a fault changes the sensor (through the queue, in a sample Python runs)
            gain, bias, std = 1.0 + 0.05 * (k // 1500), (k // 1500 - 2) * 1e-4, 2e-6 * (k // 1500 % 3)
            for s in (py, c):
                s.sensor_gain, s.sensor_bias_m, s.noise_std_m = gain, bias, std
        if 4000 <= k < 4100:  # far off the sensor's range both ways
            for s in (py, c):
                s.sensor_bias_m = 0.02 if k % 2 else -0.02
        for s in (py, c):
            s.command(0.9 + 0.3 * np.sin(k / 50.0), 2e-4)
            s.advance()
        y_py = py.measure()
        run.enter(ticks, c, 1 << 62, 0, None)
        if run.noise_i >= run.noise_n:  # pio_run hands this sample back: Python refills and measures
            y_c = c.measure()
            python_reads += 1
        else:
            y_c = lib.pio_measure(ctypes.byref(run))
            run.leave(ticks, c, None)
        assert y_c == y_py or (y_c != y_c and y_py != y_py), f"sample {k}: C {y_c!r} != Python {y_py!r}"
    assert python_reads == 2  # the 4096-sample block ended twice


def test_next_sample_in_c_is_the_plants_sample():
    """pio_next (the next sample: integrated, measured, marked unanswered) against the plant's
    Python sample on a twin, sample by sample and bit for bit, while the mass, the coil's gain
    and an external force change (each change in a sample Python runs, the Run refilled after
    it, as at a hand-back), the ball is dropped and caught again (a contact event hands the
    sample back: Python drains the events and measures), and the noise block ends twice."""
    lib = pn.load()
    cfg = SimConfig(seed=4)
    py, c = MaglevSimulator(cfg), NativeMaglev(cfg)
    ticks = _schedule()
    run = pn.Run.for_schedule(ticks, 1, 10)
    book = pn.Book(k=0, substeps=10, period_ns=P)
    pio = pn.PlantIO.__new__(pn.PlantIO)  # only for attach_run's pointers: no rcl endpoints
    pio.lib = lib
    pio.attach_run(run, c)
    run.enter(ticks, c, 1 << 62, 0, None)
    handed = {"events": 0, "noise": 0, "change": 0}
    for k in range(1, 9000):
        u = 0.0 if 3000 <= k < 3040 else 2.0 if 6000 <= k < 6030 else 0.75 + 0.2 * np.sin(k / 40.0)
        for s in (py, c):
            s.command(u, 3e-4)
        change = k % 1700 == 0
        if change or run.noise_i >= run.noise_n:  # a sample Python runs: the change, or a refill
            handed["change" if change else "noise"] += 1
            for s in (py, c):
                if change:
                    s.mass_kg, s.coil_gain = NOMINAL.mass_kg * (1 + 0.1 * (k // 1700)), 1 - 0.05 * (k // 1700)
                    s.force_disturbance_N = 0.05 * (k // 1700 % 2)
                s.advance()
            y_c, ticks.k = c.measure(), k
            book.flags[k % pn.RING], book.k = 0, k
            run.enter(ticks, c, 1 << 62, 0, None)
        else:
            py.advance()
            book.flags[k % pn.RING] = 1
            rc = lib.pio_next(ctypes.byref(run), ctypes.byref(book))
            assert run.k == k
            if rc == pn.RUN_EVENTS:  # Python measures this one
                handed["events"] += 1
                run.leave(ticks, c, None)
                c._drain_events()
                y_c = c.measure()
                book.flags[k % pn.RING], book.k = 0, k
                run.enter(ticks, c, 1 << 62, 0, None)
            else:
                assert rc == pn.RUN_DONE and book.k == k and book.flags[k % pn.RING] == 0
                y_c = run.gap
                run.leave(ticks, c, None)
        y_py = py.measure()
        st_py = (py.gap_m, py.vel_m_s, py.current_A, py.substep, py.contact, py.saturated_commands, y_py)
        st_c = (c.gap_m, c.vel_m_s, c.current_A, c.substep, c.contact, c.saturated_commands, y_c)
        assert st_c == st_py, f"sample {k}: C {st_c} != Python {st_py}"
    assert py.events == c.events and len(py.events) >= 4, (py.events[:6], c.events[:6])
    assert handed["events"] >= 4 and handed["noise"] == 2 and handed["change"] == 5, handed


def _noise(seed: int, n: int) -> np.ndarray:
    """The simulator's sensor noise, sample by sample (its 4096-sample blocks)."""
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.standard_normal(4096) for _ in range(n // 4096 + 1)])[:n]


@pytest.mark.parametrize("hot_path", ["native", "python"])
def test_every_sample_of_the_live_loop_is_the_sensor_model(nodes, probe, tmp_path, hot_path):
    """The real plant (seed 7, ``--duration 5``) and controller, real time: the plant's own trace
    has samples 0 ... 4999, none missing or repeated, and every measured gap is exactly the
    seeded sensor model of that sample's true gap, y_k = clamp(x_k + bias + std n_k), bit for
    bit, with the bias a scenario file sets at sample 1000 exactly and the one set through the
    parameter service while the loop runs from one sample k2 on (its next). On the native path
    C runs several samples a call (``loop_handbacks``). The probes (``--stats-out``) are each
    sample's: its slot, and for a sample answered in its own wait, t_k -> taken minus publish
    -> taken is exactly its publish's lateness."""
    import json

    seed, b1, b2, n_run = 7, 2e-5, 5e-5, 5000
    out, stats, case = tmp_path / "plant_trace.csv", tmp_path / "plant.json", tmp_path / "case.yaml"
    case.write_text(f"version: 1\nname: live\nduration_s: {n_run / 1000}\nevents:\n  - {{t_s: 1.0, sensor_bias_m: {b1}}}\n")
    rt = ("-p", f"hot_path:={hot_path}")
    plant = nodes.start("plant", "-p", "timing:=realtime", "-p", f"seed:={seed}", "-p", f"scenario_file:={case}", *rt,
                        node_args=("--trace-out", str(out), "--stats-out", str(stats), "--duration", str(n_run / 1000)))
    nodes.start("controller", *rt)
    probe.wait_sim(0.5, timeout=60, procs=nodes)
    # the plant's schedule from the wall clock: sample k is due at sample 0's stamp + k ms (later
    # after stall skips), so at wall-clock sample k no later sample had begun. Not the probe's
    # t_sim, from received stamps: beside a CPU hog it lagged 0.59 s once (hog run 3 on 785492c)
    # and over 1.2 s once (hog run 3 on 78bdfe6: the probe waiting for t_sim 3.0 after the set
    # saw the plant finish its 4 s first)

    def wall_k() -> float:
        return (time.time_ns() - probe.stamp0) / 1e6

    while wall_k() < 1500:
        nodes.alive()
        time.sleep(0.01)
    k_sent = wall_k()
    ok, why = probe.s.set_param("/plant_sim", "sensor_bias_m", b2)
    k_done = wall_k()  # the reply: the change was queued by now
    assert ok, why
    assert plant.wait(timeout=60) == 0  # --duration: it stops itself, and writes the trace

    # the whole run's figures from the plant itself (--stats-out), not from a status the lagging
    # probe may never get once the plant has exited
    pr = json.loads(stats.read_text())
    assert pr["hot_path"] == hot_path, {k: pr[k] for k in ("hot_path", "published", "loop_handbacks")}
    if hot_path == "native":
        assert 0 < pr["loop_handbacks"] < pr["published"] / 2, f"{pr['loop_handbacks']} pio_run calls for {pr['published']} samples"
    t = trace.read(out)
    k, x, y = t["k"], t["gap_m"], t["y_m"]
    assert np.array_equal(k, np.arange(n_run)), f"{len(k)} rows, not samples 0 ... {n_run - 1} once each"
    n = _noise(seed, len(k))
    lo, hi = NOMINAL.gap_min_m, NOMINAL.gap_max_m

    def model(b):
        return np.clip(x + b + 2e-6 * n, lo, hi)

    m0, m1, m2 = (y == model(b) for b in (0.0, b1, b2))
    assert np.all(m0[:1000]) and not np.any(m1[:1000] & ~m0[:1000]), "before sample 1000: not the unbiased sensor"
    assert k_done < n_run - 200, f"the set's reply came at wall-clock sample {k_done:.0f}, too late to check in this run"
    k2 = 1000 + int(np.argmax(m2[1000:] & ~m1[1000:]))
    assert np.all(m1[1000:k2]) and np.all(m2[k2:]), f"the scenario's bias from 1000, the set one from {k2}: not so"
    assert not np.all(m0[1000:k2]), "the scenario's event never took effect"
    # the set reaches the loop at its next sample, not at the C loop's next hand-back for another
    # reason: after the request left (a stall skip holds the samples back from the wall clock by
    # the skipped slots; a sample up to STALL_NS, 5 ms, late is not skipped: the - 5), by the
    # reply's sample + 200
    skipped = pr["stall_skipped_samples"]
    assert k_sent - skipped - 5 <= k2 <= k_done + 200, \
        f"set at wall-clock sample {k_sent:.0f}, replied by {k_done:.0f}, effective at sample {k2} ({skipped} slots skipped)"
    n_k = len(k)
    slot, late = np.array(pr["slot"][:n_k]), np.array(pr["tick_lateness_ns"][:n_k])
    lat, rtt = np.array(pr["latency_ns"][:n_k]), np.array(pr["publish_to_command_ns"][:n_k])
    assert np.all(slot >= np.arange(n_k)) and np.all(np.diff(slot) >= 1) and slot[-1] <= n_k - 1 + skipped, "slots"
    assert np.all(np.isfinite(late)) and np.all(late >= 0), "a sample without its lateness"
    own = np.isfinite(rtt)
    assert own.mean() > 0.5, f"only {own.mean():.1%} of the samples answered in their own wait"
    own &= late < 5_000_000  # a stalled sample's lateness is the stall (it was published on the moved schedule)
    gap_ns = lat[own] - rtt[own] - late[own]  # the publish's start minus the lateness's reading
    if hot_path == "native":  # one clock reading, both
        assert np.all(gap_ns == 0), f"t_k -> taken != lateness + publish -> taken at {np.flatnonzero(gap_ns)[:5]}"
    else:  # the lateness is read just before the publish
        assert np.all((gap_ns >= 0) & (gap_ns < 5_000_000)), f"lateness after the publish: {gap_ns.min()} ns"
    assert np.all(np.isfinite(np.array(pr["command_apply_ns"][:n_k])[own])), "an answer without its apply probe"



def test_a_stall_on_the_wake_up_after_a_freeze_keeps_the_freeze_as_the_samples_lateness(rclpy_default_context, monkeypatch):
    """The native loop's stall path, driven deterministically on a real plant node in this
    process (its loop thread waits for a controller that never comes; the test runs the
    samples): sample 0 due 0.4 s ago (a freeze: pio_run hands it back stalled), and the wake-up
    that follows the skip stalled too (20 ms slept before the real C cycle). Both skips are
    counted and the lateness recorded is the freeze's, with one sample published. Fails when the
    second stall's lateness replaces the first's (hog run 7 on 65dd8d9: a 0.42 s freeze
    recorded as 5.01 ms, the host freeze test red)."""
    from rclpy.parameter import Parameter

    from plant_sim_node.node import PlantSimNode

    node = None
    try:
        # rt_priority 0: the loop thread would raise this process's DDS threads to SCHED_FIFO for
        # the rest of the session; wait_for_subscribers 100: it stays parked, whoever joins
        node = PlantSimNode(parameter_overrides=[Parameter("rt_priority", value=0),
                                                 Parameter("wait_for_subscribers", value=100)])
        assert node.io is not None, "the native hot path did not load (see the node's warning)"
        real, calls = node.io.cycle, []

        def stalled_cycle(*a):  # a host stall between the skip and the next wake-up
            calls.append(a)
            if len(calls) == 1:
                time.sleep(0.02)
            return real(*a)

        monkeypatch.setattr(node.io, "cycle", stalled_cycle)
        t0 = time.monotonic_ns() - 400_000_000
        node._wall_minus_mono = time.time_ns() - time.monotonic_ns()
        node._t0_wall = t0 + node._wall_minus_mono
        node.ticks.start(t0)
        node._sync_book()
        assert node._sample_run(0, node._sample(0))
        r = node.run
        # every wake-up but the last stalled (a loaded host may add one), one sample published
        skips = (node.ticks.skips, len(calls), node.book.published)
        assert len(calls) >= 2 and skips == (len(calls), len(calls), 1), skips
        assert r.max_late_ns >= 400_000_000 and r.max_late_k == 0, (r.max_late_ns, r.max_late_k)
        assert node.ticks.skipped_ns >= 420_000_000, node.ticks.skipped_ns
    finally:
        if node is not None:
            node.stop()
            node.destroy_node()
