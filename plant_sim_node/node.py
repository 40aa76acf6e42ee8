"""plant_sim: the nonlinear maglev simulator, in wall-clock real time at 1 kHz (or lockstep).

Topics (names relative, so a namespace applies):

=================  ==============================  ==========================================
``gap``            sensor_msgs/msg/Range           pub, every sample. header.stamp = the sample
                                                   instant t_k, frame_id 'gap_sensor', range =
                                                   measured gap (m), min/max_range = the
                                                   physical limits. QoS: best effort, depth 1.
``coil_current``   sensor_msgs/msg/JointState      sub. name ['coil'], effort [current_A],
                                                   header.stamp = the echoed stamp of the gap
                                                   sample it answers. QoS: best effort, keeps 10
                                                   (LOOP_READER_QOS, see common.py).
``true_state``     sensor_msgs/msg/JointState      pub, every ``true_state_every`` samples:
                                                   position [true gap], velocity [gap rate],
                                                   effort [applied current]; stamp = t_k.
                                                   QoS: best effort, depth 1.
``events``         std_msgs/msg/String             pub, JSON {"t_s", "kind", "gap_m"} for
                                                   touch/drop/release; also kinds "start"
                                                   (stamp0_ns: stamp of sample 0, so t_sim =
                                                   stamp - stamp0 - the skipped_s of every
                                                   "stall" so far), "param", "reset", "stall"
                                                   (this process stalled > 5 ms: the schedule
                                                   moved on by skipped_s, not replayed). QoS: reliable, transient local,
                                                   depth 50.
``/diagnostics``   diagnostic_msgs/DiagnosticArray pub, ~1 Hz: samples published, commands
                                                   received/answered, lockstep timeouts, late
                                                   ticks, transport latency p50/p99/max.
=================  ==============================  ==========================================

Best effort, depth 1 for the 1 kHz streams: a late or lost sample must not be retransmitted
(it would arrive after the next one and delay it); missing samples are counted instead.

Timing (the core's model, :func:`gimc_ros.scenarios.simulate`): the loop thread wakes at the
absolute deadlines t0 + k Ts (clock_nanosleep TIMER_ABSTIME on CLOCK_MONOTONIC; never chained
relative sleeps, so the schedule cannot drift). At tick k it integrates the sample [t_{k-1},
t_k] with every command queued so far, applies pending parameter changes (logged with the
simulation time at which they take effect), measures and publishes sample k. A command that
arrives at wall time t_a is queued with ``sim.command(i, t_a - t_m)``, t_m being the instant of
the simulator's current sample on the plant's clock, so it takes effect at its real arrival
plus the injected ``delay_s`` (0.1 ms resolution).

``timing: lockstep``: the plant publishes sample k and waits for the command that echoes its
stamp (or ``lockstep_timeout_s``; timeouts are counted), queues it with the fixed
``lockstep_latency_s``, then advances: runs are reproducible under any load, as fast as the
round trip allows. Stamps are then the *scheduled* instants t0 + k Ts (not wall time), so the
controller's stamp-gap detection still works; its latency figure is meaningless in lockstep.

Both modes wait, before sample 0, until ``wait_for_subscribers`` subscribers of ``gap`` (default
1) and a publisher of ``coil_current`` are matched (``wait_for_controller``), so the ball does not
fall meanwhile (and a recorder started first has sample 0).

Parameters (runtime unless marked read-only; every change is validated and refused with a reason
naming the value and the allowed range): ``mass_kg`` [0.05, 2], ``delay_s`` [0, 0.01],
``noise_std_m`` [0, 1e-4], ``force_disturbance_N`` [-5, 5], ``sensor_gain`` [0.5, 1.5],
``sensor_bias_m`` [-2e-3, 2e-3], ``coil_gain`` [0.3, 1.5], ``lockstep_latency_s`` [0, 0.01];
read-only: ``timing``, ``lockstep_timeout_s``, ``seed``, ``true_state_every``,
``wait_for_controller``, ``wait_for_subscribers``. Service ``~/reset`` (std_srvs/Trigger): ball back at X, at rest.
"""
from __future__ import annotations

import json
import sys
import threading
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState, Range
from std_msgs.msg import String
from std_srvs.srv import Trigger

from gimc_ros.control.plant import NOMINAL, TS_S
from gimc_ros.ros.params import ValidatedNode
from gimc_ros.ros.process import RunProbe, init_rclpy, node_log, parse_node_args, serve
from gimc_ros.ros.qos import DIAG_QOS, EVENTS_QOS, LOOP_READER_QOS, SENSOR_QOS
from gimc_ros.ros.specs import plant_specs
from gimc_ros.sim.realtime import DeadlineSleeper, percentiles_us, tune_thread_for_latency
from gimc_ros.sim.simulator import MaglevSimulator, SimConfig

