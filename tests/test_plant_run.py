"""The plant's native sample loop (plantio.c ``pio_run``, issue 10: the plant's CPU) against the
Python that it replaces: the wake-up lead's rule (``pio_tick_woke`` against
:meth:`TickSchedule.woke`) and the sensor (``pio_measure`` against
:meth:`MaglevSimulator.measure`) step by step and bit for bit; then the real plant and
controller over real DDS on both real-time paths, every sample of the plant's own trace against
the seeded sensor model, across a parameter change made through the parameter service while the
C loop runs (it must hand that sample back to Python).

Tried by hand, each fails here: the spin mean's shift by 5 instead of 6, the lead's clamp
dropped, the noise index not written back (a block's samples measured twice), the sensor's
parameters read once at start (the change never reaches C), ``poke`` not set on a change."""
from __future__ import annotations

import ctypes
import random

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


def _noise(seed: int, n: int) -> np.ndarray:
    """The simulator's sensor noise, sample by sample (its 4096-sample blocks)."""
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.standard_normal(4096) for _ in range(n // 4096 + 1)])[:n]


@pytest.mark.parametrize("hot_path", ["native", "python"])
def test_every_sample_of_the_live_loop_is_the_sensor_model(nodes, probe, tmp_path, hot_path):
    """The real plant (seed 7) and controller, real time: the plant's own trace has samples 0,
    1, 2, ... with none missing or repeated, and every measured gap is exactly the seeded sensor
    model of that sample's true gap, y_k = clamp(gain x_k + bias + std n_k), bit for bit. A
    sensor bias set through the parameter service while the loop runs takes effect at one
    sample, k*: the model with the old bias holds before it, the new one from it on. The probes
    (``--stats-out``) are each sample's: its slot, and for a sample answered in its own wait,
    t_k -> taken minus publish -> taken is exactly its publish's lateness."""
    import json

    seed, bias = 7, 3e-5
    out, stats = tmp_path / "plant_trace.csv", tmp_path / "plant.json"
    rt = ("-p", f"hot_path:={hot_path}")
    plant = nodes.start("plant", "-p", "timing:=realtime", "-p", f"seed:={seed}", *rt,
                        node_args=("--trace-out", str(out), "--stats-out", str(stats)))
    nodes.start("controller", *rt)
    probe.wait_sim(1.5, timeout=60, procs=nodes)
    t_set = probe.t_sim
    ok, why = probe.s.set_param("/plant_sim", "sensor_bias_m", bias)
    assert ok, why
    t_done = probe.t_sim
    probe.wait_sim(probe.t_sim + 1.5, timeout=60, procs=nodes)
    with probe.lock:
        _, d = probe.diag["/plant_sim"][-1]
    assert d["hot_path"] == hot_path, d
    nodes.alive()
    from conftest import stop_processes

    assert stop_processes([plant]) == [0]  # the trace is written on the way out
    t = trace.read(out)
    k, x, y = t["k"], t["gap_m"], t["y_m"]
    assert len(k) > 2500 and np.array_equal(k, np.arange(len(k))), "samples missing or repeated in the trace"
    n = _noise(seed, len(k))
    lo, hi = NOMINAL.gap_min_m, NOMINAL.gap_max_m

    def model(b):
        return np.clip(1.0 * x + b + 2e-6 * n, lo, hi)

    old, new = y == model(0.0), y == model(bias)
    assert np.all(old | new), f"samples {np.flatnonzero(~(old | new))[:5]} match neither sensor model"
    k_star = int(np.argmax(new & ~old))
    # the change reaches the loop at its next sample (true_state, behind which t_sim lags, is
    # published every few samples): not at the C loop's next hand-back for another reason
    assert t_set * 1000 - 50 <= k_star <= t_done * 1000 + 200, f"set at t_sim {t_set:.3f}-{t_done:.3f} s, effective at sample {k_star}"
    assert np.all(old[:k_star]) and np.all(new[k_star:]), "the sensor bias came and went"
    pr = json.loads(stats.read_text())
    n_k = len(k)
    slot, late = np.array(pr["slot"][:n_k]), np.array(pr["tick_lateness_ns"][:n_k])
    lat, rtt = np.array(pr["latency_ns"][:n_k]), np.array(pr["publish_to_command_ns"][:n_k])
    skipped = pr["stall_skipped_samples"]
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

