"""The plant's ``events`` as the controller reads them (executor side): how the plant keeps time
(start), and when the loop itself was late (stall, late_command): evidence holds for the loop."""
from __future__ import annotations

import json

from std_msgs.msg import String

from gimc_ros.control.plant import TS_S


class ControllerPlantEvents:
    """Mixed into :class:`controller_node.node.ControllerNode`."""

    def _on_plant_event(self, msg: String) -> None:
        # the plant's latched 'start' event says how it keeps time: in lockstep the pace of the
        # measurements is the machine's, not the wall clock's, so silence is not a lost peer
        nat = self.native
        if '"start"' in msg.data:
            self.plant_lockstep = '"lockstep"' in msg.data
            if nat is not None:
                self._native_post(("lockstep", float(self.plant_lockstep), 0))
            if self._ref_events:
                self._schedule_reference(msg.data)
                if nat is not None:
                    self._native_schedule()
        elif '"stall"' in msg.data:  # the plant's own process stalled: the next samples are suspect
            try:
                skipped_s = float(json.loads(msg.data)["skipped_s"])
                n, shift = max(1, int(round(skipped_s / TS_S))), int(round(skipped_s * 1e9))
            except (ValueError, KeyError, TypeError):
                n, shift = 1, 0
            self._plant_stall_n = max(self._plant_stall_n, n)
            self._stamp_shift_ns += shift
            if nat is not None:
                self._native_post(("hold", 0, n), ("shift", 0, shift))
        elif '"late_command"' in msg.data:  # a command reached the plant late: its transient is not evidence
            try:
                n = max(1, int(float(json.loads(msg.data)["late_s"]) / TS_S))
            except (ValueError, KeyError, TypeError):
                n = 1
            self._plant_stall_n = max(self._plant_stall_n, n)
            if nat is not None:
                self._native_post(("hold", 0, n))
