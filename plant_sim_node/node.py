"""plant_sim: the nonlinear maglev (:class:`gimc_ros.sim.simulator.MaglevSimulator`) as a ROS 2
node, in wall-clock real time at 1 kHz (or lockstep). Topics: docs/topics.md; parameters:
docs/parameters.md (both generated from :mod:`gimc_ros.ros.topics` and :mod:`gimc_ros.ros.specs`).

One thread owns the 1 kHz path (:meth:`PlantSimNode._run`, :mod:`plant_sim_node.hotpath`): it
sleeps to each absolute deadline (:class:`gimc_ros.sim.ticks.TickSchedule`, adaptive lead),
publishes the gap as serialised CDR on t_k sharp, waits on the command subscription (a wait set of
its own) until the command that echoes t_k arrives, applies it with its arrival offset plus the
injected ``delay_s`` (the timing model of :func:`gimc_ros.sim.closedloop.simulate`), and then
integrates the next sample. With ``hot_path: native`` whole samples run in one C call, which
hands back only the samples that need Python (:mod:`gimc_ros.ros.plant_native`, ``pio_run``).
The executor thread serves parameters, ``~/reset`` and /diagnostics and sleeps otherwise: the
two threads do not pass the GIL per sample. Parameter changes are queued and applied by the loop
at a sample boundary.

``timing: lockstep``: sample k+1 only once the command for sample k arrived (or
``lockstep_timeout_s``, counted), applied with ``lockstep_latency_s``; stamps are the scheduled
instants t0 + k Ts. Both modes hold sample 0 until the controller is matched both ways and
answers (:mod:`plant_sim_node.startup`), so a run starts the same way however long the
controller takes to activate.
"""
from __future__ import annotations

import collections
import json
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState, Range
from std_msgs.msg import String
from std_srvs.srv import Trigger

from gimc_ros.control.plant import NOMINAL, TS_S
from gimc_ros.control.stepper import LATE_COMMAND_S
from gimc_ros.ros.cdr import RangePacker, StatePacker
from gimc_ros.ros.hotpath import HotReader, HotWriter
from gimc_ros.ros.outbox import Outbox
from gimc_ros.ros.params import ValidatedNode
from gimc_ros.ros.plant_clock import PlantClock
from gimc_ros.ros.plant_native import Book, Run, StructRing
from gimc_ros.ros.process import (
    RunProbe,
    has_guard_conditions,
    init_rclpy,
    node_log,
    parse_node_args,
    raise_dds_threads,
    serve,
    start_failed,
)
from gimc_ros.ros.qos import DIAG_QOS, EVENTS_QOS, LOOP_READER_QOS, SENSOR_QOS, STATE_QOS
from gimc_ros.ros.specs import plant_specs
from gimc_ros.sim.realtime import tune_thread_for_latency
from gimc_ros.sim.simulator import SUBSTEPS, MaglevSimulator, SimConfig
from gimc_ros.sim.ticks import TickSchedule
from gimc_ros.sim.trace import PLANT_COLUMNS, SampleTrace

from .hotpath import LATE_EVERY, PROBES, RING, PlantHotPath
from .scenario import PlantScenario
from .startup import RESEND_NS, PlantStartup
from .status import PlantStatus

TS_NS = int(round(TS_S * 1e9))
RUNTIME = ("mass_kg", "delay_s", "noise_std_m", "force_disturbance_N", "sensor_gain", "sensor_bias_m",
           "coil_gain")
NS = 1_000_000_000
START_LEAD_S = 0.1  #: lockstep: the start event precedes sample 0 by this much


