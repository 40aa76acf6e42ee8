"""The plant's command bookkeeping in C (plantio.c ``book_apply``) against the Python rules
(:meth:`plant_sim_node.hotpath.PlantHotPath._apply`), command by command.

The real-time plant's native path queues each command in the C simulator as it takes it and
counts it there; the Python path (and every node test that runs it) does the same in
``_apply``. The independent expectation is the Python code: one seeded stream of commands, of
every kind the loop meets (warm-up answers, NaN efforts, answers on time, late, repeated, to the
warm-up, to no recent sample, off-grid stamps, arrivals before the sample's start, stalls that
move the schedule, late answers stamped before a stall), goes through both, each with its own Book and its own simulator; after every
sample the two Books and the two simulators' states must be byte-identical. No ROS process: gcc
against the wheels' rcl, and ctypes.

Mutants of book_apply tried by hand, each fails here: the latency not clamped at 0 (a
simulator's queue differs), the repeat's transport not kept (the lat ring differs), the ring
window ``<=`` RING (unmatched differs), j rounded without the half period (flags differ).
"""
from __future__ import annotations

import ctypes
import math

import numpy as np
import pytest

from gimc_ros.ros import plant_native, sim_native
from gimc_ros.ros.plant_native import RING, Book, StructRing, apply_in_c, bind_book
from gimc_ros.sim.simulator import SUBSTEPS, SimConfig
from plant_sim_node.hotpath import PlantHotPath

NS = 1_000_000_000
P = 1_000_000  # 1 kHz


class _PythonSide(PlantHotPath):
    """The state ``_apply`` reads, as the node holds it (real time, no probes)."""

    lockstep = False
    probe = {}
    _sent_ns = 0

    def __init__(self, book: Book, sim):
        self.book, self.sim, self._lat, self._flags = book, sim, StructRing(book, "lat", "lat_n"), book.flags


