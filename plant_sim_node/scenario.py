"""The plant's share of a scenario file: its ``plant:`` values as this node's parameters at start,
its plant events as a :class:`~gimc_ros.sim.schedule.Schedule` the loop applies at their samples
(the controller takes the ``reference_m`` events: :mod:`controller_node.scenario`)."""
from __future__ import annotations

from rclpy.parameter import Parameter

from gimc_ros.sim.schedule import Schedule


class PlantScenario:
    """Mixed into :class:`plant_sim_node.node.PlantSimNode`."""

    _reflecting = False

    def _load_scenario(self) -> Schedule:
        """``scenario_file``: its ``plant:`` values become this node's parameters now, its plant
        events a :class:`Schedule` the loop applies at their samples (the controller takes the
        ``reference_m`` events). A bad file raises, naming the field."""
        path = self.get_parameter("scenario_file").value
        self._reflecting = False
        if not path:
            return Schedule([])
        from gimc_ros.ros.scenario_file import load_scenario_file

        rate = self.get_parameter("rate_hz").value
        if rate != 1000.0:  # the controller places its reference events on 1 ms stamps
            raise ValueError(f"scenario_file needs rate_hz = 1000.0 (got {rate!r}): events are placed at 1 ms samples")

        sc = load_scenario_file(path)
        for name, value in sc.plant.items():
            r = self.set_parameters([Parameter(name, value=float(value))])[0]
            if not r.successful:
                raise ValueError(f"{path}: plant.{name}: {r.reason}")
        sched = Schedule([(t, n, float(v)) for t, n, v in sc.plant_events()])
        self.get_logger().info(f"scenario {sc.name!r} from {path}: {len(sched)} plant events")
        return sched

    def _reflect(self, name: str, value: float) -> None:
        """Executor side: a scheduled change the loop applied shows in the parameter too."""
        self._reflecting = True
        try:
            self.set_parameters([Parameter(name, value=value)])
        finally:
            self._reflecting = False
