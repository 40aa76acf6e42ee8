"""Shared pieces of the two nodes: QoS, validated parameters, executor choice, timing helpers.

Imports rclpy (only the nodes and the ROS CLI import this module).

QoS used by the project (also in each node's docstring):

* ``SENSOR_QOS`` -- the 1 kHz streams (``gap``, ``coil_current``, ``true_state``, ``residual``,
  ``residual_f``, ``switch_state``): best effort, keep last, depth 1, volatile. A late sample
  must never be retransmitted (it would arrive behind the next one and delay it).
* ``LOOP_READER_QOS`` -- the two readers that close the loop (controller's ``gap``, plant's
  ``coil_current``): best effort, keep last 10: a burst after a scheduling hiccup is processed
  in order instead of overwritten (measured: with depth 1, 0.3-3 % of the samples were lost
  that way on the shared 2-core machine; with 10, < 0.1 %).
* ``LATCHED_QOS`` -- rare state changes (``events``, ``active_controller``): reliable, keep
  last 50, transient local, so a late subscriber (a monitor started afterwards) still gets them.
* ``/diagnostics``: the ROS default (reliable, volatile, depth 10), like diagnostic_updater.
"""
from __future__ import annotations

import argparse
import array
import ctypes
import ctypes.util
import gc
import math
import os
import signal
import threading
import time
from dataclasses import dataclass, field

import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult

SENSOR_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                        depth=1, durability=DurabilityPolicy.VOLATILE)
LATCHED_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                         depth=50, durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: the two control-loop *readers* (the controller's ``gap``, the plant's ``coil_current``): best
#: effort like every 1 kHz stream (nothing is ever retransmitted), but they keep up to 10 samples,
#: so that a burst after a scheduling hiccup of the reading process is processed in order instead
#: of being overwritten: the controller's observer assumes one step per sample, and the plant
#: applies every command in order. Writers keep depth 1.
LOOP_READER_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                         depth=10, durability=DurabilityPolicy.VOLATILE)
DIAG_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=10)

EXECUTORS = ("events", "single")
TS_NS = 1_000_000


# --------------------------------------------------------------------------------------------
# absolute-deadline sleep
# --------------------------------------------------------------------------------------------
class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
try:
    _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    _clock_nanosleep = _libc.clock_nanosleep
    _clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec),
                                 ctypes.c_void_p]
    _clock_nanosleep.restype = ctypes.c_int
except (OSError, AttributeError):  # pragma: no cover - non-glibc systems
    _clock_nanosleep = None


def sleep_until_ns(deadline_ns: int, _ts=_Timespec()) -> None:
    """Sleep until ``time.monotonic_ns() >= deadline_ns``: clock_nanosleep(CLOCK_MONOTONIC,
    TIMER_ABSTIME) through ctypes (the GIL is released), else time.sleep to the deadline.
    Only ever called from the one loop thread (the Timespec is shared)."""
    if _clock_nanosleep is not None:
        _ts.tv_sec, _ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        while _clock_nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ctypes.byref(_ts), None) == 4:
            pass  # EINTR: sleep again to the same absolute deadline
        return
    while True:  # pragma: no cover
        rem = deadline_ns - time.monotonic_ns()
        if rem <= 0:
            return
        time.sleep(rem * 1e-9)


def tune_thread_for_latency(rt_priority: int = 0, logger=None) -> None:
    """For the calling thread: timer slack 1 ns (prctl PR_SET_TIMERSLACK; the default 50 us
    makes every deadline wake late) and, if ``rt_priority`` > 0, SCHED_FIFO at that priority
    (needs CAP_SYS_NICE / rtprio limits; a refusal is logged, not fatal)."""
    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").prctl(29, 1, 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover
        pass
    if rt_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            if logger:
                logger.info(f"SCHED_FIFO priority {rt_priority}")
        except (OSError, AttributeError) as e:
            if logger:
                logger.warning(f"SCHED_FIFO {rt_priority} refused ({e}); running SCHED_OTHER")


def stamp_ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def percentiles_us(values, qs=(50, 99)) -> dict:
    """{'p50': .., 'p99': .., 'max': ..} in microseconds from an iterable of nanoseconds."""
    import numpy as np

    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {f"p{q}": float("nan") for q in qs} | {"max": float("nan")}
    out = {f"p{q}": float(np.percentile(a, q)) * 1e-3 for q in qs}
    out["max"] = float(a.max()) * 1e-3
    return out


