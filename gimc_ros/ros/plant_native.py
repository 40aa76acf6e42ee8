"""The plant's native I/O: ``gimc_ros/ros/plantio.c`` built, loaded and called once per sample.

:class:`PlantIO` wraps rclpy's own gap publisher and command subscription (their rcl pointers);
:meth:`PlantIO.cycle` sleeps to the tick, publishes the gap on t_k and waits for the command in
one foreign call (GIL released); each command taken is queued in the C simulator and counted in
the :class:`Book` there (:meth:`PlantIO.attach_book`), and listed in :attr:`PlantIO.out` for the
probes. :meth:`PlantIO.state` publishes ``true_state`` from C. The simulator's step
(:mod:`gimc_ros.ros.sim_native`) and everything else of the plant are driven from
``plant_sim_node``.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

from .diagnostics import Ring
from .native import NativeUnavailable, build_and_load, declare

SOURCE = Path(__file__).with_name("plantio.c")
MAX_CMDS = 32  #: plantio.c MAX_CMDS
RING = 4096  #: plantio.c RING: samples of history kept for answered flags and latency statistics
STALLED = 1  #: pio_cycle: woke later than stall_ns after the deadline, nothing published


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


class BookRing(Ring):
    """:class:`~gimc_ros.ros.diagnostics.Ring` over :attr:`Book.lat` (its count ``lat_n``).
    The executor's copy may see one slot that C writes meanwhile (statistics only)."""

    def __init__(self, book: Book):
        self.size, self._a, self._book, self._seen = RING, book.lat, book, 0

    @property
    def n(self) -> int:
        return self._book.lat_n

    def put(self, value: int) -> None:
        """Once per command (Python path)."""
        b = self._book
        self._a[b.lat_n % RING] = value
        b.lat_n += 1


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
               "book_apply": ([ctypes.POINTER(Book), ctypes.c_int32, ctypes.c_uint32, ctypes.c_double, i64], i64)}
        declare(lib, sig)
        for name, mirror in (("pio_out_size", Out), ("pio_book_size", Book)):
            if getattr(lib, name)() != ctypes.sizeof(mirror):
                raise NativeUnavailable(f"plantio.c {name}() {getattr(lib, name)()} != the ctypes mirror's "
                                        f"{ctypes.sizeof(mirror)} (RING or MAX_CMDS differ?)")
        offsets = [lib.pio_book_offset(i) for i in range(len(Book._fields_) + 1)]
        mirror = [getattr(Book, name).offset for name, _ in Book._fields_] + [-1]
        if offsets != mirror:
            raise NativeUnavailable(f"plantio.c pio_book_t's field offsets {offsets} != the ctypes Book's {mirror}")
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

    def cycle(self, wake_ns: int, deadline_ns: int, stall_ns: int, sec: int, nsec: int, gap_m: float,
              until_ns: int) -> int:
        """Once per sample: sleep, publish on the deadline, wait for its command (see plantio.c).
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
