"""The plant's native I/O: ``gimc_ros/ros/plantio.c`` built, loaded and driven.

:class:`PlantIO` wraps rclpy's own gap publisher and command subscription (their rcl pointers);
:meth:`PlantIO.cycle` sleeps to the tick, publishes the gap on t_k and waits for the command in
one foreign call (GIL released); each command taken is queued in the C simulator and counted in
the :class:`Book` there (:meth:`PlantIO.attach_book`), and listed in :attr:`PlantIO.out` for the
probes. :meth:`PlantIO.state` publishes ``true_state`` from C. :meth:`PlantIO.run` runs whole
samples (the cycle, the records, the simulator's step of :mod:`gimc_ros.ros.sim_native` and the
sensor) until one needs Python, with its state in a :class:`Run`; everything else of the plant
is driven from ``plant_sim_node``.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

from ..sim.ticks import LEAD_DOWN_NS, LEAD_UP_NS
from .diagnostics import Ring
from .native import NativeUnavailable, build_and_load, declare

SOURCE = Path(__file__).with_name("plantio.c")
MAX_CMDS = 32  #: plantio.c MAX_CMDS
RING = 4096  #: plantio.c RING: samples of history kept for answered flags and latency statistics
STALLED = 1  #: pio_cycle: woke later than stall_ns after the deadline, nothing published
STOPPED = -3  #: pio_cycle / pio_run: the rcl context is gone (rclpy shut down)
RUN_DONE, RUN_STALLED, RUN_EVENTS = 0, 1, 2  #: pio_run: why it handed back (see plantio.c)


class Out(ctypes.Structure):
    """plantio.c pio_out_t: what the last call took and measured."""

    _fields_ = [("woke_ns", ctypes.c_int64), ("pub0_ns", ctypes.c_int64), ("pub1_ns", ctypes.c_int64),
                ("n", ctypes.c_int64), ("got", ctypes.c_int64),
                ("sec", ctypes.c_int64 * MAX_CMDS), ("nsec", ctypes.c_int64 * MAX_CMDS),
                ("arrival_ns", ctypes.c_int64 * MAX_CMDS), ("current", ctypes.c_double * MAX_CMDS),
                ("first_j", ctypes.c_int64 * MAX_CMDS), ("applied_ns", ctypes.c_int64 * MAX_CMDS)]


class Book(ctypes.Structure):
    """plantio.c pio_book_t: the plant's sample and command counts, written by C on the native
    path (pio_cycle, book_apply) and by :mod:`plant_sim_node.hotpath` on the Python path
    (``_publish_python``, ``_apply``); ``t0_ns``/``t0_wall_ns`` mirror the schedule's (set at
    sample 0 and on a stall). The executor reads it without the GIL's help on the native path:
    ``answered`` before ``published`` (C counts a sample before its answer)."""

    _fields_ = [(n, ctypes.c_int64) for n in ("started", "k", "t0_ns", "t0_wall_ns", "period_ns", "late_ns", "substeps")] \
        + [("sim_per_wall", ctypes.c_double)] \
        + [(n, ctypes.c_int64) for n in ("published", "commands", "answered", "unmatched", "warm_answers", "late_commands",
                                         "late_max", "runts", "lat_n")] \
        + [("lat", ctypes.c_int64 * RING), ("flags", ctypes.c_uint8 * RING),
           ("sim", ctypes.c_void_p), ("command", ctypes.c_void_p), ("substep", ctypes.c_void_p)]


_I = ctypes.c_int64
_RUN_SCHEDULE = ("t0_ns", "k", "lead_ns", "spin_ns", "over_ns", "skipped_ns")  #: copied to and from the TickSchedule


class Run(ctypes.Structure):
    """plantio.c pio_run_t: the real-time sample loop's state (:meth:`PlantIO.run`). The
    schedule fields mirror the plant's :class:`~gimc_ros.sim.ticks.TickSchedule` around each
    call (:meth:`enter`, :meth:`leave`); the lateness record (``late*``, ``max_late*``) is
    written by both paths and read by /diagnostics."""

    _fields_ = [(n, _I) for n in _RUN_SCHEDULE + ("period_ns", "lead_min", "lead_max", "lead_up", "lead_down",
                                                  "spin_budget_ns", "stall_ns", "cutoff_ns", "adapt")] \
        + [("sim", ctypes.c_void_p), ("advance", ctypes.c_void_p)] \
        + [(n, ctypes.c_double) for n in ("k_m", "g0", "sensor_gain", "sensor_bias_m", "noise_std_m", "gap_min_m",
                                          "gap_max_m")] \
        + [("noise", ctypes.c_void_p)] \
        + [(n, _I) for n in ("noise_n", "noise_i", "stop_k", "state_every", "late_every", "late_post_k", "stop",
                             "poke")] \
        + [("gap", ctypes.c_double)] + [(n, _I) for n in ("late_n", "late_ticks", "max_late_ns", "max_late_k")] \
        + [("late", _I * RING), ("probe", ctypes.c_void_p * 6), ("probe_cap", _I),
           ("tr_keys", ctypes.c_void_p), ("tr_stamps", ctypes.c_void_p), ("tr_values", ctypes.c_void_p),
           ("tr_cap", _I), ("tr_n", _I)]

    @classmethod
    def for_schedule(cls, ticks, state_every: int, late_every: int) -> Run:
        """At construction: the schedule's constants (gimc_ros.sim.ticks) and the hand-back rules."""
        return cls(period_ns=ticks.period_ns, lead_min=ticks.lead_min_ns, lead_max=ticks.lead_max_ns,
                   lead_up=LEAD_UP_NS, lead_down=LEAD_DOWN_NS, spin_budget_ns=ticks.spin_budget_ns,
                   stall_ns=ticks.stall_ns, cutoff_ns=ticks.cutoff_ns, adapt=int(ticks.adapt),
                   state_every=state_every, late_every=late_every, max_late_k=-1, stop_k=1 << 62)

    def bind_outputs(self, probes: dict, names: tuple, trace) -> None:
        """At construction: where C writes the ``--stats-out`` probes (numpy arrays, in the
        order of plantio.c's P_* names) and the ``--trace-out`` rows (a SampleTrace)."""
        if probes:
            for i, name in enumerate(names):
                self.probe[i] = probes[name].a.ctypes.data
            self.probe_cap = min(len(probes[n].a) for n in names)
        if trace is not None:
            self.tr_keys, self.tr_stamps = trace.keys.ctypes.data, trace.stamps.ctypes.data
            self.tr_values, self.tr_cap = trace.values.ctypes.data, len(trace.stamps)
        self._outputs = (probes, trace)  # kept alive while C holds their addresses

    def enter(self, ticks, sim, stop_k: int, late_post_k: int, trace) -> None:
        """Before each :meth:`PlantIO.run`: the schedule and the simulator's sensor, forces and
        noise block in (they change only in samples Python runs)."""
        for n in _RUN_SCHEDULE:
            setattr(self, n, getattr(ticks, n))
        self.k_m, self.g0 = sim.forces()
        self.sensor_gain, self.sensor_bias_m, self.noise_std_m = sim.sensor_gain, sim.sensor_bias_m, sim.noise_std_m
        self.gap_min_m, self.gap_max_m = sim.p.gap_min_m, sim.p.gap_max_m
        self.noise, self.noise_n, self.noise_i = sim._noise.ctypes.data, len(sim._noise), sim._noise_i
        self.stop_k, self.late_post_k = stop_k, late_post_k
        if trace is not None:
            self.tr_n = trace.n

    def leave(self, ticks, sim, trace) -> None:
        """After each :meth:`PlantIO.run`: the schedule, the noise index and the trace rows back."""
        ticks.k, ticks.lead_ns, ticks.spin_ns, ticks.over_ns = self.k, self.lead_ns, self.spin_ns, self.over_ns
        sim._noise_i = self.noise_i
        if trace is not None:
            trace.n = self.tr_n


