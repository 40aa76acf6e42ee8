"""The recorder's native receive loop: ``gimc_ros/ros/recio.c`` built, loaded and run in a thread.

:class:`RecIO` takes every message of its subscriptions (``HotReader``\\ s: outside the executor)
in C without the GIL, as it arrives, into a buffer; :meth:`RecIO.drain` hands the buffer's
records to a writer from the consumer's thread. See recio.c for why and for the record format.
"""
from __future__ import annotations

import ctypes
import struct
import threading
from pathlib import Path

from ..sim.realtime import tune_thread_for_latency
from .native import NativeUnavailable, build_and_load, declare

SOURCE = Path(__file__).with_name("recio.c")
CAPACITY = 32 << 20  #: bytes per buffer (two are kept): ~60 s of the service's ~0.5 MB/s
_HDR = struct.Struct("<IIq")  # topic index, length, receive time (ns): recio.c HDR

_LIB = None


def load() -> ctypes.CDLL:
    """Build (once per source and interpreter) and load recio.c; NativeUnavailable otherwise."""
    global _LIB
    if _LIB is None:
        lib = build_and_load(SOURCE)
        vp, i64, p64 = ctypes.c_void_p, ctypes.c_int64, ctypes.POINTER(ctypes.c_int64)
        sig = {"rio_new": ([i64], vp), "rio_free": ([vp], None),
               "rio_attach": ([vp, vp, ctypes.POINTER(vp), ctypes.c_int], ctypes.c_int),
               "rio_run": ([vp], ctypes.c_int), "rio_stop": ([vp], None),
               "rio_swap": ([vp, ctypes.POINTER(ctypes.POINTER(ctypes.c_uint8))], i64),
               "rio_counts": ([vp, p64, p64], None)}
        declare(lib, sig)
        _LIB = lib
    return _LIB


class RecIO:
    """The take loop over ``subs`` (HotReaders; record index = position), started at once in a
    thread named ``recorder_take`` at SCHED_FIFO ``rt_priority`` (0: normal scheduling)."""

    def __init__(self, ctx, subs: list, rt_priority: int = 0, log=None, capacity: int = CAPACITY):
        self.lib = load()
        self.n = len(subs)
        self.h = self.lib.rio_new(capacity)
        if not self.h:
            raise NativeUnavailable(f"rio_new({capacity}): out of memory")
        ptrs = (ctypes.c_void_p * self.n)(*[s.handle.pointer for s in subs])
        r = self.lib.rio_attach(self.h, ctx.pointer, ptrs, self.n)
        if r != 0:
            self.close()
            raise NativeUnavailable(f"rio_attach failed ({r})")
        self.result = None
        self._thread = threading.Thread(target=self._run, args=(rt_priority, log), name="recorder_take", daemon=True)
        self._thread.start()

    def _run(self, rt_priority: int, log) -> None:
        tune_thread_for_latency(rt_priority, log)
        self.result = self.lib.rio_run(self.h)

    def drain(self, write) -> int:
        """From one consumer thread: ``write(index, t_ns, data)`` for every record taken since the
        last drain; returns how many."""
        p = ctypes.POINTER(ctypes.c_uint8)()
        n = self.lib.rio_swap(self.h, ctypes.byref(p))
        if n <= 0:
            return 0
        data = ctypes.string_at(p, n)
        off, k, hdr = 0, 0, _HDR.unpack_from
        while off < n:
            i, ln, t_ns = hdr(data, off)
            write(i, t_ns, data[off + 16:off + 16 + ln])
            off += 16 + ((ln + 7) & ~7)
            k += 1
        return k

    def counts(self) -> tuple[list[int], list[int]]:
        """Per subscription: messages taken, and dropped because the buffer was full."""
        taken, dropped = (ctypes.c_int64 * self.n)(), (ctypes.c_int64 * self.n)()
        self.lib.rio_counts(self.h, taken, dropped)
        return list(taken), list(dropped)

    def stop(self, write) -> None:
        """Stop the loop (after its last pass) and drain what it took."""
        self.lib.rio_stop(self.h)
        self._thread.join(timeout=5.0)
        self.drain(write)

    def close(self) -> None:
        """Free the C side (after :meth:`stop`, before the subscriptions and rclpy's context go)."""
        if self.h and not (hasattr(self, "_thread") and self._thread.is_alive()):
            self.lib.rio_free(self.h)
            self.h = None
