"""The simulator's C step (gimc_ros/ros/simstep.c) against the Python MaglevSimulator.

The independent expectation is the Python simulator itself (the offline model every study and
the paper's reproduction use): the C twin must give the same trajectory bit for bit. Mutants of
simstep.c tried by hand: v4 = v + h a2 (differs at sample 0), NaN not caught by the clip (NaN
gap at the first NaN command): both fail these tests.
"""
from __future__ import annotations

import math

import pytest

from gimc_ros.control.design import GimcDesign, load_threshold
from gimc_ros.control.stepper import GimcStepper
from gimc_ros.ros import sim_native  # no ROS processes: gcc (against the wheels' rcl) and ctypes
from gimc_ros.sim.simulator import MaglevSimulator, SimConfig


@pytest.fixture(scope="module")
def lib():
    return sim_native.load()  # builds and runs the load-time check (NativeUnavailable if it fails)


def test_load_time_check_passes_and_covers_contacts(lib):
    """The check at load drives touches, drops, releases, saturation and NaN commands."""
    a, b = MaglevSimulator(SimConfig(seed=5)), sim_native.NativeMaglev(SimConfig(seed=5), lib=lib)
    assert sim_native.compare(a, b) is None
    kinds = {e.kind for e in a.events}
    assert {"touch", "drop", "release"} <= kinds and a.saturated_commands > 0, (kinds, a.saturated_commands)


def _closed_loop(sim, n: int, faults: dict) -> list:
    """GIMC (the shipped design) around the simulator with every runtime fault switched on
    mid-run (the attributes the plant node sets from its parameters), a 1 mm step, a reset, one
    command per sample at a varying latency; the state of each sample."""
    stepper = GimcStepper(GimcDesign.build(), load_threshold())
    rows = []
    for k in range(n):
        if k in faults:
            for name, value in faults[k].items():
                setattr(sim, name, value)
        if k == 2500:
            sim.reset()
        y = sim.measure()
        u = float(stepper.step(y, 1e-3 if k >= 800 else 0.0).current_A)  # a float, as the wire gives it
        sim.command(u, 1e-4 * (1 + k % 5))
        sim.advance()
        rows.append((y, sim.gap_m, sim.vel_m_s, sim.current_A, sim.substep, sim.contact, sim.saturated_commands))
    return rows


FAULTS = {300: {"delay_s": 0.0015}, 600: {"delay_s": 0.0}, 900: {"mass_kg": 0.197},
          1200: {"sensor_gain": 1.05, "sensor_bias_m": 2e-5}, 1500: {"coil_gain": 0.8},
          1800: {"force_disturbance_N": 0.5, "noise_std_m": 5e-6}, 2100: {"delay_s": 0.004}}


def test_closed_loop_with_every_fault_and_a_reset_is_bit_identical(lib):
    a = _closed_loop(MaglevSimulator(SimConfig(seed=11)), 3000, FAULTS)
    b_sim = sim_native.NativeMaglev(SimConfig(seed=11), lib=lib)
    b = _closed_loop(b_sim, 3000, FAULTS)
    first = next((k for k, (ra, rb) in enumerate(zip(a, b)) if ra != rb), None)
    assert first is None, (first, a[first], b[first])
    assert all(math.isfinite(r[1]) for r in b)
    assert sum(r[5] is None for r in b) > 2900, "the loop should levitate the ball nearly throughout"
    assert b_sim.t_s == pytest.approx(3.0) and b_sim.sample == 3000


def test_attributes_read_and_write_through(lib):
    """The plant node reads and sets these on the simulator: they must reach the C state."""
    s = sim_native.NativeMaglev(lib=lib)
    s.reset(gap_m=7e-3, current_A=1.1)
    assert (s.gap_m, s.vel_m_s, s.current_A, s.contact) == (7e-3, 0.0, 1.1, None)
    s.command(1.3, 0.0)
    s.advance(1)
    assert s.current_A == 1.3 and s.substep == 1
    s.command(-1.0, 0.0)
    s.advance(1)
    assert s.current_A == 0.0 and s.saturated_commands == 1  # clipped to current_min_A
    s.command(0.0, 0.0)
    s.advance(3000)  # free fall onto the support
    assert s.contact == "drop" and s.events[-1].kind == "drop" and s.gap_m == s.p.gap_max_m


def test_full_queue_and_long_advances_match(lib):
    """The queue's overflow (more than QUEUE_LEN commands pending: the oldest dropped; a C that
    drops the newest instead, tried by hand, fails here) and advances longer than a sample and
    than the C event buffer (2000 substeps, through a drop, a release and a touch) as in Python."""
    from gimc_ros.sim.simulator import QUEUE_LEN
    a, b = MaglevSimulator(SimConfig(seed=2)), sim_native.NativeMaglev(SimConfig(seed=2), lib=lib)
    for sim in (a, b):
        for j in range(QUEUE_LEN + 77):  # one sample's worth of commands, each due later than the last
            sim.command(0.2 + 1e-3 * (j % 1500), 1e-4 * j)
    rows = {id(s): [] for s in (a, b)}
    for sim in (a, b):
        for _ in range(300):
            sim.advance(37)
            rows[id(sim)].append((sim.gap_m, sim.vel_m_s, sim.current_A, sim.contact, sim.saturated_commands))
        sim.command(2.5, 0.0)
        sim.advance(2000)  # pulled onto the magnet and held there
        rows[id(sim)].append((sim.gap_m, sim.vel_m_s, sim.current_A, sim.contact))
    assert rows[id(a)] == rows[id(b)]
    assert a.events == b.events and len(a.events) >= 2, a.events[:4]
