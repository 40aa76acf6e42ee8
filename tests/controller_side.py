"""The controller's executor-side plant_clock and scenario logic without a node or DDS, for the
offline tests of the reference schedule and the native op queue (test_plant_startup.py,
test_native.py)."""
from __future__ import annotations


class Ops:
    """The native loop's op queue, as the controller posts to it (groups in order)."""

    def __init__(self):
        self.groups = []

    def post(self, items):
        self.groups.append(list(items))


def controller_side(refs, native):
    """The controller's plant_clock and scenario logic without a node (executor side)."""
    from controller_node.native_path import ControllerNativePath
    from controller_node.node import ControllerNode
    from controller_node.plant_events import ControllerPlantEvents
    from controller_node.scenario import ControllerScenario

    class Side(ControllerPlantEvents, ControllerScenario, ControllerNativePath):
        def __init__(self):
            ControllerNode._init_state(self)  # the node's own fields, as at its construction
            self._ref_events, self.native = refs, native
            self.reference_m, self.posted, self.warnings = 0.0, [], []

        def get_logger(self):
            return self

        def warning(self, text):
            self.warnings.append(text)

        def _post_reference(self, value, sns):
            self.posted.append((value, sns))

    return Side()