class PlantSimNode(PlantHotPath, PlantStartup, PlantScenario, PlantStatus, ValidatedNode):
    def __init__(self, duration_s: float | None = None, probe: bool = False, trace_out: str | None = None,
                 executor: str = "single", **kw):
        super().__init__("plant_sim", **kw)
        self._declare_specs(plant_specs())
        self.schedule = self._load_scenario()
        v = {n: self.get_parameter(n).value for n in self._specs}
        self.v = v
        self.period_ns = int(round(1e9 / v["rate_hz"]))
        self._sim_per_wall = TS_NS / self.period_ns  # simulated time per wall-clock time
        self.n_samples = None if duration_s is None else int(round(duration_s * 1e9 / self.period_ns))
        self.timing = v["timing"]
        self.lockstep = self.timing == "lockstep"
        self.lockstep_latency_s = v["lockstep_latency_s"]
        self.ticks = TickSchedule(self.period_ns)
        self._init_probes(probe)
        self.trace_out = trace_out
        cap = self.n_samples if self.n_samples is not None else 600 * NS // self.period_ns
        self.trace = SampleTrace(PLANT_COLUMNS, cap) if trace_out else None
        self._pending = collections.deque()  # (name, value): parameter changes for the loop
        self._reset_requested = False
        self._stop = threading.Event()
        self.outbox = Outbox()
        self._init_counters()
        self._gap_buf = RangePacker("gap_sensor", radiation_type=Range.INFRARED,
                                    min_range=NOMINAL.gap_min_m, max_range=NOMINAL.gap_max_m)
        self._state_buf = StatePacker("ball")
        self.pub_gap = HotWriter(self, Range, "gap", SENSOR_QOS)
        self.pub_state = HotWriter(self, JointState, "true_state", SENSOR_QOS)
        self.sub_cmd = HotReader(self, JointState, "coil_current", LOOP_READER_QOS)
        self._init_io()
        self.sim = self._make_sim(SimConfig(params=NOMINAL, seed=v["seed"], **{n: v[n] for n in RUNTIME if n != "mass_kg"}))
        self.sim.mass_kg = v["mass_kg"]
        self.pub_events = self.create_publisher(String, "events", EVENTS_QOS)
        self.pub_clock = self.create_publisher(String, "plant_clock", STATE_QOS)
        self._clock_state = None  #: what plant_clock says (executor side; the loop thread's before sample 0)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", DIAG_QOS)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.add_post_set_parameters_callback(self._post_set)
        self.create_timer(1.0, self._publish_diagnostics)
        self.outbox.attach_to(self, self._event, poll_s=None if has_guard_conditions(executor) else 0.02)
        self._last_diag = (time.monotonic_ns(), 0, 0)
        self._thread = threading.Thread(target=self._loop, name="plant_loop", daemon=True)
        self._thread.start()
        self.get_logger().info(f"plant_sim: timing={self.timing}, mass={self.sim.mass_kg} kg, "
                               f"delay={self.sim.delay_s} s, noise={self.sim.noise_std_m} m")

    def _make_sim(self, config: SimConfig) -> MaglevSimulator:
        """The simulator: its step in C (:class:`gimc_ros.ros.sim_native.NativeMaglev`, checked
        bit-identical at load) when the native real-time I/O loaded (:meth:`_init_io`), which
        then queues the commands in it (the Book attached); else Python, and a WARN with the
        reason if the C cannot be built (then the Python hot path too)."""
        if self.io is not None:
            try:
                from gimc_ros.ros.sim_native import NativeMaglev

                sim = NativeMaglev(config)
                self.io.attach_book(self.book, sim)
                self.io.attach_run(self.run, sim)
                return sim
            except Exception as e:  # noqa: BLE001 - NativeUnavailable, or a build error: say why, run Python
                self.get_logger().warning(f"native simulator step unavailable, the Python path runs instead: {e}")
                self.io.close()
                self.io = None
        return MaglevSimulator(config)

    def _init_probes(self, probe: bool) -> None:
        cap = self.n_samples if self.n_samples is not None else 600 * NS // self.period_ns
        names = PROBES if probe else ()
        #: --stats-out, per sample: its slot of the wall-clock schedule (k + skipped periods), and
        #: (ns) tick lateness, t_k -> command taken, the gap publish call, publish -> command
        #: taken, unpack + apply
        self.probe = {n: RunProbe(cap) for n in names}

    def _init_counters(self) -> None:
        #: published, commands, answered (distinct samples answered by a command echoing their stamp),
        #: unmatched (stamps of no recent sample), warm-up answers, late commands, the answered
        #: flags and the transport ring: counted in C on the native path, by hotpath otherwise
        self.book = b = Book(k=-1, period_ns=self.period_ns, substeps=SUBSTEPS, sim_per_wall=self._sim_per_wall,
                             late_ns=int(LATE_COMMAND_S / TS_S * self.period_ns))
        self._flags = b.flags  # a view of the Book's
        self._lat = StructRing(b, "lat", "lat_n")  # command transport latency (arrival - t_k), ns
        self.timeouts = 0
        #: the native sample loop's state (plantio.c pio_run), and the wake-up lateness record of
        #: both paths: late_ticks (woke more than Ts/2 after the deadline), max_late_ns/_k, the ring
        self.run = Run.for_schedule(self.ticks, self.v["true_state_every"], LATE_EVERY)
        self.run.bind_outputs(self.probe, PROBES, self.trace)
        self._late = StructRing(self.run, "late", "late_n")  # realtime: wake-up lateness of each tick, ns
        self._t0_wall = 0
        self._wall_minus_mono = 0
        self._ev_i = 0
        self.warmup_published = 0  # gap messages of the warm-up (before sample 0)
        self.warmup_skipped = 0  # slots between the warm-up and sample 0 (a late warm-up)
        self._state_due = False
        self._state_every = self.v["true_state_every"]
        self._sent_ns = 0
        self._late_post_k = -LATE_EVERY

    # ---------------------------------------------------------------- executor side
    def _post_set(self, params) -> None:
        if self._reflecting:  # the loop applied it already, at its sample
            return
        for p in params:
            if p.name in RUNTIME:
                self._pending.append((p.name, float(p.value)))
                self.run.poke = 1  # the native loop hands the next sample to Python
            elif p.name == "lockstep_latency_s":
                self.lockstep_latency_s = float(p.value)

    def _on_reset(self, request, response):
        self._reset_requested = True
        self.run.poke = 1
        response.success = True
        response.message = "ball back at X, at rest, from the next sample"
        return response

    def _event(self, d: dict) -> None:
        self.pub_events.publish(String(data=json.dumps(d)))
        kind = d.get("kind")
        if kind == "scenario":
            self._reflect(d["name"], d["value"])
        elif kind == "start":
            self._publish_clock(PlantClock(d["timing"], d["stamp0_ns"], 0))
        elif kind == "stall" and self._clock_state is not None:  # the loop's own total: none lost with an event
            self._publish_clock(self._clock_state._replace(skipped_ns=d["skipped_total_ns"]))

    def _publish_clock(self, clock: PlantClock) -> None:
        """``plant_clock``: a state, latched on its own (the events history forgets)."""
        self._clock_state = clock
        self.pub_clock.publish(String(data=clock.encode()))

    # ---------------------------------------------------------------- the 1 kHz loop
    def _loop(self) -> None:
        try:
            self._run()
        except Exception as e:  # noqa: BLE001 - report, never die silently
            self.get_logger().error(f"plant loop died: {e!r}")
            raise

    def _run(self) -> None:
        # lockstep has no deadline to keep and runs flat out: at SCHED_FIFO it would starve every
        # other thread of the machine (the controller's executor, DDS, an observer)
        rt = 0 if self.lockstep else self.v["rt_priority"]
        tune_thread_for_latency(rt, node_log(self))
        raise_dds_threads(rt, node_log(self))
        if self.v["wait_for_controller"]:
            self._wait_for_peers()
        # the start event and plant_clock go out before sample 0 (published here, not through the
        # outbox): the controller learns the timing and sample 0's stamp before the first
        # measurement (lockstep waits START_LEAD_S for it; its stamps then run ahead of the wall clock)
        self._wall_minus_mono = time.time_ns() - time.monotonic_ns()
        if self.lockstep:
            t0 = time.monotonic_ns() + int(START_LEAD_S * NS)
        else:
            t0 = time.monotonic_ns() + 5 * self.period_ns
            if self.v["wait_for_controller"]:
                t0 = self._warm_up(t0)
        self._t0_wall = t0 + self._wall_minus_mono
        self._event({"kind": "start", "t_s": 0.0, "stamp0_ns": self._t0_wall, "timing": self.timing})
        self.outbox.post("info", "plant_sim: sample 0, simulation running")
        if self.lockstep:
            self._await_clock_acked()
            time.sleep(max(0, t0 - time.monotonic_ns()) / NS)  # the rest of START_LEAD_S, if any
        self.ticks.start(t0)
        self._sync_book()  # started: commands count from here
        one = self._sample_lockstep if self.lockstep else self._sample_run if self.io else self._sample_python
        k, gap = 0, self._sample(0)
        while not self._stop.is_set() and one(k, gap):
            self.ticks.advance()
            k = self.ticks.k
            if self.n_samples is not None and k >= self.n_samples:
                self.outbox.post("info", f"{k} samples done (--duration): stopping")
                self._stop.set()
                self.request_exit()
                break
            gap = self._sample(k)  # integrate [t_{k-1}, t_k] as soon as its command is in

    def _sample_lockstep(self, k: int, gap: float) -> bool:
        """Once per sample (lockstep): publish, wait for the command (or the timeout, counted)."""
        self._publish_python(k, gap)
        timeout_ns = int(self.v["lockstep_timeout_s"] * 1e9)
        hold = k == 0 and self.v["wait_for_controller"]  # sent again until answered, from the first
        self._await_command(k, time.monotonic_ns() + (min(timeout_ns, RESEND_NS) if hold else timeout_ns))
        if hold:
            self._hold_sample0(timeout_ns)
        if not self._flags[k % RING] and not self._stop.is_set():
            self.timeouts += 1
        self._publish_state()
        return True

    def _sample(self, k: int, integrated: bool = False) -> float:
        """Once per sample (on the native path, the samples pio_run hands back): integrate
        [t_{k-1}, t_k] (unless C has: ``integrated``), apply queued changes, measure sample k."""
        sim = self.sim
        self.run.poke = 0  # before the queue is read: a change queued meanwhile pokes again
        if integrated:
            sim._drain_events()
        elif k > 0:
            sim.advance()
        if k >= self.schedule.next_k:  # the scenario file's events of this sample (rare)
            for name, value in self.schedule.pop_due(k):
                self._pending.append((name, value))
                self.outbox.post("info", f"scenario: {name} := {value!r} at sample {k}",
                                 {"kind": "scenario", "name": name, "value": value, "sample": k})
        while self._pending:
            name, value = self._pending.popleft()
            old = getattr(sim, name)
            setattr(sim, name, value)
            self.outbox.post("info", f"{name}: {old!r} -> {value!r}, effective at t_sim = {sim.t_s:.4f} s "
                             f"(sample {sim.sample})", {"kind": "param", "name": name, "old": old,
                                                        "value": value, "t_s": sim.t_s})
        if self._reset_requested:
            self._reset_requested = False
            sim.reset()
            self.outbox.post("info", f"reset at t_sim = {sim.t_s:.4f} s",
                             {"kind": "reset", "t_s": sim.t_s, "gap_m": sim.gap_m})
        gap = sim.measure()
        self._flags[k % RING] = 0
        self.book.k = k
        if len(sim.events) > self._ev_i:
            for e in sim.events[self._ev_i:]:
                self.outbox.post("warning", f"event {e.kind} at t_sim = {e.t_s:.4f} s, gap {e.gap_m:.6f} m",
                                 {"kind": e.kind, "t_s": e.t_s, "gap_m": e.gap_m})
            self._ev_i = len(sim.events)
        return gap

    def request_exit(self) -> None:
        """Ask the process to shut down (set by main to its stop event)."""

    def stop(self) -> None:
        self.run.stop = 1  # the native loop hands back at the end of its sample
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self.io is not None and not self._thread.is_alive():  # never under a running C call
            self.io.close()
        if self.trace is not None:
            if self._thread.is_alive() and self.io is not None:  # stuck in pio_run: its rows so far
                self.trace.n = max(self.trace.n, self.run.tr_n)
            self.trace.write(self.trace_out)


def main(argv=None) -> int:
    sys.setswitchinterval(1e-4)  # the executor thread, when it has work, yields the GIL fast
    argv, ours = parse_node_args(argv, "plant_sim_node", "maglev simulator node (1 kHz)")
    stop = init_rclpy(argv)
    try:
        node = PlantSimNode(duration_s=ours.duration, probe=ours.stats_out is not None, trace_out=ours.trace_out,
                            executor=ours.executor)
    except Exception as e:  # noqa: BLE001 - bad parameter file etc.
        return start_failed("plant_sim_node", e, stop)
    node.request_exit = stop.set
    return serve(node, ours, stop, 0, probes=node.probes, on_stop=node.stop)
