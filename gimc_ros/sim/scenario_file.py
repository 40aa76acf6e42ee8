"""Scenario files: a case of one's own in YAML, without Python (docs/scenario-files.md).

This module is the format without ROS: parse (``yaml.safe_load``), validate, convert to a
:class:`~gimc_ros.sim.closedloop.Scenario`, dump. The parameter ranges are the nodes' own
(:func:`gimc_ros.ros.specs.plant_specs`, ``controller_specs``), which this layer may not import:
they come in as ``specs`` (name -> ParamSpec). What the command line and the nodes call is
:func:`gimc_ros.ros.scenario_file.load_scenario_file`, which passes them; ``specs=None`` checks
everything but those ranges (the shipped files of :mod:`gimc_ros.experiments.scenarios`, which a
test loads with the ranges).

Every refusal is a :class:`ScenarioFileError` naming the file, the line, the field, the value and
what is allowed.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ..control.plant import TS_S
from .closedloop import CONTROLLERS, METRIC_KEYS, Scenario

SCHEMA_VERSION = 1
#: plant_sim_node's runtime parameters a scenario may set (``plant:``) or change (events)
PLANT_PARAMS = ("mass_kg", "delay_s", "noise_std_m", "force_disturbance_N", "sensor_gain", "sensor_bias_m",
                "coil_gain")
REFERENCE = "reference_m"  #: the controller's set-point (offset from X), the one controller event
EVENT_PARAMS = PLANT_PARAMS + (REFERENCE,)
CONTROLLER_NAMES = CONTROLLERS + ("GIMC_legacy",)  #: what closedloop.make_controller builds
KEYS = ("version", "name", "description", "duration_s", "window_start_s", "plant", "events", "latency_s",
        "noise_std_m", "seeds", "controllers", "metrics")
REQUIRED = ("version", "name", "duration_s")
MAX_DURATION_S = 600.0
MAX_LATENCY_S = 0.01  #: as ``gimc sim --latency``
MAX_EVENTS = 10_000
MAX_SEEDS = 100
DEFAULT_NOISE_STD_M = 2e-6  #: simulate()'s and plant_sim_node's default (tested)
DEFAULT_SEEDS = (1,)
NAME_RE = re.compile(r"[a-z0-9_]+\Z")
#: PyYAML reads 2e-6 (no dot) as a string: number fields take such strings too
_NUMBER_RE = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\Z")


class ScenarioFileError(ValueError):
    """A scenario file refused: the message names the file, line, field, value and what is allowed."""


@dataclass(frozen=True)
class ScenarioFile:
    """One validated scenario file. ``plant``: parameters at t = 0 (the top-level
    ``noise_std_m`` is folded in); ``events``: (t_s, name, value) in time order, equal times in
    the file's order."""

    name: str
    description: str
    duration_s: float
    window_start_s: float = 0.0
    plant: dict = field(default_factory=dict)
    events: tuple = ()
    latency_s: float = 0.0
    seeds: tuple = DEFAULT_SEEDS
    controllers: tuple = CONTROLLERS
    metrics: tuple = METRIC_KEYS
    version: int = SCHEMA_VERSION

    @property
    def noise_std_m(self) -> float:
        return self.plant.get("noise_std_m", DEFAULT_NOISE_STD_M)

    def timed_events(self) -> tuple:
        """Every event as (t_s, name, value), in time order (equal times: the file's order)."""
        return self.events

    def plant_events(self) -> list:
        """The plant's events (t_s, name, value): plant_sim_node applies them at their samples."""
        return [e for e in self.events if e[1] != REFERENCE]

    def reference_events(self) -> list:
        """The controller's events (t_s, reference_m)."""
        return [(t, v) for t, n, v in self.events if n == REFERENCE]

    def to_scenario(self) -> Scenario:
        """The :class:`Scenario` :func:`~gimc_ros.sim.closedloop.simulate` runs; the noise at t = 0,
        the seeds and the latency are simulate's arguments (:attr:`noise_std_m`, :attr:`seeds`,
        :attr:`latency_s`)."""
        plant = {k: v for k, v in self.plant.items() if k != "noise_std_m"}
        return Scenario(self.name, self.description, self.duration_s, None, self.plant_events(),
                        self.window_start_s, tuple(self.controllers), self.reference_events(), plant)

    def to_dict(self) -> dict:
        """The file's content, every field explicit (what :func:`dump_scenario` writes)."""
        d = {"version": self.version, "name": self.name, "description": self.description,
             "duration_s": self.duration_s, "window_start_s": self.window_start_s}
        if self.plant:
            d["plant"] = dict(self.plant)
        d["events"] = [{"t_s": t, n: v} for t, n, v in self.events]
        d.update(latency_s=self.latency_s, seeds=list(self.seeds), controllers=list(self.controllers),
                 metrics=list(self.metrics))
        return d


def dump_scenario(sf: ScenarioFile) -> str:
    """YAML text that :func:`parse_scenario` reads back into an equal :class:`ScenarioFile`."""
    return yaml.safe_dump(sf.to_dict(), sort_keys=False, default_flow_style=None, width=120)


