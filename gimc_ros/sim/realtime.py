"""Real-time helpers with no ROS import: absolute-deadline sleep, thread tuning, percentiles.

Used by the tick scheduler (:mod:`gimc_ros.sim.ticks`), the nodes and the benchmark.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import threading
import time

import numpy as np

NS_PER_S = 1_000_000_000
PR_SET_TIMERSLACK = 29  #: prctl option (linux/prctl.h)
PR_SET_NAME = 15  #: prctl option: the calling thread's name as ps -L / top -H show it (15 bytes)
CLOCK_MONOTONIC = 1  #: clockid (linux/time.h), the clock of time.monotonic_ns
TIMER_ABSTIME = 1  #: clock_nanosleep flag: the deadline is absolute


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


try:
    _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    _clock_nanosleep = _libc.clock_nanosleep
    _clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
    _clock_nanosleep.restype = ctypes.c_int
except (OSError, AttributeError):  # pragma: no cover - non-glibc systems
    _libc = None
    _clock_nanosleep = None


class DeadlineSleeper:
    """Sleeps to absolute ``time.monotonic_ns()`` deadlines; one per thread (it owns its timespec).

    clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) through ctypes, so the GIL is released and
    the schedule cannot drift; time.sleep where glibc is missing.
    """

    def __init__(self):
        self._ts = _Timespec()
        self._ref = ctypes.byref(self._ts)

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Once per sample: no allocation beyond ints, no logging; returns at or after the deadline."""
        if _clock_nanosleep is not None:
            self._ts.tv_sec, self._ts.tv_nsec = divmod(deadline_ns, NS_PER_S)
            while _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ref, None) == errno.EINTR:
                pass  # a signal: sleep again to the same absolute deadline
            return
        while True:  # pragma: no cover
            rem = deadline_ns - time.monotonic_ns()
            if rem <= 0:
                return
            time.sleep(rem * 1e-9)


def tune_thread_for_latency(rt_priority: int = 0, log=None) -> None:
    """For the calling thread: timer slack 1 ns (the default 50 us makes every deadline wake late)
    and, if ``rt_priority`` > 0, SCHED_FIFO at that priority. A refusal (no CAP_SYS_NICE / rtprio
    limit) is reported through ``log(level, text)`` and is not fatal. The OS thread takes the
    Python thread's name (``plant_loop``, ``controller_loop``), so ``top -H`` tells them apart."""
    if _libc is not None:
        _libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
        _libc.prctl(PR_SET_NAME, threading.current_thread().name.encode()[:15], 0, 0, 0)
    if rt_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            if log:
                log("info", f"SCHED_FIFO priority {rt_priority}")
        except (OSError, AttributeError) as e:
            if log:
                log("warning", f"SCHED_FIFO {rt_priority} refused ({e}); running SCHED_OTHER")


def percentiles_us(values_ns, qs=(50, 99)) -> dict:
    """Percentiles of nanosecond values in microseconds.

    Parameters
    ----------
    values_ns : iterable of numbers (ns); NaN entries are ignored
    qs : percentiles to report

    Returns
    -------
    dict ``{'p50': .., 'p99': .., 'max': ..}`` (keys ``p99.9`` -> ``p999``), NaN when empty.
    """
    a = np.asarray(list(values_ns) if not hasattr(values_ns, "__len__") else values_ns, dtype=float)
    a = a[np.isfinite(a)]
    keys = [f"p{q:g}".replace(".", "") for q in qs]
    if a.size == 0:
        return {k: float("nan") for k in keys} | {"max": float("nan")}
    out = {k: float(np.percentile(a, q)) * 1e-3 for k, q in zip(keys, qs)}
    out["max"] = float(a.max()) * 1e-3
    return out