class StructRing(Ring):
    """:class:`~gimc_ros.ros.diagnostics.Ring` over an array of a ctypes struct shared with C and
    its count field: :attr:`Book.lat` / ``lat_n`` (command transport), :attr:`Run.late` /
    ``late_n`` (wake-up lateness). The executor's copy may see one slot that C writes meanwhile
    (statistics only)."""

    def __init__(self, owner, array: str, count: str):
        self.size, self._a, self._owner, self._count, self._seen = RING, getattr(owner, array), owner, count, 0

    @property
    def n(self) -> int:
        return getattr(self._owner, self._count)

    def put(self, value: int) -> None:
        """Once per command or sample (Python path; C writes it on the native one)."""
        n = getattr(self._owner, self._count)
        self._a[n % RING] = value
        setattr(self._owner, self._count, n + 1)


_LIB = None


def load() -> ctypes.CDLL:
    """Build (once per source and interpreter) and load plantio.c; NativeUnavailable otherwise."""
    global _LIB
    if _LIB is None:
        lib = build_and_load(SOURCE)
        vp, i64 = ctypes.c_void_p, ctypes.c_int64
        sig = {"pio_new": ([], vp), "pio_free": ([vp], None),
               "pio_attach": ([vp, vp, vp, vp, ctypes.c_char_p, ctypes.c_int, ctypes.c_int, ctypes.POINTER(Out)],
                              ctypes.c_int),
               "pio_attach_state": ([vp, vp, ctypes.c_char_p, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int],
                                    ctypes.c_int),
               "pio_cycle": ([vp, i64, i64, i64, ctypes.c_int32, ctypes.c_uint32, ctypes.c_float, i64], ctypes.c_int),
               "pio_state": ([vp, ctypes.c_int32, ctypes.c_uint32, ctypes.c_double, ctypes.c_double, ctypes.c_double],
                             ctypes.c_int),
               "pio_out_size": ([], i64), "pio_book_size": ([], i64), "pio_book_offset": ([ctypes.c_int], i64),
               "pio_effort0": ([ctypes.c_char_p, i64], ctypes.c_double),
               "pio_attach_book": ([vp, ctypes.POINTER(Book)], None),
               "book_apply": ([ctypes.POINTER(Book), ctypes.c_int32, ctypes.c_uint32, ctypes.c_double, i64], i64),
               "pio_run": ([vp, ctypes.POINTER(Run), ctypes.c_double], ctypes.c_int),
               "pio_tick_woke": ([ctypes.POINTER(Run), i64], ctypes.c_int),
               "pio_measure": ([ctypes.POINTER(Run)], ctypes.c_double),
               "pio_next": ([ctypes.POINTER(Run), ctypes.POINTER(Book)], ctypes.c_int),
               "pio_run_size": ([], i64), "pio_run_offset": ([ctypes.c_int], i64)}
        declare(lib, sig)
        for name, mirror in (("pio_out_size", Out), ("pio_book_size", Book), ("pio_run_size", Run)):
            if getattr(lib, name)() != ctypes.sizeof(mirror):
                raise NativeUnavailable(f"plantio.c {name}() {getattr(lib, name)()} != the ctypes mirror's "
                                        f"{ctypes.sizeof(mirror)} (RING or MAX_CMDS differ?)")
        for struct, offset in ((Book, lib.pio_book_offset), (Run, lib.pio_run_offset)):
            offsets = [offset(i) for i in range(len(struct._fields_) + 1)]
            mirror = [getattr(struct, name).offset for name, _ in struct._fields_] + [-1]
            if offsets != mirror:
                raise NativeUnavailable(f"plantio.c's field offsets {offsets} != the ctypes {struct.__name__}'s {mirror}")
        _LIB = lib
    return _LIB


