"""controller: one GIMC step (K0 + Q + detector H + switch, :class:`gimc_ros.control.stepper.GimcStepper`)
per gap measurement. Topics: docs/topics.md; parameters: docs/parameters.md.

One thread owns the measurement -> command path (:meth:`ControllerNode._run`): it waits on the
``gap`` subscription (:class:`gimc_ros.ros.hotpath.HotReader`, GIL released while waiting),
unpacks the serialised Range, steps, publishes the command first and the monitoring streams
(``residual``, ``residual_f``, ``switch_state``) after it, all as serialised CDR from
preallocated buffers. The same thread is the measurement watchdog: no measurement for
``stale_after_s`` = stale (reported at once), for ``lost_peer_timeout_s`` = lost peer (coil off,
``SAFE``). The executor thread serves parameters, ``~/reset``, the lifecycle services and
/diagnostics; rare transitions (switches, stale, lost peer) reach the log and /diagnostics
through an :class:`Outbox`.

A managed (lifecycle) node, like ros2_control's controllers: *configure* builds and checks the
design (K0, K, Q, H, J_th), *activate* starts commanding from fresh states, *deactivate* drives the
coil to its safe state (off) and stops commanding, *cleanup* drops the design. With ``autostart``
(default) it configures and activates itself, so ``ros2 run`` works as a plain node would.
"""
from __future__ import annotations

import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState, Range
from std_msgs.msg import Bool, Float64, String
from std_srvs.srv import Trigger

from gimc_ros.control.design import GimcDesign, load_threshold
from gimc_ros.control.plant import NOMINAL, TS_S
from gimc_ros.ros.cdr import BoolPacker, Float64Packer, JointStatePacker, unpack_range
from gimc_ros.ros.diagnostics import Ring
from gimc_ros.ros.hotpath import HotReader, HotWriter
from gimc_ros.ros.native import MAX_REFERENCE_EVENTS
from gimc_ros.ros.outbox import Outbox
from gimc_ros.ros.params import ValidatedLifecycleNode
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
from gimc_ros.ros.specs import controller_specs
from gimc_ros.sim.realtime import tune_thread_for_latency
from gimc_ros.sim.schedule import NEVER
from gimc_ros.sim.trace import CONTROLLER_COLUMNS, SampleTrace

from .lifecycle import ControllerLifecycle
from .native_path import ControllerNativePath
from .plant_events import ControllerPlantEvents
from .scenario import ControllerScenario
from .status import ControllerStatus
from .transitions import ControllerTransitions

TS_NS = int(round(TS_S * 1e9))
RING = 4096
MISSED_GAP_NS = TS_NS * 3 // 2  #: a stamp gap this long means samples were missed
#: a measurement older than this when taken means the loop itself stalled (5 ms: the plant's own
#: stall limit and the shortest stall of the hold-window study; the latency jitter below it is
#: covered by the thresholds' calibration, and holding on every late sample kept the detector
#: held for long stretches on a loaded machine). Only with a real-time plant (lockstep stamps are
#: not wall time); before plant_clock is applied, only from the armed sample on (docs/reliability.md)
LATE_STAMP_NS = 5 * TS_NS
NS = 1_000_000_000
PROBE_CAPACITY = 600_000  #: --stats-out: 10 min at 1 kHz, preallocated