# --------------------------------------------------------------------------------------------
# validated parameters
# --------------------------------------------------------------------------------------------
@dataclass
class ParamSpec:
    """One declared parameter. ``kind``: 'float', 'int', 'str' or 'bool'. ``lo``/``hi`` give the
    FloatingPointRange/IntegerRange (closed); ``lo_open`` makes the lower bound exclusive
    (checked by the validator, not expressible in a ROS range). ``choices`` for strings."""

    name: str
    default: object
    description: str
    kind: str = "float"
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple = ()
    unit: str = ""
    read_only: bool = False
    extra: list = field(default_factory=list)

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(name=self.name, description=self.description, read_only=self.read_only)
        d.type = {"float": Parameter.Type.DOUBLE, "int": Parameter.Type.INTEGER,
                  "str": Parameter.Type.STRING, "bool": Parameter.Type.BOOL}[self.kind].value
        if self.kind == "float" and self.lo is not None:
            d.floating_point_range = [FloatingPointRange(from_value=float(self.lo),
                                                         to_value=float(self.hi), step=0.0)]
        if self.kind == "int" and self.lo is not None:
            d.integer_range = [IntegerRange(from_value=int(self.lo), to_value=int(self.hi), step=1)]
        if self.choices:
            d.additional_constraints = "one of: " + ", ".join(self.choices)
        elif self.lo is not None:
            d.additional_constraints = self.allowed()
        return d

    def allowed(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.lo is None:
            return f"a {self.kind}"
        lb = "(" if self.lo_open else "["
        u = f" {self.unit}" if self.unit else ""
        what = "a finite float" if self.kind == "float" else f"an {self.kind}"
        return f"{what} in {lb}{self.lo:g}, {self.hi:g}]{u}"

    def check(self, value) -> str | None:
        """None if ``value`` (a Python value) is acceptable, else the reason for refusal."""
        if isinstance(value, array.array):  # rclpy's double/integer arrays: show them as lists
            value = value.tolist()
        bad = f"{self.name} = {value!r} refused: must be {self.allowed()}"
        if self.kind == "float":
            if isinstance(value, bool) or not isinstance(value, float):
                return bad + f" (got type {type(value).__name__})"
            if not math.isfinite(value):
                return bad
            if self.lo is not None:
                if value > self.hi or value < self.lo or (self.lo_open and value == self.lo):
                    return bad
            return None
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                return bad + f" (got type {type(value).__name__})"
            if self.lo is not None and not (self.lo <= value <= self.hi):
                return bad
            return None
        if self.kind == "str":
            if not isinstance(value, str):
                return bad + f" (got type {type(value).__name__})"
            if self.choices and value not in self.choices:
                return bad
            return None
        if self.kind == "bool":
            if not isinstance(value, bool):
                return bad + f" (got type {type(value).__name__})"
        return None


class ValidatedNode(Node):
    """A Node whose parameters come from :class:`ParamSpec` lists.

    Validation is one function (:meth:`_refusal`) used twice: in the on-set-parameters callback
    (the authoritative check), and first thing in ``set_parameters_atomically`` -- the method
    the standard SetParameters service calls -- so that wrong types, NaN and out-of-range values
    are refused with *our* reason (naming the value and the allowed range) instead of rclpy's
    descriptor messages. A refused request changes nothing.
    """

    def _declare_specs(self, specs: list[ParamSpec]) -> None:
        self._specs = {s.name: s for s in specs}
        for s in specs:
            self.declare_parameter(s.name, s.default, s.descriptor())
            v = self.get_parameter(s.name).value
            reason = s.check(v)
            if reason:  # a parameter file gave a bad value
                raise ValueError(f"{self.get_name()}: {reason}")
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _refusal(self, params) -> str | None:
        for p in params:
            s = self._specs.get(p.name)
            if s is None:
                continue  # rclpy's own parameters (use_sim_time ...)
            if s.read_only:
                return f"{p.name} is read-only (set it at start-up, e.g. in the params file)"
            if p.type_ == Parameter.Type.NOT_SET:
                return f"{p.name} cannot be unset: must be {s.allowed()}"
            reason = s.check(p.value)
            if reason:
                return reason
            reason = self._extra_check(p.name, p.value)
            if reason:
                return reason
        return None

    def _extra_check(self, name: str, value) -> str | None:
        return None

    def set_parameters_atomically(self, parameter_list):  # noqa: D102 (see class doc)
        reason = self._refusal(parameter_list)
        if reason:
            self.get_logger().warning(reason)
            return SetParametersResult(successful=False, reason=reason)
        return super().set_parameters_atomically(parameter_list)

    def _on_set_parameters(self, params) -> SetParametersResult:
        reason = self._refusal(params)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)