def read_scenario(path, *, specs) -> ScenarioFile:
    """Read and validate the file at ``path`` (``specs``: see the module doc)."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ScenarioFileError(f"{p}: does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioFileError(f"{p}: cannot be read ({e})") from None
    return parse_scenario(text, str(p), specs=specs)


def parse_scenario(text: str, source: str = "<scenario>", *, specs) -> ScenarioFile:
    """Validate the YAML ``text`` of a scenario file; ``source`` names it in the messages."""
    try:
        data = yaml.safe_load(text)
        lines = _line_map(yaml.compose(text, Loader=yaml.SafeLoader), source)
    except yaml.YAMLError as e:
        mark, cmark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None), getattr(e, "context_mark", None)
        where = f"{source}:{min(mark.line + 1, max(1, len(text.splitlines())))}" if mark is not None else source
        ctx = getattr(e, "context", None)
        if ctx and cmark is not None and cmark is not mark:
            ctx += f" (line {cmark.line + 1})"
        what = ", ".join(x for x in (ctx, getattr(e, "problem", None)) if x) or str(e)
        raise ScenarioFileError(f"{where}: YAML syntax error: {what}") from None
    return _Checker(source, lines, specs).scenario(data)


def _line_map(node, source: str) -> dict:
    """(path) -> line of each key and list item; duplicate keys refused."""
    out = {}

    def walk(n, path):
        if isinstance(n, yaml.MappingNode):
            for k, v in n.value:
                p = path + (k.value,)
                if p in out:
                    raise ScenarioFileError(f"{source}:{k.start_mark.line + 1}: {_field(p)}: duplicate key "
                                            f"{k.value!r} (first at line {out[p]})")
                out[p] = k.start_mark.line + 1
                walk(v, p)
        elif isinstance(n, yaml.SequenceNode):
            for i, v in enumerate(n.value):
                out[path + (i,)] = v.start_mark.line + 1
                walk(v, path + (i,))

    if node is not None:
        walk(node, ())
    return out


def _field(path) -> str:
    s = ""
    for p in path:
        s += f"[{p}]" if isinstance(p, int) else (f".{p}" if s else str(p))
    return s


class _Checker:
    def __init__(self, source: str, lines: dict, specs):
        self.source, self.lines, self.specs = source, lines, specs

    def fail(self, path, msg: str, prefix: bool = True):
        """Raise: 'FILE:LINE: FIELD: msg' (the line of the field, or of the nearest enclosing one)."""
        p = tuple(path)
        while p and p not in self.lines:
            p = p[:-1]
        where = f"{self.source}:{self.lines[p]}" if p else self.source
        raise ScenarioFileError(f"{where}: {_field(path) + ': ' if path and prefix else ''}{msg}")

    def refuse(self, path, value, what: str, note: str = ""):
        """Raise: 'FILE:LINE: FIELD = VALUE refused: must be WHAT (NOTE)'."""
        self.fail(path, f"{_field(path)} = {value!r} refused: must be {what}{f' ({note})' if note else ''}", False)

    @staticmethod
    def got(v, note: str = "") -> str:
        return f"{note}; got type {type(v).__name__}" if note else f"got type {type(v).__name__}"

    def keys(self, path, d, allowed, what: str) -> None:
        if not isinstance(d, dict) and not path:
            self.fail(path, f"the file must be a mapping of {what} ({self.got(d)})")
        if not isinstance(d, dict):
            self.refuse(path, d, f"a mapping of {what}", self.got(d))
        for k in d:
            if k not in allowed:
                self.fail(tuple(path) + (k,), f"unknown key {k!r}; allowed: {', '.join(allowed)}")

    def to_float(self, path, v, what: str, note: str = "") -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float, str)) or (
                isinstance(v, str) and not _NUMBER_RE.match(v.strip())):
            self.refuse(path, v, what, self.got(v, note))
        return float(v)

    def number(self, path, v, lo, hi, unit: str, lo_open=False, hi_open=False, note: str = "") -> float:
        what = (f"a finite number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
                f"{' ' + unit if unit else ''}")
        x = self.to_float(path, v, what, note)
        if not (math.isfinite(x) and (lo < x if lo_open else lo <= x) and (x < hi if hi_open else x <= hi)):
            self.refuse(path, v, what, note)
        return x

    def param(self, path, name: str, v) -> float:
        """A plant parameter or reference_m: a number in the node's range (``specs``)."""
        spec = (self.specs or {}).get(name)
        note = "the controller's reference_m" if name == REFERENCE else f"plant_sim_node's {name}"
        what = spec.allowed() if spec is not None else "a finite number"
        x = self.to_float(path, v, what, note)
        if not math.isfinite(x) or (spec is not None and spec.check(x)):
            self.refuse(path, v, what, note)
        return x

    def names(self, path, v, allowed, what: str, limit: int = 1000) -> tuple:
        if not isinstance(v, list) or not v or len(v) > limit:
            self.refuse(path, v, f"a list of 1 to {limit} {what}", "" if isinstance(v, list) else self.got(v))
        for i, x in enumerate(v):
            if x not in allowed:
                self.refuse(tuple(path) + (i,), x, f"one of {', '.join(map(str, allowed))}")
            if x in v[:i]:
                self.fail(tuple(path) + (i,), f"{x!r} is listed twice")
        return tuple(v)

    def seeds(self, v) -> tuple:
        spec = (self.specs or {}).get("seed")
        lo, hi = (int(spec.lo), int(spec.hi)) if spec is not None else (0, 2**63 - 1)
        if not isinstance(v, list) or not v or len(v) > MAX_SEEDS:
            self.refuse(("seeds",), v, f"a list of 1 to {MAX_SEEDS} ints", "" if isinstance(v, list) else self.got(v))
        for i, s in enumerate(v):
            if isinstance(s, bool) or not isinstance(s, int) or not lo <= s <= hi:
                self.refuse(("seeds", i), s, f"an int in [{lo}, {hi}]", "plant_sim_node's seed")
            if s in v[:i]:
                self.fail(("seeds", i), f"seed {s} is listed twice")
        return tuple(v)

    # long: one check per field of the format, in the order of docs/scenario-files.md
    def scenario(self, d) -> ScenarioFile:
        if d is None:
            self.fail((), f"the file is empty: a scenario needs at least {', '.join(REQUIRED)}")
        self.keys((), d, KEYS, "the scenario's keys")
        for k in REQUIRED:
            if k not in d:
                self.fail((), f"missing key {k!r} (required: {', '.join(REQUIRED)})")
        if not isinstance(d["version"], int) or isinstance(d["version"], bool) or d["version"] != SCHEMA_VERSION:
            self.refuse(("version",), d["version"], f"{SCHEMA_VERSION} (the only version of the format)")
        name = d["name"]
        if not isinstance(name, str) or not NAME_RE.match(name):
            self.refuse(("name",), name, "a string of a-z, 0-9 and _ ([a-z0-9_]+)")
        desc = d.get("description", "")
        if not isinstance(desc, str):
            self.refuse(("description",), desc, "a string", self.got(desc))
        dur = self.number(("duration_s",), d["duration_s"], 0.0, MAX_DURATION_S, "s", lo_open=True)
        if round(dur / TS_S) < 1:
            self.refuse(("duration_s",), d["duration_s"], f"at least one sample ({TS_S:g} s)")
        win = self.number(("window_start_s",), d.get("window_start_s", 0.0), 0.0, dur, "s", hi_open=True,
                          note="the window starts in [0, duration_s)")
        plant = self.plant(d.get("plant", {}))
        if "noise_std_m" in d:
            noise = self.param(("noise_std_m",), "noise_std_m", d["noise_std_m"])
            if "noise_std_m" in plant and plant["noise_std_m"] != noise:
                self.fail(("noise_std_m",), f"noise_std_m = {noise!r} contradicts plant.noise_std_m = "
                          f"{plant['noise_std_m']!r}: give it once")
            plant["noise_std_m"] = noise
        events = self.events(d.get("events", []), dur)
        lat = self.number(("latency_s",), d.get("latency_s", 0.0), 0.0, MAX_LATENCY_S, "s")
        seeds = self.seeds(d.get("seeds", list(DEFAULT_SEEDS)))
        ctrls = self.names(("controllers",), d.get("controllers", list(CONTROLLERS)), CONTROLLER_NAMES,
                           "controller names")
        mets = self.names(("metrics",), d.get("metrics", list(METRIC_KEYS)), METRIC_KEYS, "metric names")
        return ScenarioFile(name, desc, dur, win, plant, events, lat, seeds, ctrls, mets)

    def plant(self, p) -> dict:
        self.keys(("plant",), p, PLANT_PARAMS, "plant_sim_node parameters")
        return {k: self.param(("plant", k), k, v) for k, v in p.items()}

    def events(self, evs, dur: float) -> tuple:
        if not isinstance(evs, list) or len(evs) > MAX_EVENTS:
            self.refuse(("events",), evs, f"a list of at most {MAX_EVENTS} events",
                        "" if isinstance(evs, list) else self.got(evs))
        out = []
        for i, e in enumerate(evs):
            path = ("events", i)
            self.keys(path, e, ("t_s",) + EVENT_PARAMS, "t_s and one parameter")
            if "t_s" not in e:
                self.fail(path, "missing key 't_s' (the plant time of the event, s)")
            t = self.number(path + ("t_s",), e["t_s"], 0.0, dur, "s", hi_open=True,
                            note="events happen in [0, duration_s)")
            params = [k for k in e if k != "t_s"]
            if len(params) != 1:
                self.fail(path, f"give exactly one parameter per event (got {', '.join(params) or 'none'}); "
                          f"allowed: {', '.join(EVENT_PARAMS)}")
            out.append((t, params[0], self.param(path + (params[0],), params[0], e[params[0]])))
        return tuple(sorted(out, key=lambda ev: ev[0]))