class ControllerNode(ControllerLifecycle, ControllerScenario, ControllerStatus, ControllerTransitions,
                     ControllerNativePath, ControllerPlantEvents, ValidatedLifecycleNode):
    def __init__(self, design: GimcDesign | None = None, probe: bool = False, trace_out: str | None = None,
                 executor: str = "single", **kw):
        super().__init__("controller", **kw)
        self._declare_specs(controller_specs(load_threshold()))
        v = {n: self.get_parameter(n).value for n in self._specs}
        self._ref_events = self._load_scenario(v["scenario_file"])
        if v["hot_path"] == "native" and len(self._ref_events) > MAX_REFERENCE_EVENTS:
            raise ValueError(f"scenario_file {v['scenario_file']!r}: {len(self._ref_events)} reference_m events; "
                             f"hot_path native takes at most {MAX_REFERENCE_EVENTS} (hot_path:=python any number)")
        if not v["stale_after_s"] < v["lost_peer_timeout_s"]:
            raise ValueError(f"stale_after_s = {v['stale_after_s']!r} must be below "
                             f"lost_peer_timeout_s = {v['lost_peer_timeout_s']!r}")
        self.v = v
        self._design_given = design
        self.design = None
        self.stepper = None  # built by configure
        self._commanding = False  # active: the loop steps and publishes
        self.reference_m = v["reference_m"]
        self.stale_ns = int(v["stale_after_s"] * 1e9)
        self.lost_timeout_ns = int(v["lost_peer_timeout_s"] * 1e9)
        #: --stats-out, per measurement (ns): stamp -> taken, unpack, step, command publish call,
        #: monitoring publish calls
        self.probe = {n: RunProbe(PROBE_CAPACITY) for n in ("stamp", "rx", "unpack", "step", "pub", "mon")} if probe else {}
        self._stamp_base = 0  # --stats-out: stamps are stored relative to the first one (float64)
        self.trace_out = trace_out
        # + headroom for the plant's warm-up samples, which the controller answers too
        self.trace = SampleTrace(CONTROLLER_COLUMNS, PROBE_CAPACITY + 60_000) if trace_out else None
        self.outbox = Outbox()
        self._init_state()
        self._cmd_buf = JointStatePacker("coil")
        self._r_buf, self._f_buf, self._sw_buf = Float64Packer(), Float64Packer(), BoolPacker()
        self.pub_cmd = HotWriter(self, JointState, "coil_current", SENSOR_QOS)
        self.pub_r, self.pub_f = (HotWriter(self, Float64, name, SENSOR_QOS) for name in ("residual", "residual_f"))
        self.pub_sw = HotWriter(self, Bool, "switch_state", SENSOR_QOS)
        self.sub_gap = HotReader(self, Range, "gap", LOOP_READER_QOS)
        self.pub_active = self.create_publisher(String, "active_controller", STATE_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", DIAG_QOS)
        self.create_subscription(String, "events", self._on_plant_event, EVENTS_QOS)
        self._clock_sub = self.create_subscription(String, "plant_clock", self._on_plant_clock, STATE_QOS)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.add_post_set_parameters_callback(self._post_set)
        self.create_timer(v["diagnostics_period_s"], self._publish_diagnostics)
        self.outbox.attach_to(self, self._on_transition, poll_s=None if has_guard_conditions(executor) else 0.02)
        self._stop = threading.Event()
        self._init_native(PROBE_CAPACITY)
        self._thread = threading.Thread(target=self._loop, name="controller_loop", daemon=True)
        self._thread.start()

    def _init_state(self) -> None:
        self.received = 0  # measurements received = answered (the four topics, one message each)
        self.missed = self.out_of_order = 0
        self.switches = 0
        self.last_switch_stamp_ns = 0  # stamp of the measurement at which the switch last changed
        self._last_stamp = 0
        self._lat = Ring(RING)  # stamp -> taken, ns
        self._step = Ring(RING)  # GIMC step, ns
        self._cb = Ring(RING)  # take -> command published, ns
        self._last_diag = (time.monotonic_ns(), 0)
        self._switch_on = False
        self._active = None
        self._bad_seen = 0
        self._reset_requested = False
        self.stale = False
        self.stale_events = 0
        self.lost = False
        self.lost_events = 0
        self._last_rx_mono = 0
        self.plant_lockstep = None  # from the plant's latched plant_clock (None: not seen yet)
        self._plant_stall_n = 0  # set by the executor on a plant stall / late_command event, taken by the loop
        self._ref_stamps = []  # the scenario's reference events: (stamp_ns, value), once sample 0 is known
        self._ref_i = 0
        self._ref_next = NEVER  # stamp of the next one
        self._stamp_shift_ns = 0  # the plant run's stall skips so far (plant_clock): stamps moved on, samples did not
        self.late_samples = 0  # measurements that started an evidence hold
        self.own_stalls = 0  # waits that returned > stale_after_s late (this process was frozen)

    # ---------------------------------------------------------------- executor side
    def _post_set(self, params) -> None:
        st = self.stepper
        if st is None or self._reflecting:  # unconfigured: configure reads them; reflected: in force
            return
        for p in params:
            n, v = p.name, p.value
            if n == "reference_m" and self.native is not None:
                self.reference_m = v
                self._native_post(("reference", v, 0))
            elif n == "threshold":
                st.threshold = v
            elif n == "mode":
                st.set_mode(v)
            elif n == "reference_m":
                self.reference_m = v
            elif n == "rule":
                st.set_rule(v)
            elif n == "detector":
                st.set_detector(v)
            elif n == "switch_init":
                st.switch_init = v
            elif n == "ramp_s":
                st.ramp_s = v
            else:
                continue
            if self.native is not None and n != "reference_m":
                self.native.sync(st, reset_switch=n in ("rule", "detector"))
            k = int(self.native.stats().get("k", 0)) if self.native is not None else st.k
            self.get_logger().info(f"{n} -> {v!r} from sample {k} (t = {k * st.dt:.4f} s)")

    def _on_reset(self, request, response):
        if self.native is not None:
            self._native_post(("reset", 0, 0))
        else:
            self._reset_requested = True  # done by the loop before its next step
        response.success = True
        response.message = "controller states zeroed, switch re-armed"
        return response

    def _publish_active(self, name: str) -> None:
        if name != self._active:
            self._active = name
            self.pub_active.publish(String(data=name))

    def _on_transition(self, e: dict) -> None:
        """The hot path's transitions (logged by the outbox): each also gets a /diagnostics status at once."""
        if e.get("kind") == "reference":
            self._reflect_reference(e["value"])
        else:
            self._publish_diagnostics(event=True)

    def _sync_active(self) -> None:
        """Once per sample (a few comparisons): publish active_controller when it changes."""
        g = self.stepper.q_gain
        if self.lost:
            name = "SAFE"
        elif g <= 0.0:
            name = "K0"
        elif g >= 1.0:
            name = "K"
        else:
            name = "K0->K" if self._switch_on else "K->K0"
        self._publish_active(name)

    # ---------------------------------------------------------------- the hot path
    def _loop(self) -> None:
        try:
            self._run()
        except Exception as e:  # noqa: BLE001 - report, never die silently
            self.get_logger().error(f"controller loop died: {e!r}")
            raise

    def _run(self) -> None:
        tune_thread_for_latency(self.v["rt_priority"], node_log(self))
        raise_dds_threads(self.v["rt_priority"], node_log(self))
        if self.native is not None:
            return self._run_native()
        wait, take, mono = self.sub_gap.wait_ns, self.sub_gap.take, time.monotonic_ns
        half_stale = self.stale_ns // 2
        overslept = half_stale + self.stale_ns  # a wake-up this long after the previous one: this
        t_woke = mono()  # process itself stalled (frozen in the wait or in the sample before it)
        while not self._stop.is_set():
            wait(half_stale)
            t_prev, t_woke = t_woke, mono()
            b = take()
            if not self._commanding:  # unconfigured or inactive: measurements are dropped
                while b is not None:
                    b = take()
                continue
            if t_woke - t_prev > overslept and self._last_rx_mono:
                # the host froze us (a VM pause freezes the plant too): silence we slept through is
                # not the peer's; it gets the full timeouts from now (counted also when a sample
                # sent just before the freeze was waiting)
                self._last_rx_mono = t_woke
                self.own_stalls += 1
            if b is None:
                self._watchdog(t_woke)
                continue
            self._in_step = True  # before the check: _coil_off waits for this sample's command
            while b is not None and self._commanding:
                self._on_gap(b)
                b = take()
            self._in_step = False

    def _watchdog(self, now: int) -> None:
        """On a quiet wait (no measurement for stale/2): stale, then lost peer (coil off)."""
        if self.lost or not self._last_rx_mono or self.plant_lockstep:
            return
        quiet = now - self._last_rx_mono
        if not self.stale and quiet > self.stale_ns:
            self.stale = True
            self.stale_events += 1
            self._post_stale(quiet)
        if quiet > self.lost_timeout_ns:
            # safe state: coil off (the ball drops onto its support, harmless), nothing integrates
            self.lost = True
            self.lost_events += 1
            s, ns = divmod(time.time_ns(), NS)  # answers no sample
            self.pub_cmd.publish(self._cmd_buf.pack(s, ns, float(NOMINAL.current_min_A)))
            self._sync_active()
            self._post_lost(quiet)

    def _on_gap(self, b: bytes) -> None:
        """Once per sample: unpack, step, publish the command, then the monitoring streams."""
        t_rx = time.time_ns()
        p0 = time.perf_counter_ns()
        self._last_rx_mono = time.monotonic_ns()
        if self.stale:
            self._back(p0)
        if self._reset_requested:
            self._reset_requested = False
            self.stepper.reset()
            self._switch_on = False
            self._post_reset()
        sec, nsec, gap = unpack_range(b)
        sns = sec * NS + nsec
        if sns == self._last_stamp:  # the same sample again (lockstep re-sends an unanswered one)
            self.pub_cmd.publish(self._cmd_buf.buf)  # the same answer: stepping twice would
            return  # advance the controller's states one sample more than the plant's
        late = self._lateness(sns, t_rx)
        if late:
            self.stepper.hold_evidence(late)  # a late loop is not evidence of a plant fault
        if sns - self._stamp_shift_ns >= self._ref_next:  # the schedule in sample-0 stamps
            self._reference_due(sns - self._stamp_shift_ns)
        pu = time.perf_counter_ns()
        res = self.stepper.step(gap, self.reference_m)
        p1 = time.perf_counter_ns()
        self.pub_cmd.publish(self._cmd_buf.pack(sec, nsec, res.current_A))
        p2 = time.perf_counter_ns()
        self.pub_r.publish(self._r_buf.pack(res.residual_r))
        self.pub_f.publish(self._f_buf.pack(res.residual_f))
        self.pub_sw.publish(self._sw_buf.pack(res.switch_on))
        p3 = time.perf_counter_ns()
        if self.trace is not None:
            self.trace.put(0, sns, res.residual_r, res.residual_f, float(res.switch_on), res.current_A)
        if res.switch_on != self._switch_on:
            self._switched(res, sns)
        self._sync_active()
        self._count(sns, t_rx, p0, pu, p1, p2, p3)

    def _lateness(self, sns: int, t_rx: int) -> int:
        """Once per sample: how many samples the loop itself was late by (0: on time): missed
        samples (a stamp gap), a stamp older than LATE_STAMP_NS (the measurement waited), a stall
        the plant announced. Counts missed and out-of-order samples on the way."""
        late = 0
        last = self._last_stamp
        if last:
            d = sns - last
            if d > MISSED_GAP_NS:
                late = (d + TS_NS // 2) // TS_NS - 1
                self.missed += late
            elif d <= 0:
                self.out_of_order += 1
        if sns > last:
            self._last_stamp = sns
        if t_rx - sns > LATE_STAMP_NS and (self.plant_lockstep is False
                                           or (self.plant_lockstep is None and self.stepper.k >= self.stepper.arm_k)):
            late += (t_rx - sns) // TS_NS  # lockstep stamps are not wall time: see LATE_STAMP_NS
        if self._plant_stall_n:
            late += self._plant_stall_n
            self._plant_stall_n = 0
        if late:
            self.late_samples += 1
        return late

    def _count(self, sns: int, t_rx: int, p0: int, pu: int, p1: int, p2: int, p3: int) -> None:
        """Once per sample: the statistics rings and probes."""
        self._lat.put(t_rx - sns)
        self._step.put(p1 - pu)
        self._cb.put(p2 - p0)
        if self.probe:
            i = self.received
            pr = self.probe
            if not self._stamp_base:
                self._stamp_base = sns
            pr["stamp"].put(i, sns - self._stamp_base)
            pr["rx"].put(i, t_rx - sns)
            pr["unpack"].put(i, pu - p0)
            pr["step"].put(i, p1 - pu)
            pr["pub"].put(i, p2 - p1)
            pr["mon"].put(i, p3 - p2)
        self.received += 1

    def _switched(self, res, sns: int) -> None:
        """A switch-on or switch-off edge (rare): counted, logged by the executor thread."""
        self._switch_on = res.switch_on
        self.switches += 1
        self.last_switch_stamp_ns = sns
        st = self.stepper
        self._post_switch(res.switch_on, st.k * st.dt, st.last_cause, st.last_cause_abs_r, st.threshold,
                          st.last_cause_energy, st.energy_threshold)

    def _back(self, now: int) -> None:
        """Measurements again after a stale period (a lost peer re-initialises the states)."""
        self.stale = False
        was_lost = self.lost
        if was_lost:
            self.lost = False
            self.stepper.reset()  # fresh states: no integrator kick from before the outage
            self._switch_on = False
            self._last_stamp = 0
        self._post_back(was_lost)

    def stop(self) -> None:
        self._stop.set()
        if self.native is not None:
            self.native.stop()
        self._thread.join(timeout=2.0)
        if self.native is not None:
            self._pull_native()
            if not self._thread.is_alive():
                self.native.close()  # its wait set and guard condition, before rclpy's context goes
        if self.trace is not None:
            self.trace.write(self.trace_out)

def main(argv=None) -> int:
    sys.setswitchinterval(1e-4)  # the executor thread, when it has work, yields the GIL fast
    argv, ours = parse_node_args(argv, "controller_node", "GIMC controller node (one step per sample)")
    stop = init_rclpy(argv)
    try:
        node = ControllerNode(probe=ours.stats_out is not None, trace_out=ours.trace_out,
                            executor=ours.executor)
        if node.get_parameter("autostart").value:
            node.trigger_configure()
            node.trigger_activate()
    except Exception as e:  # noqa: BLE001 - bad parameter file etc.
        return start_failed("controller_node", e, stop)
    return serve(node, ours, stop, 0, probes=node.probes, on_stop=node.stop)
