"""The controller's share of a scenario file: its ``reference_m`` events, applied at the
measurement whose stamp is their plant time (``plant_clock`` gives sample 0's stamp)."""
from __future__ import annotations

from rclpy.parameter import Parameter

from gimc_ros.sim.schedule import NEVER, sample_of

TS_NS = 1_000_000


class ControllerScenario:
    """Mixed into :class:`controller_node.node.ControllerNode`. In real time a stall of the plant
    moves its stamps on by the skipped time (:class:`gimc_ros.sim.ticks.TickSchedule`); its
    ``plant_clock`` then shifts the schedule likewise, so an event lands on its sample unless it
    falls between the skip and the clock's arrival (tens of ms). Lockstep has no skips: exact."""

    _reflecting = False

    def _load_scenario(self, path: str) -> list:
        """``scenario_file``'s (t_s, reference_m) events; [] without a file. A bad file raises."""
        if not path:
            return []
        from gimc_ros.ros.scenario_file import load_scenario_file

        sc = load_scenario_file(path)
        events = [(t, float(v)) for t, v in sc.reference_events()]
        self.get_logger().info(f"scenario {sc.name!r} from {path}: {len(events)} reference events")
        return events

    def _schedule_reference(self, stamp0: int, shift_ns: int) -> None:
        """Executor side, on a new plant run's clock: the events' stamps from sample 0's, the
        stamps already ``shift_ns`` ahead of the samples (its stall skips so far)."""
        self._ref_next = NEVER  # first: the loop never reads a half-made schedule
        stamps = sorted(((stamp0 + sample_of(t) * TS_NS, i, v) for i, (t, v) in enumerate(self._ref_events)))
        self.reference_m = 0.0  # a (new) run of the file starts at X, as offline
        self._ref_stamps = [(s, v) for s, _, v in stamps]
        self._ref_i = 0
        self._stamp_shift_ns = shift_ns
        self._ref_next = self._ref_stamps[0][0]

    def _reference_due(self, sns: int) -> None:
        """Loop side, when a measurement's stamp reaches the next event (rare)."""
        st, i = self._ref_stamps, self._ref_i
        while i < len(st) and st[i][0] <= sns:
            self.reference_m = st[i][1]
            self._post_reference(st[i][1], sns)
            i += 1
        if self._ref_stamps is st:  # not rescheduled meanwhile by a new plant run
            self._ref_i = i
            self._ref_next = st[i][0] if i < len(st) else NEVER

    def _reflect_reference(self, value: float) -> None:
        """Executor side: the applied event shows in the parameter (not re-applied: a later
        event may already be in force)."""
        self._reflecting = True
        try:
            self.set_parameters([Parameter("reference_m", value=value)])
        finally:
            self._reflecting = False
