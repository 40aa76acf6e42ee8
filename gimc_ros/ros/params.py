"""Validated parameters: :class:`ParamSpec` (one declared parameter, its range and its refusal
text; ROS-free, :mod:`gimc_ros.ros.paramspec`, re-exported here) and :class:`ValidatedNode` (a
Node whose parameters come from a list of specs).

The specs of both nodes are :mod:`gimc_ros.ros.specs`; the params files and
docs/parameters.md are generated from them (``gimc docs``) and checked by a test.
"""
from __future__ import annotations

from rcl_interfaces.msg import SetParametersResult
from rclpy.lifecycle import LifecycleNode
from rclpy.node import Node
from rclpy.parameter import Parameter

from .paramspec import ParamSpec

__all__ = ["ParamSpec", "ValidatedMixin", "ValidatedNode", "ValidatedLifecycleNode"]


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