# --------------------------------------------------------------------------------------------
# process entry
# --------------------------------------------------------------------------------------------
def parse_node_args(argv, prog: str, description: str):
    """Split ROS arguments (handed to rclpy.init) from ours (``--executor``)."""
    from rclpy.utilities import remove_ros_args

    import sys

    argv = list(sys.argv if argv is None else argv)
    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("--executor", choices=EXECUTORS, default=os.environ.get("GIMC_EXECUTOR", "events"),
                    help="rclpy executor: 'events' (rclpy.experimental.EventsExecutor, driven by "
                         "spin_once: lowest latency) or 'single' (SingleThreadedExecutor). "
                         "Default: $GIMC_EXECUTOR or events")
    ap.add_argument("--stats-out", default=None, metavar="PATH",
                    help="write the probes of the whole run (every tick / step, for gimc bench) "
                         "as JSON to PATH at exit")
    if prog == "plant_sim_node":
        ap.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds of samples (default: run until interrupted)")
    ours = ap.parse_args(remove_ros_args(argv)[1:])
    return argv, ours


class RunProbe:
    """Preallocated per-sample records for ``--stats-out`` (NaN = no record); ``put`` is a
    bounds-checked scalar store, so probing allocates nothing on the hot path."""

    def __init__(self, capacity: int):
        import numpy as np

        self.a = np.full(int(capacity), np.nan)
        self.n = 0

    def put(self, i: int, value: float) -> None:
        if 0 <= i < len(self.a):
            self.a[i] = value
            if i >= self.n:
                self.n = i + 1

    def tolist(self) -> list:
        return self.a[: self.n].tolist()


def write_stats(path: str, data: dict) -> None:
    import json

    with open(path, "w") as fh:
        json.dump(data, fh)


def make_executor(kind: str):
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor()


def guard_signals(grace_s: float = 5.0) -> threading.Event:
    """Call before rclpy.init. SIGINT/SIGTERM (also when inherited as ignored, as for ``cmd &``
    in a script) set the returned event; the main loop polls it every 50 ms. The C-level
    handler also writes to a wake-up pipe read by a watchdog thread, which sees the signal even
    if the main thread were stuck in the executor's C++ code: 1 s later it shuts rclpy down
    (that wakes any executor), after ``grace_s`` it exits hard (exit code 1)."""
    stop = threading.Event()
    r, w = os.pipe()
    os.set_blocking(w, False)

    def _handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)

    def watchdog():
        os.read(r, 1)
        stop.set()
        time.sleep(1.0)
        try:
            rclpy.try_shutdown()
        except Exception:  # noqa: BLE001
            pass
        time.sleep(max(0.0, grace_s - 1.0))
        os._exit(1)

    threading.Thread(target=watchdog, name="signal-watchdog", daemon=True).start()
    return stop


def init_rclpy(argv) -> threading.Event:
    """guard_signals + rclpy.init without rclpy's own signal handlers."""
    from rclpy.signals import SignalHandlerOptions

    stop = guard_signals()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    return stop


def spin_until_shutdown(node: Node, executor, stop: threading.Event, on_stop=None) -> None:
    """Spin with ``spin_once`` (EventsExecutor.spin() in rclpy 7.1.6 never fires timers, measured)
    until ``stop`` (see :func:`guard_signals`) or rclpy shutdown; then tear down cleanly."""
    from rclpy.executors import ExternalShutdownException

    executor.add_node(node)
    # Start-up garbage goes to the permanent generation and the cyclic collector is off while the
    # loop runs: a collection would stall the 1 kHz path for milliseconds. The hot paths create
    # no reference cycles (rclpy's messages are freed by reference counting), so memory stays
    # flat: peak RSS is reported by gimc bench.
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if on_stop is not None:
            on_stop()
        try:
            executor.remove_node(node)
        except Exception:  # noqa: BLE001 - teardown best effort
            pass
        try:
            node.destroy_node()
        except Exception:  # noqa: BLE001
            pass
        try:
            executor.shutdown(timeout_sec=2.0)
        except Exception:  # noqa: BLE001
            pass
        rclpy.try_shutdown()


def serve(node: Node, ours, stop: threading.Event, rt_priority: int, probes=None, on_stop=None) -> int:
    """The tail of both nodes' ``main``: tune the executor thread, spin until shutdown, then
    write ``probes()`` to ``--stats-out`` if asked (taken after ``on_stop``, before teardown)."""
    tune_thread_for_latency(rt_priority, node.get_logger())
    ex = make_executor(ours.executor)
    node.get_logger().info(f"executor: {ours.executor}")
    out = {}

    def _stop():
        if on_stop is not None:
            on_stop()
        if ours.stats_out and probes is not None:
            out.update(probes())

    spin_until_shutdown(node, ex, stop, on_stop=_stop)
    if ours.stats_out:
        write_stats(ours.stats_out, out)
    return 0
