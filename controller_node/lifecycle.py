"""The controller's lifecycle transitions (a managed node, like ros2_control's controllers)."""
from __future__ import annotations

import time

from rclpy.lifecycle import State, TransitionCallbackReturn

from gimc_ros.control.design import GimcDesign
from gimc_ros.control.plant import NOMINAL
from gimc_ros.control.stepper import GimcStepper

NS = 1_000_000_000


class ControllerLifecycle:
    """Mixed into :class:`controller_node.node.ControllerNode` (executor side)."""

    _in_step = False  #: hot_path python: the loop thread is inside a sample (it may publish its command)

    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Build and check the design and the stepper from the current parameters."""
        try:
            self.design = self._design_given or GimcDesign.build()
            g = lambda n: self.get_parameter(n).value
            self.stepper = GimcStepper(self.design, g("threshold"), mode=g("mode"), rule=g("rule"),
                                       ramp_s=g("ramp_s"), switch_init=g("switch_init"), detector=g("detector"),
                                       energy_threshold=g("energy_threshold"), persistent_threshold=g("persistent_threshold"),
                                       evidence_hold_s=g("evidence_hold_s"))
        except Exception as e:  # noqa: BLE001 - a bad artefact: refuse the transition, say why
            self.get_logger().error(f"configure failed: {e!r}")
            self.design = self.stepper = None
            return TransitionCallbackReturn.FAILURE
        st = self.stepper
        if self.native is not None:
            self.native.load_stepper(st)  # not commanding: the loop reads none of it meanwhile
        self.get_logger().info(f"configured: threshold={st.threshold:.3e} m, mode={st.mode}, rule={st.switch.rule}, "
                               f"ramp_s={st.ramp_s}, switch_init={st.switch_init}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Start commanding, from zero states and a re-armed switch (and the plant's clock, if any)."""
        self._apply_waiting_clock()
        self.stepper.reset()
        self._switch_on = False
        self._last_stamp = 0
        self.stale = self.lost = False
        self._last_rx_mono = 0
        self._active = None
        self._publish_active("K0")
        self._commanding = True
        if self.native is not None:
            self._native_post(("activate", 0, 0))  # fresh states there too, then commanding
        self.get_logger().info("activated: commanding the coil")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop commanding; the coil goes to its safe state (off)."""
        self._commanding = False
        self._coil_off()
        self.get_logger().info("deactivated: coil off (safe state), not commanding")
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        if self.native is not None:
            self.native.lib.gh_unload(self.native.h)
        self.design = self.stepper = None
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        if self._commanding:
            self._commanding = False
            self._coil_off()
        return TransitionCallbackReturn.SUCCESS

    def _coil_off(self) -> None:
        if self.native is not None:  # the loop owns the command publisher: it stops, then turns the coil off
            self._native_post(("commanding", 0, 0), ("coil_off", 0, 0))
        else:  # the loop thread may be inside a sample: its command goes out before the coil-off
            end = time.monotonic() + 0.1
            while self._in_step and time.monotonic() < end:
                time.sleep(0.0002)
            s, ns = divmod(time.time_ns(), NS)  # answers no sample
            self.pub_cmd.publish(self._cmd_buf.pack(s, ns, float(NOMINAL.current_min_A)))
        self._active = None
        self._publish_active("SAFE")
