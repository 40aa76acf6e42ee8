"""controller: one GIMC step (K0 + Q + detector H + switch, :class:`gimc_ros.stepper.GimcStepper`)
per gap measurement, run in the subscription callback as soon as the measurement arrives.

Topics (relative names except /diagnostics):

=====================  ===============================  =========================================
``gap``                sensor_msgs/msg/Range            sub (best effort, keeps 10: LOOP_READER_QOS)
``coil_current``       sensor_msgs/msg/JointState       pub (best effort, depth 1): name ['coil'],
                                                        effort [absolute current, A], stamp =
                                                        the measurement's stamp, echoed
``residual``           std_msgs/msg/Float64             pub (best effort, depth 1): r = H f (m)
``residual_f``         std_msgs/msg/Float64             pub (best effort, depth 1): f (m)
``switch_state``       std_msgs/msg/Bool                pub (best effort, depth 1): switch on
``active_controller``  std_msgs/msg/String              pub on change (reliable, transient local):
                                                        'K0', 'K', 'K0->K' / 'K->K0' while q's
                                                        gain ramps, 'SAFE' (lost peer: coil off)
``/diagnostics``       diagnostic_msgs/DiagnosticArray  pub ~1 Hz: rate, latency (stamp -> receive,
                                                        same host clock), missed samples (stamp
                                                        gaps > 1.5 Ts), bad measurements,
                                                        saturations, step time p50/p99, stale /
                                                        lost-peer state; an extra one at once
                                                        when measurements go stale or return
=====================  ===============================  =========================================

The hot path (``_on_gap``) allocates nothing it can avoid: the messages are preallocated and
reused, statistics go to preallocated ring buffers and are reduced by the diagnostics timer.

Parameters (validated; a refusal names the value and the allowed range): ``threshold``
(0, 1e-2] m (default: the calibrated J_th, :func:`gimc_ros.design.load_threshold`), ``mode``
'auto'|'k0'|'k', ``reference_m`` [-2e-3, 3e-3] m (set-point as an offset from X = 5 mm,
positive = bigger gap), ``rule`` (switch rule, :data:`gimc_ros.detector.SWITCH_RULES`),
``ramp_s`` [0, 10] s, ``switch_init`` 'bumpless'|'k_reset'|'q_reset'|'running'; read-only
``stale_after_s`` [0.002, 0.5] s and ``lost_peer_timeout_s`` [0.002, 1] s (no measurement this
long: stale, reported; then lost peer, coil off; stale must be the shorter), ``rt_priority``,
``diagnostics_period_s``. Service ``~/reset`` (std_srvs/Trigger)
zeroes the controller states and re-arms the switch.
"""
from __future__ import annotations

import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState, Range
from std_msgs.msg import Bool, Float64, String
from std_srvs.srv import Trigger

from gimc_ros.control.design import GimcDesign, load_threshold
from gimc_ros.control.plant import TS_S
from gimc_ros.control.stepper import GimcStepper
from gimc_ros.ros.params import ValidatedNode
from gimc_ros.ros.process import RunProbe, init_rclpy, parse_node_args, serve
from gimc_ros.ros.qos import DIAG_QOS, EVENTS_QOS, LOOP_READER_QOS, SENSOR_QOS, STATE_QOS
from gimc_ros.ros.specs import controller_specs
from gimc_ros.sim.realtime import percentiles_us

TS_NS = int(round(TS_S * 1e9))

RING = 4096
MISSED_GAP_NS = TS_NS * 3 // 2


