"""Scenario files checked against the nodes' own parameter ranges: what ``gimc sim
--scenario-file`` and the nodes' ``scenario_file`` parameter load (docs/scenario-files.md).

The format is :mod:`gimc_ros.sim.scenario_file` (no ROS); the ranges of ``plant:`` and of the
events are those of :func:`~gimc_ros.ros.specs.plant_specs` and
:func:`~gimc_ros.ros.specs.controller_specs` (``reference_m``), the one source of truth. No rclpy
is imported: :class:`~gimc_ros.ros.paramspec.ParamSpec` is ROS-free.
"""
from __future__ import annotations

from ..control.design import load_threshold
from ..sim.scenario_file import (
    EVENT_PARAMS,
    PLANT_PARAMS,
    REFERENCE,
    ScenarioFile,
    ScenarioFileError,
    dump_scenario,
    parse_scenario,
    read_scenario,
)
from .paramspec import ParamSpec
from .specs import controller_specs, plant_specs

__all__ = ["EVENT_PARAMS", "PLANT_PARAMS", "REFERENCE", "ScenarioFile", "ScenarioFileError", "dump_scenario",
           "load_scenario_file", "parse_scenario_file", "scenario_specs"]


def scenario_specs() -> dict[str, ParamSpec]:
    """name -> spec of what a scenario file may set: the plant's runtime parameters and its
    ``seed`` (plant_specs) and the controller's ``reference_m`` (controller_specs)."""
    specs = {s.name: s for s in plant_specs() if s.name in PLANT_PARAMS + ("seed",)}
    specs[REFERENCE] = next(s for s in controller_specs(load_threshold()) if s.name == REFERENCE)
    return specs


def load_scenario_file(path) -> ScenarioFile:
    """Read and validate a scenario file; a bad one raises :class:`ScenarioFileError`."""
    return read_scenario(path, specs=scenario_specs())


def parse_scenario_file(text: str, source: str = "<scenario>") -> ScenarioFile:
    """As :func:`load_scenario_file`, from the YAML text."""
    return parse_scenario(text, source, specs=scenario_specs())
