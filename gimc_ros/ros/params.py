"""Validated parameters: :class:`ParamSpec` (one declared parameter, its range and its refusal
text) and :class:`ValidatedNode` (a Node whose parameters come from a list of specs).

The specs of both nodes are :mod:`gimc_ros.ros.specs`; the params files and
docs/parameters.md are generated from them (``gimc docs``) and checked by a test.
"""
from __future__ import annotations

import array
import math
from dataclasses import dataclass, field

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.lifecycle import LifecycleNode
from rclpy.node import Node
from rclpy.parameter import Parameter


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

    def descriptor(self) -> ParameterDescriptor:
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


class ValidatedMixin:
    """Parameters from :class:`ParamSpec` lists, for a Node or a LifecycleNode.

    Validation is one function (:meth:`_refusal`) used twice: in the on-set-parameters callback
    (the authoritative check), and first thing in ``set_parameters_atomically`` -- the method
    the standard SetParameters service calls -- so that wrong types, NaN and out-of-range values
    are refused with *our* reason (naming the value and the allowed range) instead of rclpy's
    descriptor messages. A refused request changes nothing.
    """

    def _declare_specs(self, specs: list[ParamSpec]) -> None:
        self._specs = {s.name: s for s in specs}
        for s in specs:
            self.declare_parameter(s.name, s.default, s.descriptor())
            v = self.get_parameter(s.name).value
            reason = s.check(v)
            if reason:  # a parameter file gave a bad value
                raise ValueError(f"{self.get_name()}: {reason}")
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _refusal(self, params) -> str | None:
        for p in params:
            s = self._specs.get(p.name)
            if s is None:
                continue  # rclpy's own parameters (use_sim_time ...)
            if s.read_only:
                return f"{p.name} is read-only (set it at start-up, e.g. in the params file)"
            if p.type_ == Parameter.Type.NOT_SET:
                return f"{p.name} cannot be unset: must be {s.allowed()}"
            reason = s.check(p.value)
            if reason:
                return reason
            reason = self._extra_check(p.name, p.value)
            if reason:
                return reason
        return None

    def _extra_check(self, name: str, value) -> str | None:
        return None

    def set_parameters_atomically(self, parameter_list):  # noqa: D102 (see class doc)
        reason = self._refusal(parameter_list)
        if reason:
            self.get_logger().warning(reason)
            return SetParametersResult(successful=False, reason=reason)
        return super().set_parameters_atomically(parameter_list)

    def _on_set_parameters(self, params) -> SetParametersResult:
        reason = self._refusal(params)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)


class ValidatedNode(ValidatedMixin, Node):
    """A plain Node with validated parameters (the plant)."""


class ValidatedLifecycleNode(ValidatedMixin, LifecycleNode):
    """A managed (lifecycle) node with validated parameters (the controller).

    A transition that does not start from the current state (``activate`` when unconfigured) is
    refused with a WARN naming both; rclpy 7.1.6 raises out of the ChangeState service instead,
    which leaves the client without an answer and stops the node's executor."""

    def _LifecycleNodeMixin__change_state(self, transition_id: int):
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        from rclpy.lifecycle import TransitionCallbackReturn

        try:
            return LifecycleNode._LifecycleNodeMixin__change_state(self, transition_id)
        except _rclpy.RCLError:
            self.get_logger().warning(f"lifecycle transition {transition_id} refused: not allowed from state "
                                      f"{self._state_machine.current_state[1]!r}")
            return TransitionCallbackReturn.FAILURE
