"""What the plant tells the controller besides its measurements (executor side): how it keeps
time (``plant_clock``: timing, sample 0's stamp, its stall skips so far), and when the loop itself
was late (``events``: stall, late_command): evidence holds for the loop."""
from __future__ import annotations

import json

from std_msgs.msg import String

from gimc_ros.control.plant import TS_S
from gimc_ros.ros import plant_clock


class ControllerPlantEvents:
    """Mixed into :class:`controller_node.node.ControllerNode`."""

    _clock_stamp0_ns = None  #: sample 0's stamp of the plant run the reference schedule is for

    def _on_plant_clock(self, msg: String) -> None:
        """Executor side: latched (depth 1), so a controller that joins late, or a plant that
        restarts, gives the current clock. In lockstep the pace of the measurements is the
        machine's, not the wall clock's, so silence is not a lost peer. ``_stamp_shift_ns`` is
        the clock's ``skipped_ns``: the stamps moved on by it, the samples did not."""
        try:
            clock = plant_clock.parse(msg.data)
        except ValueError as e:
            self.get_logger().warning(f"ignored: {e}")
            return
        skipped = clock.skipped_ns
        if clock.stamp0_ns != self._clock_stamp0_ns:  # a new plant run: its schedule from its sample 0
            self._clock_stamp0_ns = clock.stamp0_ns
            self.plant_lockstep = clock.lockstep
            ops = [("lockstep", float(clock.lockstep), 0)]
            if self._ref_events:  # the shift in before the schedule goes live, in one group for C
                self._schedule_reference(clock.stamp0_ns, skipped)
                ops += self._native_schedule_ops() + [("shift", 0, skipped)]
            else:
                self._stamp_shift_ns = skipped
            if self.native is not None:
                self._native_post(*ops)
        elif skipped != self._stamp_shift_ns:  # a stall skip of this run
            shift, self._stamp_shift_ns = skipped - self._stamp_shift_ns, skipped
            if self.native is not None:
                self._native_post(("shift", 0, shift))

    def _apply_waiting_clock(self) -> None:
        """Executor side, on activate, before the loop commands: a plant_clock already in the
        reader applied now (taken as the executor takes it). Autostart activates before the
        executor spins: a lockstep run's first ~190 samples once went out without the clock, its
        reference step that late (hog run 3 on 6d9610d)."""
        sub = self._clock_sub
        with sub.handle:
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
        if taken is not None:
            self._on_plant_clock(taken[0])

    def _on_plant_event(self, msg: String) -> None:
        """Executor side: an evidence hold of the samples the loop itself made suspect."""
        if '"stall"' in msg.data:  # the plant's own process stalled: the skipped samples, rounded
            key, samples = "skipped_s", round
        elif '"late_command"' in msg.data:  # a command reached the plant late: its transient is not evidence
            key, samples = "late_s", int
        else:
            return
        try:
            n = max(1, int(samples(float(json.loads(msg.data)[key]) / TS_S)))
        except (ValueError, KeyError, TypeError):
            n = 1
        self._plant_stall_n = max(self._plant_stall_n, n)
        if self.native is not None:
            self._native_post(("hold", 0, n))
