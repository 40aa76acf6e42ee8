"""The simulator's sample step in C for the real-time plant: ``gimc_ros/ros/simstep.c``.

:class:`NativeMaglev` is a :class:`~gimc_ros.sim.simulator.MaglevSimulator` whose integration
(RK4 of (8)-(9), the command queue, the stops) runs in C: about 1 us a sample instead of the
Python's 12-20 us (issue 10: the plant's CPU). The state lives in a ctypes structure behind the
same attributes; the faults' parameters and the events stay Python, and so does the sensor
here (plantio.c ``pio_measure`` reads the same noise block in the plant's native sample loop,
which also calls ``ms_advance`` itself, without the GIL). :func:`load` builds the library (gcc,
cached like the other native parts; loaded as a ``PyDLL``: a call from Python, of a
microsecond, keeps the GIL, so the loop thread offers no other thread the GIL in the middle of a
sample) and checks it against
the Python simulator through touches, drops, saturation and a changing delay: bit-identical or
:class:`~gimc_ros.ros.native.NativeUnavailable`.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

from ..control.plant import G_M_S2
from ..sim.simulator import H_S, QUEUE_LEN, SUBSTEPS, Event, MaglevSimulator, SimConfig
from .native import NativeUnavailable, build_and_load, declare

SOURCE = Path(__file__).with_name("simstep.c")
MAX_EVENTS = 64  #: simstep.c MAX_EVENTS
CONTACT = (None, "touch", "drop")
EVENT_KIND = (None, "touch", "drop", "release")
_d, _i64 = ctypes.c_double, ctypes.c_int64


class _State(ctypes.Structure):
    """simstep.c ms_t."""

    _fields_ = [("gap_m", _d), ("vel_m_s", _d), ("current_A", _d),
                ("substep", _i64), ("contact", _i64), ("saturated", _i64),
                ("h", _d), ("x0", _d), ("lo", _d), ("hi", _d), ("cmin", _d), ("cmax", _d), ("g", _d), ("delay_s", _d),
                ("q_head", _i64), ("q_n", _i64), ("n_events", _i64), ("lost_events", _i64),
                ("ev_kind", _i64 * MAX_EVENTS), ("ev_substep", _i64 * MAX_EVENTS), ("ev_gap", _d * MAX_EVENTS),
                ("q_at", _i64 * QUEUE_LEN), ("q_val", _d * QUEUE_LEN)]


def _field(name: str) -> property:
    def get(self):
        return getattr(self._s, name)

    def put(self, value) -> None:
        setattr(self._s, name, value)
    return property(get, put)


class NativeMaglev(MaglevSimulator):
    """MaglevSimulator with advance() and command() in C (same attributes, same trajectory)."""

    gap_m = _field("gap_m")
    vel_m_s = _field("vel_m_s")
    current_A = _field("current_A")
    delay_s = _field("delay_s")
    substep = _field("substep")
    saturated_commands = _field("saturated")
    contact = property(lambda self: CONTACT[self._s.contact],
                       lambda self, c: setattr(self._s, "contact", CONTACT.index(c)))

    def __init__(self, config: SimConfig | None = None, gap_m: float | None = None, lib=None):
        self._lib = lib or load()
        self._s = s = _State()
        p = (config or SimConfig()).params
        s.h, s.x0, s.lo, s.hi, s.cmin, s.cmax, s.g = (H_S, p.x0_m, p.gap_min_m, p.gap_max_m, p.current_min_A,
                                                      p.current_max_A, G_M_S2)
        self._ps = ctypes.pointer(s)
        self._adv, self._cmd = self._lib.ms_advance, self._lib.ms_command
        super().__init__(config, gap_m)
        del self._q_at, self._q_val, self._q_head, self._q_n  # the queue is the C one

    def advance(self, n_substeps: int = SUBSTEPS) -> None:
        """Once per sample: integrate ``n_substeps`` steps of 0.1 ms in C (k/m and g + F_d/m
        computed here, as :meth:`MaglevSimulator.advance` computes them)."""
        k_m, g0 = self.forces()
        while n_substeps > 0:  # at most one event a substep: drained before the C buffer can fill
            m = n_substeps if n_substeps < MAX_EVENTS else MAX_EVENTS
            self._adv(self._ps, m, k_m, g0)
            if self._s.n_events:
                self._drain_events()
            n_substeps -= m

    def forces(self) -> tuple[float, float]:
        """k/m and g + F_d/m of (9), as :meth:`MaglevSimulator.advance` computes them (also for
        plantio.c's sample loop, which calls ms_advance itself)."""
        return self.coil_gain * self.p.k_Nm2_A2 / self.mass_kg, G_M_S2 + self.force_disturbance_N / self.mass_kg

    def command(self, current_A: float, latency_s: float = 0.0) -> None:
        """Once per command: queue it in C (see :meth:`MaglevSimulator.command`)."""
        self._cmd(self._ps, current_A, latency_s)

    def _drain_events(self) -> None:
        """Rare (a contact began or ended): the C events into :attr:`events`."""
        s = self._s
        for i in range(s.n_events):
            self.events.append(Event(s.ev_substep[i] * H_S, EVENT_KIND[s.ev_kind[i]], s.ev_gap[i]))
        s.n_events = 0


_LIB = None


def load() -> ctypes.CDLL:
    """Build (once per source and interpreter) and load simstep.c, then check it against
    :class:`MaglevSimulator`. Raises :class:`NativeUnavailable` with the reason."""
    global _LIB
    if _LIB is None:
        lib = build_and_load(SOURCE, ctypes.PyDLL)  # ~1 us calls: keep the GIL, no hand-off point mid-sample
        vp = ctypes.POINTER(_State)
        declare(lib, {"ms_advance": ([vp, _i64, _d, _d], None), "ms_command": ([vp, _d, _d], None),
                      "ms_size": ([], _i64)})
        if lib.ms_size() != ctypes.sizeof(_State):
            raise NativeUnavailable(f"simstep.c ms_t is {lib.ms_size()} bytes, the ctypes mirror {ctypes.sizeof(_State)}")
        mismatch = compare(MaglevSimulator(SimConfig(seed=5)), NativeMaglev(SimConfig(seed=5), lib=lib))
        if mismatch:
            raise NativeUnavailable(f"simstep.c differs from MaglevSimulator: {mismatch}")
        _LIB = lib
    return _LIB


def compare(a: MaglevSimulator, b: MaglevSimulator, n: int = 3000) -> str | None:
    """Drive two simulators with the same commands (saturating, NaN, touching and dropping the
    ball, the delay changing under queued commands, a mass step): None if every sample's state
    and every event are identical, else the first difference."""
    for k in range(n):
        for sim in (a, b):
            if k == 1200:
                sim.delay_s = 0.0015
            elif k == 1900:
                sim.delay_s, sim.mass_kg = 0.0003, sim.mass_kg * 1.3
            u = 2.5 if k % 700 < 40 else (0.0 if k % 900 < 60 else (float("nan") if k % 333 == 0 else 0.9))
            sim.command(u, 0.0002 + 1e-4 * (k % 7))
            sim.advance()
        sa = (a.measure(), a.gap_m, a.vel_m_s, a.current_A, a.substep, a.contact, a.saturated_commands)
        sb = (b.measure(), b.gap_m, b.vel_m_s, b.current_A, b.substep, b.contact, b.saturated_commands)
        if sa != sb:
            return f"sample {k}: python {sa} != native {sb}"
    if a.events != b.events:
        return f"events: python {a.events[:4]}... != native {b.events[:4]}..."
    return None