class ControllerNode(ValidatedNode):
    def __init__(self, design: GimcDesign | None = None, probe: bool = False, **kw):
        super().__init__("controller", **kw)
        #: --stats-out: compute time of every step, ns (10 min at 1 kHz preallocated)
        self.probe_step = RunProbe(600_000) if probe else None
        self.probe_rx = RunProbe(600_000) if probe else None  # measurement stamp -> receive, ns
        self._declare_specs(controller_specs(load_threshold()))
        gp = self.get_parameter
        self.design = design or GimcDesign.build()
        self.stepper = GimcStepper(self.design, gp("threshold").value, mode=gp("mode").value,
                                   rule=gp("rule").value, ramp_s=gp("ramp_s").value,
                                   switch_init=gp("switch_init").value)
        self.reference_m = gp("reference_m").value
        self.add_post_set_parameters_callback(self._post_set)

        # statistics (hot path writes, timer reads: same executor thread, no lock needed)
        self.received = 0  # measurements received = answered (the four topics, one message each)
        self.missed = 0
        self.out_of_order = 0
        self.switches = 0
        self.last_switch_stamp_ns = 0  # stamp of the measurement at which the switch last changed
        self._last_stamp = 0
        self._lat = [0] * RING  # stamp -> receive, ns
        self._step = [0] * RING  # GIMC step, ns
        self._cb = [0] * RING  # whole callback up to the command publish, ns
        self._seen = 0
        self._last_diag_t = time.monotonic_ns()
        self._switch_on = False
        self._active = None
        self._bad_seen = 0

        self.pub_cmd = self.create_publisher(JointState, "coil_current", SENSOR_QOS)
        self.pub_r = self.create_publisher(Float64, "residual", SENSOR_QOS)
        self.pub_f = self.create_publisher(Float64, "residual_f", SENSOR_QOS)
        self.pub_sw = self.create_publisher(Bool, "switch_state", SENSOR_QOS)
        self.pub_active = self.create_publisher(String, "active_controller", STATE_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", DIAG_QOS)
        self.create_subscription(Range, "gap", self._on_gap, LOOP_READER_QOS)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_timer(gp("diagnostics_period_s").value, self._publish_diagnostics)
        # measurement watchdog, off the hot path, checked every half stale time: stale after
        # stale_after_s (noticed, reported), lost peer after lost_peer_timeout_s (safe state)
        stale_s, lost_s = gp("stale_after_s").value, gp("lost_peer_timeout_s").value
        if not stale_s < lost_s:
            raise ValueError(f"stale_after_s = {stale_s!r} must be below lost_peer_timeout_s = {lost_s!r}")
        self.stale_ns = int(stale_s * 1e9)
        self.lost_timeout_ns = int(lost_s * 1e9)
        self.stale = False
        self._report_back = False
        self.stale_events = 0
        self.lost = False
        self.lost_events = 0
        self._last_rx_mono = 0
        self.create_timer(stale_s / 2, self._watchdog)
        self.plant_lockstep = False
        self.create_subscription(String, "events", self._on_plant_event, EVENTS_QOS)
        off = JointState()
        off.name = ["coil"]
        off.effort = [float(self.design.params.current_min_A)]
        self._cmd_off = off

        c = JointState()
        c.name = ["coil"]
        c.effort = [self.stepper.result.current_A]
        self._cmd = c
        self._r, self._f, self._sw = Float64(), Float64(), Bool()
        self._publish_active(force=True)
        self.get_logger().info(
            f"controller: threshold={self.stepper.threshold:.3e} m, mode={self.stepper.mode}, "
            f"rule={self.stepper.switch.rule}, ramp_s={self.stepper.ramp_s}, "
            f"switch_init={self.stepper.switch_init}")

    # ---------------------------------------------------------------- parameters
    def _post_set(self, params) -> None:
        st = self.stepper
        for p in params:
            n, v = p.name, p.value
            if n == "threshold":
                st.threshold = v
            elif n == "mode":
                st.set_mode(v)
            elif n == "reference_m":
                self.reference_m = v
            elif n == "rule":
                st.set_rule(v)
            elif n == "switch_init":
                st.switch_init = v
            elif n == "ramp_s":
                st.ramp_s = v
            else:
                continue
            self.get_logger().info(f"{n} -> {v!r} from sample {st.k} (t = {st.k * st.dt:.4f} s)")

    def _on_reset(self, request, response):
        self.stepper.reset()
        self._switch_on = False
        self._publish_active()
        response.success = True
        response.message = "controller states zeroed, switch re-armed"
        return response

    def _publish_active(self, force: bool = False) -> None:
        g = self.stepper.q_gain
        if g <= 0.0:
            name = "K0"
        elif g >= 1.0:
            name = "K"
        else:
            name = "K0->K" if self._switch_on else "K->K0"
        if force or name != self._active:
            self._active = name
            self.pub_active.publish(String(data=name))

    # ---------------------------------------------------------------- hot path
    def _on_plant_event(self, msg: String) -> None:
        # the plant's latched 'start' event says how it keeps time: in lockstep the pace of the
        # measurements is the machine's, not the wall clock's, so silence is not a lost peer
        if '"start"' in msg.data:
            self.plant_lockstep = '"lockstep"' in msg.data

    def _watchdog(self) -> None:
        if self._report_back:  # measurements returned after a stale period: OK again at once
            self._report_back = False
            self._publish_diagnostics(event=True)
        if self.lost or not self._last_rx_mono or self.plant_lockstep:
            return
        quiet = time.monotonic_ns() - self._last_rx_mono
        if not self.stale and quiet > self.stale_ns:
            # noticed: nothing to command without a measurement (the plant holds the last
            # current); reported at once, not at the next diagnostics period
            self.stale = True
            self.stale_events += 1
            self.get_logger().warning(f"no measurement for {quiet * 1e-6:.1f} ms: measurements stale "
                                      f"(coil off after {self.lost_timeout_ns * 1e-6:.0f} ms)",
                                      throttle_duration_sec=5.0)
            self._publish_diagnostics(event=True)
        if quiet > self.lost_timeout_ns:
            # safe state: coil off (the ball drops onto its support, harmless), nothing integrates
            self.lost = True
            self.lost_events += 1
            off = self._cmd_off
            off.header.stamp = self.get_clock().now().to_msg()  # answers no sample
            self.pub_cmd.publish(off)
            self._active = "SAFE"
            self.pub_active.publish(String(data="SAFE"))
            self.get_logger().error(f"no measurement for {quiet * 1e-6:.1f} ms: lost peer, coil off")

    def _recover(self) -> None:
        self.lost = False
        self.stepper.reset()  # fresh states: no integrator kick from before the outage
        self._switch_on = False
        self._last_stamp = 0
        self.get_logger().warning("measurements are back: controller states re-initialised")

    def _on_gap(self, msg: Range) -> None:
        t_rx = time.time_ns()
        p0 = time.perf_counter_ns()
        self._last_rx_mono = time.monotonic_ns()
        if self.stale:
            self.stale = False  # a gap shorter than the lost-peer timeout: the loop just goes on
            if self.lost:
                self._recover()
            self._report_back = True  # the watchdog publishes the status, off the hot path
        st = msg.header.stamp
        sns = st.sec * 1_000_000_000 + st.nanosec
        res = self.stepper.step(msg.range, self.reference_m)
        p1 = time.perf_counter_ns()
        cmd = self._cmd
        cmd.header.stamp = st
        cmd.effort[0] = res.current_A
        self.pub_cmd.publish(cmd)
        p2 = time.perf_counter_ns()
        self._r.data = res.residual_r
        self.pub_r.publish(self._r)
        self._f.data = res.residual_f
        self.pub_f.publish(self._f)
        on = res.switch_on
        self._sw.data = on
        self.pub_sw.publish(self._sw)
        if on != self._switch_on:
            self._switch_on = on
            self.switches += 1
            self.last_switch_stamp_ns = sns
        g = self.stepper.q_gain
        if (g <= 0.0 and self._active != "K0") or (g >= 1.0 and self._active != "K") or 0.0 < g < 1.0:
            self._publish_active()
        # statistics
        last = self._last_stamp
        if last:
            d = sns - last
            if d > MISSED_GAP_NS:
                self.missed += (d + TS_NS // 2) // TS_NS - 1
            elif d <= 0:
                self.out_of_order += 1
        if sns > last:
            self._last_stamp = sns
        i = self.received % RING
        self._lat[i] = t_rx - sns
        self._step[i] = p1 - p0
        self._cb[i] = p2 - p0
        if self.probe_step is not None:
            self.probe_step.put(self.received, p1 - p0)
            self.probe_rx.put(self.received, t_rx - sns)
        self.received += 1

    # ---------------------------------------------------------------- diagnostics
    def stats(self) -> dict:
        now = time.monotonic_ns()
        n_new = self.received - self._seen
        self._seen = self.received
        dt = (now - self._last_diag_t) * 1e-9
        self._last_diag_t = now
        n = min(n_new, RING)
        idx = [(self.received - 1 - j) % RING for j in range(n)]
        lat = percentiles_us([self._lat[i] for i in idx])
        stp = percentiles_us([self._step[i] for i in idx])
        cb = percentiles_us([self._cb[i] for i in idx])
        st = self.stepper
        return {
            "rate_hz": n_new / dt if dt > 0 else 0.0,
            "received": self.received,
            "published": self.received,
            "missed_samples": self.missed,
            "out_of_order": self.out_of_order,
            "bad_measurements": st.bad_measurements,
            "saturated": st.saturated,
            "latency_p50_us": lat["p50"], "latency_p99_us": lat["p99"], "latency_max_us": lat["max"],
            "step_p50_us": stp["p50"], "step_p99_us": stp["p99"], "step_max_us": stp["max"],
            "to_publish_p50_us": cb["p50"], "to_publish_p99_us": cb["p99"],
            "switch_on": self._switch_on, "switches": self.switches,
            "last_switch_stamp_ns": self.last_switch_stamp_ns, "q_gain": st.q_gain,
            "active_controller": self._active, "mode": st.mode, "rule": st.switch.rule,
            "threshold": st.threshold, "reference_m": self.reference_m,
            "stale": self.stale, "stale_events": self.stale_events,
            "lost_peer": self.lost, "lost_peer_events": self.lost_events,
        }

    def probes(self) -> dict:
        """The whole run's probes, for ``--stats-out`` (gimc bench)."""
        return {"step_ns": self.probe_step.tolist() if self.probe_step else [],
                "rx_latency_ns": self.probe_rx.tolist() if self.probe_rx else [],
                "answered": self.received, "missed_samples": self.missed,
                "published": self.received, "safe_commands": self.lost_events,
                "bad_measurements": self.stepper.bad_measurements}

    def _publish_diagnostics(self, event: bool = False) -> None:
        """The 1 Hz status; ``event``: an extra one on a stale / back transition, which leaves
        the bad-measurement WARN to the next periodic status."""
        d = self.stats()
        s = DiagnosticStatus()
        s.name = f"{self.get_fully_qualified_name()}: control loop"
        s.hardware_id = "gimc_ros/controller"
        if self.lost:
            s.level, s.message = DiagnosticStatus.ERROR, "lost peer: no measurements, coil off (safe state)"
        elif self.stale:
            s.level, s.message = DiagnosticStatus.ERROR, (
                f"measurements stale: none for > {self.stale_ns * 1e-6:.0f} ms, coil off at "
                f"{self.lost_timeout_ns * 1e-6:.0f} ms")
        elif d["received"] == 0:
            s.level, s.message = DiagnosticStatus.WARN, "no measurement received yet"
        elif d["bad_measurements"] > self._bad_seen:
            s.level, s.message = DiagnosticStatus.WARN, "bad measurements (NaN/inf/out of range) held"
        elif d["rate_hz"] == 0.0:
            s.level, s.message = DiagnosticStatus.STALE, "no measurement in the last period"
        else:
            s.level, s.message = DiagnosticStatus.OK, f"{d['active_controller']} active"
        s.values = [KeyValue(key=k, value=(f"{v:.6g}" if isinstance(v, float) else str(v)))
                    for k, v in d.items()]
        if not event:
            self._bad_seen = d["bad_measurements"]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [s]
        self.pub_diag.publish(arr)


def main(argv=None) -> int:
    argv, ours = parse_node_args(argv, "controller_node", "GIMC controller node (one step per sample)")
    stop = init_rclpy(argv)
    try:
        node = ControllerNode(probe=ours.stats_out is not None)
    except Exception as e:  # noqa: BLE001 - bad parameter file etc.
        print(f"controller_node: {e}", flush=True)
        rclpy.shutdown()
        return 2
    return serve(node, ours, stop, node.get_parameter("rt_priority").value, probes=node.probes)

