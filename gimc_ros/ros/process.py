"""Process plumbing shared by the node executables: arguments, signals, executor, spin, probes."""
from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import sys
import threading
import time

import numpy as np
import rclpy
from rclpy.node import Node

from ..sim.realtime import tune_thread_for_latency

EXECUTORS = ("events", "single")


def node_log(node: Node):
    """``log(level, text)`` onto the node's logger (for the ROS-free helpers that report)."""
    logger = node.get_logger()
    return lambda level, text: getattr(logger, level)(text)


# --------------------------------------------------------------------------------------------
def parse_node_args(argv, prog: str, description: str):
    """Split ROS arguments (handed to rclpy.init) from ours (``--executor``)."""
    from rclpy.utilities import remove_ros_args

    argv = list(sys.argv if argv is None else argv)
    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("--executor", choices=EXECUTORS, default=os.environ.get("GIMC_EXECUTOR", "single"),
                    help="executor of the node's parameters, services and timers (the 1 kHz path has "
                         "a thread of its own): 'single' (SingleThreadedExecutor) or 'events' "
                         "(rclpy.experimental.EventsExecutor, driven by spin_once). "
                         "Default: $GIMC_EXECUTOR or single")
    ap.add_argument("--stats-out", default=None, metavar="PATH",
                    help="write the probes of the whole run (every tick / step, for gimc bench) "
                         "as JSON to PATH at exit")
    ap.add_argument("--trace-out", default=None, metavar="PATH",
                    help="write the node's own per-sample trace (gimc_ros.sim.trace) as CSV to PATH at exit")
    if prog == "plant_sim_node":
        ap.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds of samples (default: run until interrupted)")
    ours = ap.parse_args(remove_ros_args(argv)[1:])
    return argv, ours


class RunProbe:
    """Preallocated per-sample records for ``--stats-out`` (NaN = no record); ``put`` is a
    bounds-checked scalar store, so probing allocates nothing on the hot path."""

    def __init__(self, capacity: int):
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
    with open(path, "w") as fh:
        json.dump(data, fh)


def has_guard_conditions(executor) -> bool:
    """Whether ``executor`` (an executor or its ``--executor`` name) serves guard conditions:
    rclpy 7.1.6's EventsExecutor refuses them ("Guard conditions not supported"), so with it the
    nodes poll their outbox and the stop event instead."""
    kind = executor if isinstance(executor, str) else type(executor).__name__
    return kind not in ("events", "EventsExecutor")


def make_executor(kind: str):
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor()


class StopEvent(threading.Event):
    """A ``threading.Event`` whose ``set`` also wakes the executor spinning the node
    (:func:`spin_until_shutdown` attaches a guard condition's trigger), so the executor never
    polls for it."""

    _wake = None

    def set(self) -> None:
        super().set()
        wake = self._wake
        if wake is not None:
            wake()


def guard_signals(grace_s: float = 5.0) -> StopEvent:
    """Call before rclpy.init. SIGINT/SIGTERM (also when inherited as ignored, as for ``cmd &``
    in a script) set the returned event (which wakes the executor). The C-level
    handler also writes to a wake-up pipe read by a watchdog thread, which sees the signal even
    if the main thread were stuck in the executor's C++ code: 1 s later it shuts rclpy down
    (that wakes any executor), after ``grace_s`` it exits hard (exit code 1)."""
    stop = StopEvent()
    r, w = os.pipe()
    os.set_blocking(w, False)

    def _handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    from .entry import EARLY

    if EARLY:  # one came after the node's imports (entry.run), before this: as if it came now
        EARLY.clear()
        stop.set()
        os.write(w, b"\0")  # the watchdog's wake-up, as the C-level handler writes it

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


def raise_dds_threads(priority: int, log) -> int:
    """SCHED_FIFO ``priority`` for this process's Fast DDS threads (names ``dds.*``: the receive
    threads that hand each sample to the loop); under a CPU load at normal priority a sample
    otherwise waits for them in the run queue. Returns how many were raised; a refusal is
    logged through ``log(level, text)`` once."""
    if priority <= 0:
        return 0
    n = 0
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/comm") as fh:
                if not fh.read().startswith("dds."):
                    continue
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
            n += 1
        except FileNotFoundError:
            continue
        except OSError as e:
            log("warning", f"DDS threads at SCHED_FIFO {priority} refused ({e}): normal scheduling")
            return n
    log("info", f"{n} DDS threads at SCHED_FIFO {priority}")
    return n


def init_rclpy(argv) -> StopEvent:
    """guard_signals + rclpy.init without rclpy's own signal handlers."""
    from rclpy.signals import SignalHandlerOptions

    stop = guard_signals()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    return stop


def start_failed(name: str, e: Exception, stop: threading.Event) -> int:
    """A node's constructor raised: exit code 2 with the reason (a bad parameter file etc.), or 0
    when a SIGINT/SIGTERM came during start-up (the watchdog shuts rclpy down under the
    constructor: that is a clean stop, not an error)."""
    if stop.is_set():
        print(f"{name}: interrupted during start-up", flush=True)
        code = 0
    else:
        print(f"{name}: {e}", flush=True)
        code = 2
    try:
        rclpy.try_shutdown()
    except Exception:  # noqa: BLE001 - teardown best effort
        pass
    return code


def spin_until_shutdown(node: Node, executor, stop: threading.Event, on_stop=None) -> None:
    """Spin with ``spin_once`` (EventsExecutor.spin() in rclpy 7.1.6 never fires timers, measured)
    until ``stop`` (see :func:`guard_signals`) or rclpy shutdown; then tear down cleanly."""
    from rclpy.executors import ExternalShutdownException

    timeout_s = 0.05  # EventsExecutor: stop is polled
    if has_guard_conditions(executor) and isinstance(stop, StopEvent):
        stop._wake = node.create_guard_condition(lambda: None).trigger
        timeout_s = 1.0  # woken by work or by stop.set(): it never polls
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
            executor.spin_once(timeout_sec=timeout_s)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        stop._wake = None  # the guard condition goes with the node: a later signal has nothing to wake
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
    tune_thread_for_latency(rt_priority, node_log(node))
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
