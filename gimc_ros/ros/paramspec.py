""":class:`ParamSpec`: one declared parameter, its range and its refusal text, without ROS.

The specs of both nodes (:mod:`gimc_ros.ros.specs`) are built from it, so the ranges can be read
and checked where no ROS runs (``gimc sim --scenario-file``, docs); rclpy's types are imported
only where a descriptor is built (:meth:`ParamSpec.descriptor`, in a node).
:mod:`gimc_ros.ros.params` re-exports it beside the validated node classes.
"""
from __future__ import annotations

import array
import math
from dataclasses import dataclass, field


@dataclass
class ParamSpec:
    """One declared parameter. ``kind``: 'float', 'int', 'str' or 'bool'. ``lo``/``hi`` give the
    FloatingPointRange/IntegerRange (closed); ``lo_open`` makes the lower bound exclusive (the
    descriptor's range then starts at the next double). ``choices`` for strings."""

    name: str
    default: object
    description: str
    kind: str = "float"
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple = ()
    unit: str = ""
    read_only: bool = False
    extra: list = field(default_factory=list)

    def descriptor(self):
        """The rcl_interfaces ParameterDescriptor (imports rclpy: only in a node)."""
        from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
        from rclpy.parameter import Parameter

        d = ParameterDescriptor(name=self.name, description=self.description, read_only=self.read_only)
        d.type = {"float": Parameter.Type.DOUBLE, "int": Parameter.Type.INTEGER,
                  "str": Parameter.Type.STRING, "bool": Parameter.Type.BOOL}[self.kind].value
        if self.kind == "float" and self.lo is not None:
            # an open lower bound is the next double above it: the closed range is then exact
            lo = math.nextafter(float(self.lo), math.inf) if self.lo_open else float(self.lo)
            d.floating_point_range = [FloatingPointRange(from_value=lo,
                                                         to_value=float(self.hi), step=0.0)]
        if self.kind == "int" and self.lo is not None:
            d.integer_range = [IntegerRange(from_value=int(self.lo), to_value=int(self.hi), step=1)]
        if self.choices:
            d.additional_constraints = "one of: " + ", ".join(self.choices)
        elif self.lo is not None:
            d.additional_constraints = self.allowed()
        return d

    def allowed(self) -> str:
        """What is accepted, in words: 'a finite float in (0, 0.01] m', 'an int in [0, 99]'."""
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.lo is None:
            return f"a {self.kind}"
        lb = "(" if self.lo_open else "["
        u = f" {self.unit}" if self.unit else ""
        if self.kind == "int":
            return f"an int in {lb}{int(self.lo)}, {int(self.hi)}]{u}"
        return f"a finite float in {lb}{self.lo:g}, {self.hi:g}]{u}"

    def check(self, value) -> str | None:
        """None if ``value`` (a Python value) is acceptable, else the reason for refusal."""
        if isinstance(value, array.array):  # rclpy's double/integer arrays: show them as lists
            value = value.tolist()
        bad = f"{self.name} = {value!r} refused: must be {self.allowed()}"
        if self.kind == "float":
            if isinstance(value, bool) or not isinstance(value, float):
                return bad + f" (got type {type(value).__name__})"
            if not math.isfinite(value):
                return bad
            if self.lo is not None:
                if value > self.hi or value < self.lo or (self.lo_open and value == self.lo):
                    return bad
            return None
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                return bad + f" (got type {type(value).__name__})"
            if self.lo is not None and not (self.lo <= value <= self.hi):
                return bad
            return None
        if self.kind == "str":
            if not isinstance(value, str):
                return bad + f" (got type {type(value).__name__})"
            if self.choices and value not in self.choices:
                return bad
            return None
        if self.kind == "bool":
            if not isinstance(value, bool):
                return bad + f" (got type {type(value).__name__})"
        return None