TS_NS = int(round(TS_S * 1e9))

RING = 4096  # samples of history kept for answered-flags and latency statistics
#: the loop sleeps (clock_nanosleep, absolute, GIL released) until ADVANCE_LEAD_NS before a
#: deadline, integrates the sample, and spins the few microseconds left to publish on the
#: deadline: the kernel's wake-up latency and the ~20 us integration leave the latency path.
#: Half the simulator's 0.1 ms step, so the timing model stays exact (see _run).
ADVANCE_LEAD_NS = 50_000
#: a tick this late means the simulator's own process stalled: see _run
STALL_NS = 5_000_000
RUNTIME = ("mass_kg", "delay_s", "noise_std_m", "force_disturbance_N", "sensor_gain", "sensor_bias_m",
           "coil_gain")


class PlantSimNode(ValidatedNode):
    def __init__(self, duration_s: float | None = None, probe: bool = False, **kw):
        super().__init__("plant_sim", **kw)
        self._declare_specs(plant_specs())
        gp = self.get_parameter
        self.period_ns = int(round(1e9 / gp("rate_hz").value))
        self._sim_per_wall = TS_NS / self.period_ns  # simulated time per wall-clock time
        self.n_samples = None if duration_s is None else int(round(duration_s * 1e9 / self.period_ns))
        cap = self.n_samples if self.n_samples is not None else 600 * 1_000_000_000 // self.period_ns
        self.probe_late = RunProbe(cap) if probe else None  # tick lateness, ns
        self.probe_lat = RunProbe(cap) if probe else None  # sample instant -> first command, ns
        self.timing = gp("timing").value
        self.lockstep = self.timing == "lockstep"
        self.lockstep_timeout_s = gp("lockstep_timeout_s").value
        self.lockstep_latency_s = gp("lockstep_latency_s").value
        self.true_state_every = gp("true_state_every").value
        self.wait_for_controller = gp("wait_for_controller").value
        self.wait_for_subscribers = gp("wait_for_subscribers").value
        self.rt_priority = gp("rt_priority").value
        cfg = SimConfig(params=NOMINAL, delay_s=gp("delay_s").value, noise_std_m=gp("noise_std_m").value,
                        force_disturbance_N=gp("force_disturbance_N").value, sensor_gain=gp("sensor_gain").value,
                        sensor_bias_m=gp("sensor_bias_m").value, coil_gain=gp("coil_gain").value,
                        seed=gp("seed").value)
        self.sim = MaglevSimulator(cfg)
        self.sim.mass_kg = gp("mass_kg").value
        self.p = NOMINAL

        self._lock = threading.Lock()
        self._answer = threading.Condition(self._lock)
        self._pending: dict = {}  # parameter changes to apply at the next sample boundary
        self._reset_requested = False
        self._stop = threading.Event()

        # counters and rings (written under the lock, read by the diagnostics timer)
        self.published = 0
        self.commands = 0
        self.answered = 0  # distinct samples answered by a command echoing their stamp
        self.unmatched = 0  # commands whose stamp matches no recent sample
        self.timeouts = 0
        self.late_ticks = 0  # realtime: ticks that woke more than Ts/2 after their deadline
        self.stall_skips = 0  # times the schedule was shifted after a stall of this process
        self.stall_skipped_ns = 0
        self.max_lateness_ns = 0
        self.max_lateness_k = -1
        self._flags = bytearray(RING)
        self._lat = [0] * RING  # command transport latency (arrival - t_k), ns
        self._lat_n = 0
        self._lat_seen = 0
        self._late = [0] * RING  # realtime: wake-up lateness of each tick, ns
        self._k = -1  # index of the last published sample
        self._t0_mono = 0
        self._t0_wall = 0
        self._ev_i = 0
        self._started = False

        self.pub_gap = self.create_publisher(Range, "gap", SENSOR_QOS)
        self.pub_state = self.create_publisher(JointState, "true_state", SENSOR_QOS)
        self.pub_events = self.create_publisher(String, "events", EVENTS_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", DIAG_QOS)
        self.sub_cmd = self.create_subscription(JointState, "coil_current", self._on_command, LOOP_READER_QOS)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.add_post_set_parameters_callback(self._post_set)
        self.create_timer(1.0, self._publish_diagnostics)
        self._last_diag = (time.monotonic_ns(), 0, 0)

        m = Range()
        m.header.frame_id = "gap_sensor"
        m.radiation_type = Range.INFRARED  # closest enum; the sensor is an eddy-current probe
        m.field_of_view = 0.0
        m.min_range = float(self.p.gap_min_m)
        m.max_range = float(self.p.gap_max_m)
        self._gap_msg = m
        s = JointState()
        s.name = ["ball"]
        s.position = [0.0]
        s.velocity = [0.0]
        s.effort = [0.0]
        self._state_msg = s
        self._thread = threading.Thread(target=self._loop, name="plant_loop", daemon=True)
        self._thread.start()
        self.get_logger().info(f"plant_sim: timing={self.timing}, mass={self.sim.mass_kg} kg, "
                               f"delay={self.sim.delay_s} s, noise={self.sim.noise_std_m} m")

    # ---------------------------------------------------------------- parameters
    def _post_set(self, params) -> None:
        with self._lock:
            for p in params:
                if p.name in RUNTIME:
                    self._pending[p.name] = float(p.value)
                elif p.name == "lockstep_latency_s":
                    self.lockstep_latency_s = float(p.value)

    def _apply_pending(self) -> None:  # loop thread, lock held, at a sample boundary
        for name, value in self._pending.items():
            old = getattr(self.sim, name)
            setattr(self.sim, name, value)
            t = self.sim.t_s
            self.get_logger().info(f"{name}: {old!r} -> {value!r}, effective at t_sim = {t:.4f} s "
                                   f"(sample {self.sim.sample})")
            self._event({"kind": "param", "name": name, "old": old, "value": value, "t_s": t})
        self._pending.clear()

    def _on_reset(self, request, response):
        with self._lock:
            self._reset_requested = True
        response.success = True
        response.message = "ball back at X, at rest, from the next sample"
        return response

    def _event(self, d: dict) -> None:
        self.pub_events.publish(String(data=json.dumps(d)))

    # ---------------------------------------------------------------- command input
    def _on_command(self, msg: JointState) -> None:
        # arrival = when this callback runs (one argument only: rclpy 7.1.6's EventsExecutor
        # never calls a subscription callback that also takes the MessageInfo, measured)
        now = time.monotonic_ns()
        if not msg.effort:
            return
        current = msg.effort[0]
        with self._lock:
            if not self._started:
                return
            self.commands += 1
            P = self.period_ns
            j = (msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec - self._t0_wall + P // 2) // P
            k = self._k
            if not (0 <= k - j < RING):
                # answers no recent sample (e.g. the controller's coil-off on a lost peer): in
                # real time the coil driver applies it like any command; lockstep ignores it
                self.unmatched += 1
                if not self.lockstep:
                    lat = (now - (self._t0_mono + self.sim.sample * P)) * 1e-9 * self._sim_per_wall
                    self.sim.command(current, lat if lat > 0.0 else 0.0)
                return
            first = not self._flags[j % RING]
            if self.lockstep:
                if j != k or not first:
                    self.unmatched += 1  # an answer that came after its timeout: ignored
                    return
                self.sim.command(current, self.lockstep_latency_s)
            else:
                # offset of the arrival within the simulator's current sample, on our clock
                lat = (now - (self._t0_mono + self.sim.sample * P)) * 1e-9 * self._sim_per_wall
                self.sim.command(current, lat if lat > 0.0 else 0.0)
                self._lat[self._lat_n % RING] = now - (self._t0_mono + j * P)
                self._lat_n += 1
                if first and self.probe_lat is not None:
                    self.probe_lat.put(j, now - (self._t0_mono + j * P))
            if first:
                self._flags[j % RING] = 1
                self.answered += 1
            if self.lockstep:
                self._answer.notify()

    # ---------------------------------------------------------------- the 1 kHz loop
    def _wait_for_peers(self) -> None:
        t_log = time.monotonic()
        while not self._stop.is_set():
            # matched endpoints on both of our sides, not just names in the graph: on a loaded
            # machine the graph showed the controller ~1.6 s before its commands arrived
            if (self.pub_gap.get_subscription_count() >= self.wait_for_subscribers
                    and self.sub_cmd.get_publisher_count() > 0):
                time.sleep(0.3)  # let discovery of the return path settle both ways
                return
            if time.monotonic() - t_log > 5.0:
                self.get_logger().info("waiting for a controller (gap subscriber, coil_current publisher)")
                t_log = time.monotonic()
            time.sleep(0.02)

    def _loop(self) -> None:
        try:
            self._run()
        except Exception as e:  # noqa: BLE001 - report, never die silently
            self.get_logger().error(f"plant loop died: {e!r}")
            raise

    def _run(self) -> None:
        tune_thread_for_latency(self.rt_priority, node_log(self))
        sleep_until_ns = DeadlineSleeper().sleep_until_ns
        if self.wait_for_controller:
            self._wait_for_peers()
        sim = self.sim
        gap_msg, state_msg = self._gap_msg, self._state_msg
        pub_gap, pub_state = self.pub_gap, self.pub_state
        every = self.true_state_every
        lockstep = self.lockstep
        timeout = self.lockstep_timeout_s
        P = self.period_ns
        half = P // 2
        probe_late = self.probe_late
        n_samples = self.n_samples
        with self._lock:
            t0_mono = time.monotonic_ns() + 5 * P
            self._t0_mono = t0_mono
            self._wall_minus_mono = time.time_ns() - time.monotonic_ns()
            self._t0_wall = t0_mono + self._wall_minus_mono
            self._started = True
        t0_wall = self._t0_wall
        self.get_logger().info("plant_sim: sample 0, simulation running")
        self._event({"kind": "start", "t_s": 0.0, "stamp0_ns": t0_wall, "timing": self.timing})
        k = 0
        mono = time.monotonic_ns
        while not self._stop.is_set():
            if not lockstep:
                # Integrate [t_{k-1}, t_k] ADVANCE_LEAD_NS before t_k, then publish at t_k sharp.
                # Exact: a command arriving in the last half substep (50 us) would round to t_k
                # in the timing model, and after the advance it is applied at t_k.
                deadline = t0_mono + k * P
                sleep_until_ns(deadline - ADVANCE_LEAD_NS)
                over = mono() - deadline
                stalled = over > STALL_NS
                if stalled:
                    # the simulator itself stalled (the host, not the plant): do not replay the
                    # missed ticks in a burst the controller cannot follow; shift the schedule
                    # (sample times and stamps) by whole periods and count the skip
                    skip = (over // P + 1) * P
                    t0_mono += skip
                    with self._lock:
                        self._t0_mono = t0_mono
                        self._t0_wall += skip
                        self.stall_skips += 1
                        self.stall_skipped_ns += skip
                    t0_wall = self._t0_wall
                    deadline += skip
                    self._event({"kind": "stall", "t_s": sim.t_s, "late_s": over * 1e-9,
                                 "skipped_s": skip * 1e-9})
                    sleep_until_ns(deadline - ADVANCE_LEAD_NS)
            with self._lock:
                if k > 0:
                    sim.advance()
                if self._pending:
                    self._apply_pending()
                if self._reset_requested:
                    sim.reset()
                    self._reset_requested = False
                    self.get_logger().info(f"reset at t_sim = {sim.t_s:.4f} s")
                    self._event({"kind": "reset", "t_s": sim.t_s, "gap_m": sim.gap_m})
                gap = sim.measure()
                self._flags[k % RING] = 0
                self._k = k
                if len(sim.events) > self._ev_i:
                    for e in sim.events[self._ev_i:]:
                        self.get_logger().warning(f"event {e.kind} at t_sim = {e.t_s:.4f} s, gap {e.gap_m:.6f} m")
                        self._event({"kind": e.kind, "t_s": e.t_s, "gap_m": e.gap_m})
                    self._ev_i = len(sim.events)
                true_gap, vel, cur = sim.gap_m, sim.vel_m_s, sim.current_A
            if not lockstep:
                while mono() < deadline:
                    pass
                late = over if stalled else mono() - deadline  # a stall counts as its lateness
                self._late[k % RING] = late
                if probe_late is not None:
                    probe_late.put(k, late)
                if late > half:
                    self.late_ticks += 1
                if late > self.max_lateness_ns:
                    self.max_lateness_ns = late
                    self.max_lateness_k = k
            s, ns = divmod(t0_wall + k * P, 1_000_000_000)
            st = gap_msg.header.stamp
            st.sec, st.nanosec = s, ns
            gap_msg.range = gap
            pub_gap.publish(gap_msg)
            self.published += 1
            if k % every == 0:
                st2 = state_msg.header.stamp
                st2.sec, st2.nanosec = s, ns
                state_msg.position[0] = true_gap
                state_msg.velocity[0] = vel
                state_msg.effort[0] = cur
                pub_state.publish(state_msg)
            if lockstep:
                with self._lock:
                    if not self._flags[k % RING]:
                        self._answer.wait_for(lambda: self._flags[k % RING] or self._stop.is_set(),
                                              timeout)
                        if not self._flags[k % RING] and not self._stop.is_set():
                            self.timeouts += 1
            k += 1
            if n_samples is not None and k >= n_samples:
                self.get_logger().info(f"{k} samples done (--duration): stopping")
                self._stop.set()
                self.request_exit()

    def request_exit(self) -> None:
        """Ask the process to shut down (set by main to its stop event)."""

    def probes(self) -> dict:
        """The whole run's probes, for ``--stats-out`` (gimc bench)."""
        with self._lock:
            return {"published": self.published, "expected": self._k + 1,
                    # samples 0, N, 2N, ... of the published ones
                    "published_true_state": -(-self.published // self.true_state_every),
                    "tick_lateness_ns": self.probe_late.tolist() if self.probe_late else [],
                    "latency_ns": self.probe_lat.a[: self._k + 1].tolist() if self.probe_lat else [],
                    "gap_m": self.sim.gap_m, "contact": self.sim.contact,
                    "period_ns": self.period_ns, "timing": self.timing}

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            self._answer.notify_all()
        self._thread.join(timeout=2.0)

    # ---------------------------------------------------------------- diagnostics
    def stats(self) -> dict:
        with self._lock:
            n = min(self._lat_n, RING)
            i = self._lat_n
            lat = [self._lat[(i - 1 - j) % RING] for j in range(n)]
            new = self._lat_n - self._lat_seen
            self._lat_seen = self._lat_n
            d = {"published": self.published, "commands": self.commands, "answered": self.answered,
                 "unmatched": self.unmatched, "timeouts": self.timeouts, "late_ticks": self.late_ticks,
                 "stall_skips": self.stall_skips, "stall_skipped_ms": self.stall_skipped_ns * 1e-6,
                 "max_tick_lateness_us": self.max_lateness_ns * 1e-3,
                 "max_tick_lateness_sample": self.max_lateness_k, "t_sim_s": self.sim.t_s,
                 "gap_m": self.sim.gap_m, "contact": self.sim.contact or "none",
                 "saturated_commands": self.sim.saturated_commands, "timing": self.timing,
                 "mass_kg": self.sim.mass_kg, "delay_s": self.sim.delay_s}
        lat = lat[: max(0, min(new, n))]
        kk = self._k
        late = percentiles_us([self._late[(kk - j) % RING] for j in range(min(kk + 1, RING, 1000))])
        d.update({"tick_lateness_p50_us": late["p50"], "tick_lateness_p99_us": late["p99"]})
        pc = percentiles_us(lat)
        d.update({"latency_p50_us": pc["p50"], "latency_p99_us": pc["p99"], "latency_max_us": pc["max"]})
        return d

    def _publish_diagnostics(self) -> None:
        now = time.monotonic_ns()
        d = self.stats()
        t_prev, pub_prev, ans_prev = self._last_diag
        dt = (now - t_prev) * 1e-9
        d["rate_hz"] = (d["published"] - pub_prev) / dt if dt > 0 else 0.0
        d["answer_rate_hz"] = (d["answered"] - ans_prev) / dt if dt > 0 else 0.0
        self._last_diag = (now, d["published"], d["answered"])
        st = DiagnosticStatus()
        st.name = f"{self.get_fully_qualified_name()}: plant loop"
        st.hardware_id = "gimc_ros/plant_sim"
        if not self._thread.is_alive() and not self._stop.is_set():
            st.level, st.message = DiagnosticStatus.ERROR, "plant loop thread died (see the log)"
        elif d["contact"] != "none":
            st.level, st.message = DiagnosticStatus.WARN, f"ball on a stop ({d['contact']})"
        elif d["timeouts"] or d["late_ticks"]:
            st.level, st.message = DiagnosticStatus.OK, "running (some late ticks / timeouts)"
        else:
            st.level, st.message = DiagnosticStatus.OK, "running"
        st.values = [KeyValue(key=k, value=(f"{v:.6g}" if isinstance(v, float) else str(v)))
                     for k, v in d.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self.pub_diag.publish(arr)


def main(argv=None) -> int:
    sys.setswitchinterval(1e-4)  # hand the GIL over fast between the loop and executor threads
    argv, ours = parse_node_args(argv, "plant_sim_node", "maglev simulator node (1 kHz)")
    stop = init_rclpy(argv)
    try:
        node = PlantSimNode(duration_s=ours.duration, probe=ours.stats_out is not None)
    except Exception as e:  # noqa: BLE001 - bad parameter file etc.
        print(f"plant_sim_node: {e}", flush=True)
        rclpy.shutdown()
        return 2
    node.request_exit = stop.set
    # the executor thread (commands in) gets the same treatment as the loop thread
    return serve(node, ours, stop, node.rt_priority, probes=node.probes, on_stop=node.stop)