def _book() -> Book:
    return Book(k=-1, period_ns=P, substeps=SUBSTEPS, sim_per_wall=1.0, late_ns=P // 2)


@pytest.fixture(scope="module")
def libs():
    return plant_native.load(), sim_native.load()


def _stream(rng, k: int, t0: int, wall0: int, wall_before: int | None):
    """Sample k's commands: (sec, nsec, current, arrival_ns) of every kind, seeded
    (``wall_before``: just after a stall, the stamps' origin before it)."""
    out = []
    for _ in range(rng.integers(0, 4)):
        kinds = ["on_time"] * 6 + ["late", "repeat", "old", "future", "warm_up", "nan", "off_grid"]
        kind = "before_stall" if wall_before is not None and rng.random() < 0.5 else rng.choice(kinds)
        origin = wall0
        if kind == "before_stall":  # a late answer to a sample stamped on the schedule the stall left
            origin, kind = wall_before, "late"
        j = {"late": k - int(rng.integers(1, 5)), "old": k - RING - int(rng.integers(0, 3)),
             "future": k + int(rng.integers(1, 3)), "warm_up": -int(rng.integers(1, 4))}.get(kind, k)
        off = int(rng.integers(-P // 2 + 1, P // 2)) if kind == "off_grid" else 0
        current = math.nan if kind == "nan" else float(rng.uniform(-0.5, 2.5))
        arrival = t0 + k * P + int(rng.integers(-P // 5, 3 * P // 2))  # also before the sample's start
        out.append((*divmod(origin + j * P + off, NS), current, arrival))
        if kind == "repeat":
            out.append(out[-1][:3] + (arrival + int(rng.integers(0, P // 4)),))
    return out


def _fields(b: Book) -> dict:
    return {n: getattr(b, n) for n, _ in Book._fields_ if n not in ("lat", "flags", "sim", "command", "substep")}


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_c_bookkeeping_equals_python_command_by_command(libs, seed):
    rng = np.random.default_rng(seed)
    sims = [sim_native.NativeMaglev(SimConfig(seed=seed)) for _ in range(2)]
    py_book, c_book = _book(), _book()
    bind_book(c_book, sims[1])
    py = _PythonSide(py_book, sims[0])
    t0, wall0 = 5_000_000_000, 1_700_000_000 * NS + 123_456_789
    first_answers, clamped, counted = 0, 0, 0
    wall_before = wall0
    answered_by_third = [0, 0, 0]
    for k in range(6000):
        for b in (py_book, c_book):
            b.k = k
            b.flags[k % RING] = 0  # as the node does at each sample (the ring reused)
            if k == 20:  # sample 0 of the real loop: commands before it are warm-up answers
                b.started = 1
            if k in (20, 3000, 4500):  # the schedule's origins (start, stalls of 7 and 3 periods)
                b.t0_ns, b.t0_wall_ns = t0, wall0
        for sim in sims:
            sim.delay_s = 0.002 if 2000 <= k < 2500 else 0.0
            if k:
                sim.advance()
        after_stall = wall_before if 3000 <= k < 3006 or 4500 <= k < 4506 else None
        for sec, nsec, current, arrival in _stream(rng, k, t0, wall0, after_stall):
            clamped += arrival < t0 + sims[0].sample * P
            counted += k >= 20 and current == current
            before = py_book.answered
            py._apply(sec, nsec, current, arrival)
            j = apply_in_c(c_book, sec, nsec, current, arrival)
            assert (j >= 0) == (py_book.answered > before), f"sample {k}: C says first answer {j}"
            first_answers += j >= 0
            answered_by_third[k // 2000] += j >= 0
            if j >= 0:
                assert c_book.flags[j % RING] == 1
        assert _fields(py_book) == _fields(c_book), f"sample {k}"
        assert bytes(py_book.flags) == bytes(c_book.flags) and bytes(py_book.lat) == bytes(c_book.lat), f"sample {k}"
        assert bytes(sims[0]._s) == bytes(sims[1]._s), f"sample {k}: the simulators differ"
        if k in (2999, 4499):
            wall_before = wall0
            t0, wall0 = t0 + (7 if k == 2999 else 3) * P, wall0 + (7 if k == 2999 else 3) * P
    # every branch was taken, so the equality above means something
    assert py_book.warm_answers > 0 and py_book.unmatched > 100 and py_book.late_commands > 100, _fields(py_book)
    assert first_answers == py_book.answered > 3000 and clamped > 100
    assert min(answered_by_third) > 1000, answered_by_third  # first answers all along, not repeats only
    assert py_book.commands == counted  # every command after sample 0 with an effort
    assert sims[0].saturated_commands > 0 and py_book.lat_n > RING


def test_the_native_plant_queues_in_its_own_simulator(libs):
    """bind_book points C at this simulator's state and its command function: a command
    applied through the book lands in that simulator's queue, at its arrival offset plus the
    simulator's present delay (MaglevSimulator.command's rule)."""
    sim = sim_native.NativeMaglev(SimConfig(seed=1))
    sim.delay_s = 0.0003
    b = _book()
    b.started, b.k, b.t0_ns, b.t0_wall_ns = 1, 0, 10 * NS, 1_700_000_000 * NS
    bind_book(b, sim)
    j = apply_in_c(b, 1_700_000_000, 0, 1.25, 10 * NS + 400_000)  # answers sample 0, 0.4 ms in
    s = sim._s
    assert j == 0 and (s.q_n, s.q_at[s.q_head], s.q_val[s.q_head]) == (1, 4 + 3, 1.25)
    assert ctypes.addressof(s) == b.sim


class _Reader:
    """The command subscription's take(), replaying given serialised messages."""

    def __init__(self, msgs):
        self.msgs = list(msgs)

    def take(self):
        return self.msgs.pop(0) if self.msgs else None


def test_python_path_takes_malformed_commands_as_the_c_does(libs):
    """A foreign writer's bytes on coil_current never stop the Python loop: too short for a
    stamp is dropped and counted (runt_commands), a truncated JointState is a command with no
    effort (as plantio.c's parser gives NaN: not applied), a good one is applied."""
    from gimc_ros.ros.cdr import JointStatePacker

    sim = sim_native.NativeMaglev(SimConfig(seed=1))
    b = _book()
    b.started, b.k, b.t0_ns, b.t0_wall_ns = 1, 0, 10 * NS, 1_700_000_000 * NS
    py = _PythonSide(b, sim)
    good = bytes(JointStatePacker("coil").pack(1_700_000_000, 0, 1.25))
    truncated = good[:20] + b"\xff" * 9  # a stamp, then a frame_id length past the end
    py.sub_cmd = _Reader([b"\x00\x01\x00\x00\x01", truncated, good])
    py._drain_commands()
    assert (b.runts, b.commands, b.answered) == (1, 1, 1)  # the truncated one: no effort, not counted
    assert math.isnan(libs[0].pio_effort0(truncated, len(truncated)))  # C's parser: no effort either
    assert sim._s.q_n == 1 and sim._s.q_val[sim._s.q_head] == 1.25
    bind_book(b, sim)
    assert apply_in_c(b, 1_700_000_000, 0, math.nan, 10 * NS) == -1 and b.commands == 1  # C: NaN alike