class PlantIO:
    """The gap publisher, command subscription and true_state publisher of the plant's loop
    thread, driven from C (``state_pub``/``state_packer`` None: no true_state)."""

    def __init__(self, ctx, sub, pub, range_packer, state_pub=None, state_packer=None):
        self.lib = load()
        self.h = self.lib.pio_new()
        if not self.h:
            raise NativeUnavailable("pio_new: out of memory")
        self.out = Out()
        tmpl = bytes(range_packer.buf)
        r = self.lib.pio_attach(self.h, ctx.pointer, sub.pointer, pub.pointer, tmpl, len(tmpl), range_packer.off_range,
                                ctypes.byref(self.out))
        if r != 0:
            self.close()
            raise NativeUnavailable(f"pio_attach failed ({r})")
        if state_pub is not None:
            tmpl = bytes(state_packer.buf)
            r = self.lib.pio_attach_state(self.h, state_pub.pointer, tmpl, len(tmpl), *state_packer.offsets)
            if r != 0:
                self.close()
                raise NativeUnavailable(f"pio_attach_state failed ({r})")
        self._cycle = self.lib.pio_cycle
        self._state = self.lib.pio_state
        #: views of out's arrays for the probes, bound once (a field access builds a new ctypes object)
        self.firsts = (self.out.first_j, self.out.arrival_ns, self.out.applied_ns)

    def attach_book(self, book: Book, sim) -> None:
        """From now on each command taken is queued in ``sim`` (a
        :class:`~gimc_ros.ros.sim_native.NativeMaglev`) and counted in ``book``, in C."""
        bind_book(book, sim)
        self._book, self._sim = book, sim  # kept alive as long as C holds their addresses
        self.lib.pio_attach_book(self.h, ctypes.byref(book))

    def attach_run(self, run: Run, sim) -> None:
        """The sample loop steps ``sim`` (a NativeMaglev): its state and ms_advance into ``run``."""
        run.sim = ctypes.addressof(sim._s)
        run.advance = ctypes.cast(sim._lib.ms_advance, ctypes.c_void_p).value
        self._run_state, self._pio_run = run, self.lib.pio_run

    def run(self, gap_m: float) -> int:
        """Sample ``run.k`` (its gap measured) and the samples after it that need no Python,
        in one C call without the GIL (plantio.c pio_run): RUN_DONE, RUN_STALLED, RUN_EVENTS or
        a negative error (rclpy shut down)."""
        return self._pio_run(self.h, ctypes.byref(self._run_state), gap_m)

    def cycle(self, wake_ns: int, deadline_ns: int, stall_ns: int, sec: int, nsec: int, gap_m: float,
              until_ns: int) -> int:
        """Once per sample after a stall (:meth:`run` otherwise): sleep, publish on the deadline,
        wait for its command (see plantio.c).
        0, :data:`STALLED` (nothing published), or a negative error (rclpy shut down)."""
        return self._cycle(self.h, wake_ns, deadline_ns, stall_ns, sec, nsec, gap_m, until_ns)

    def state(self, sec: int, nsec: int, x_m: float, v_m_s: float, i_A: float) -> int:
        """Once per sample when due, after the commands are queued: true_state (stamp sec/nsec,
        the true gap, velocity and current at t_k) published from C; 0, or negative on error."""
        return self._state(self.h, sec, nsec, x_m, v_m_s, i_A)

    def close(self) -> None:
        """Frees the C side; never while a cycle runs (the loop thread has stopped)."""
        if self.h:
            self.lib.pio_free(self.h)
            self.h = None


def bind_book(book: Book, sim) -> None:
    """Point ``book`` at the C state and command function of ``sim`` (a NativeMaglev)."""
    from .sim_native import _State

    book.sim = ctypes.addressof(sim._s)
    book.command = ctypes.cast(sim._lib.ms_command, ctypes.c_void_p).value
    book.substep = ctypes.addressof(sim._s) + _State.substep.offset


def apply_in_c(book: Book, sec: int, nsec: int, current: float, now_ns: int) -> int:
    """plantio.c book_apply on one command (tests/test_plant_book.py against the Python rules):
    the sample it first answers, or -1."""
    if not book.command:
        raise ValueError("apply_in_c: the book is bound to no simulator (bind_book)")
    return load().book_apply(ctypes.byref(book), sec, nsec, current, now_ns)
