"""Closed loop offline: a controller stepped once per sample against the nonlinear simulator,
with the timing model of the ROS service (a command takes effect ``latency_s`` after its sample),
and the metrics every study and the live demo report.

Controllers: ``K0`` and ``K`` alone, ``GIMC`` (Fig. 1, q always applied) and ``GIMC_detector``
(Fig. 2, with H and the switch: the stepper's defaults, i.e. the combined detector and the
'evidence' rule; ``**LEGACY`` gives the detector before issue 12). Host stalls of the controller
(``stalls``) model a loop that was late, and :class:`Jitter` the live loop's per-sample latency
(docs/detection.md, "Calibration"). Metrics are computed on the evaluation window of the scenario
(from the step, or from the fault), from the true gap.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..control.design import GimcDesign
from ..control.lti import LtiStepper
from ..control.plant import TS_S
from ..control.stepper import LATE_COMMAND_S, GimcStepper
from .simulator import MaglevSimulator, SimConfig

CONTROLLERS = ("K0", "K", "GIMC", "GIMC_detector")
STEP_M = 1e-3  #: the paper's reference step (m)
OSCILLATION_RMS_M = 10e-6  #: error std over the last 0.3 s above this = a sustained oscillation
#: the keys of :func:`metrics`, in its order
METRIC_KEYS = ("levitated", "contact_events", "iae", "max_abs_deviation_m", "final_rms_error_m", "oscillating",
               "peak_abs_r", "switch_times_s", "switches", "current_min_A", "current_max_A", "saturated_commands",
               "overshoot_pct", "rise_time_s", "settling_time_s")


@dataclass
class Scenario:
    name: str
    description: str
    duration_s: float
    step_time_s: float | None  #: time of the 1 mm reference step, None for no step
    faults: list = field(default_factory=list)  #: (t_s, attribute, value) applied to the simulator
    window_start_s: float = 0.0  #: start of the evaluation window
    controllers: tuple = CONTROLLERS
    #: (t_s, reference_m) set-point events (offsets from X), each from its sample on; instead of
    #: ``step_time_s`` (a scenario has one or the other). Scenario files give these.
    references: list = field(default_factory=list)
    #: plant parameters at t = 0 (SimConfig fields; ``mass_kg`` is set after the equilibrium
    #: current, as plant_sim_node does; the noise is simulate's ``noise_std_m``)
    plant: dict = field(default_factory=dict)


@dataclass
class Trace:
    t_s: np.ndarray
    gap_m: np.ndarray  #: true gap
    ref_m: np.ndarray  #: reference (absolute gap)
    current_A: np.ndarray  #: applied coil current at the sample instant
    command_A: np.ndarray
    r: np.ndarray
    f: np.ndarray
    switch: np.ndarray
    events: list
    saturated: int  #: commands clipped to the driver range (by the controller or the plant)
    energy: np.ndarray | None = None  #: the detector's energy statistic (GIMC only)
    gated: np.ndarray | None = None  #: detector in its set-point gate (GIMC only)
    held: np.ndarray | None = None  #: evidence hold after a stall (GIMC only)


#: the detector before issue 12: |r| > J_th only, latched (``simulate(..., **LEGACY)``)
LEGACY = dict(detector="residual", rule="latched")
#: stall models: 'skip' (the controller misses the stall's samples and resumes on the newest
#: measurement: a stamp gap), 'backlog' (it resumes by stepping every queued measurement at
#: once, only the last command reaching the plant: late stamps); the plant holds the last
#: current meanwhile
STALL_MODES = ("skip", "backlog")


@dataclass(frozen=True)
class Jitter:
    """Per-sample loop latency of the live service (sample -> command applied), seeded.

    Each sample's latency is lognormal (median ``median_s``, log-standard deviation ``sigma``),
    clipped to [``min_s``, ``max_s``]; during a load *burst* (Poisson, ``burst_rate_hz``; each lasts
    ``burst_s``) the draws are scaled by ``burst_scale``. Commands keep their order (one publisher,
    one subscriber): a command arrives no earlier than the one before it, so after a slow sample
    the next ones queue behind it (the simulator applies the newest one due). The defaults match
    ``gimc bench`` at the slow end of its measured range: p50 0.27 ms, p99 ~1.5 ms,
    p99.9 ~2.7 ms. Drawn from ``numpy.random.default_rng((seed, SALT))``: exact and deterministic
    for a seed, independent of the sensor noise of the same seed."""

    median_s: float = 0.27e-3
    sigma: float = 0.7
    min_s: float = 0.05e-3
    max_s: float = 10e-3
    burst_rate_hz: float = 0.2
    burst_s: float = 0.3
    burst_scale: float = 1.5

    SALT = 0x717

    def latencies(self, n: int, seed: int) -> np.ndarray:
        """Arrival offsets (s) of the commands of samples 0..n-1 after their sample instants."""
        rng = np.random.default_rng((seed, self.SALT))
        lat = self.median_s * np.exp(self.sigma * rng.standard_normal(n))
        nb = rng.poisson(self.burst_rate_hz * n * TS_S)
        for k0 in rng.integers(0, n, nb):
            lat[k0:k0 + int(round(self.burst_s / TS_S))] *= self.burst_scale
        lat = np.clip(lat, self.min_s, self.max_s)
        arrival = np.maximum.accumulate(np.arange(n) * TS_S + lat)  # in order
        return arrival - np.arange(n) * TS_S


#: the live loop's latency (``gimc bench``: p50 0.25-0.3 ms, p99 0.55-1.5 ms, p99.9 1.2-2.7 ms)
LIVE_JITTER = Jitter()


def make_controller(name: str, design: GimcDesign, threshold: float, **switch_kw):
    """K0, K (plain), GIMC (q always on), GIMC_detector (switch: the stepper's defaults) or
    GIMC_legacy (GIMC_detector with :data:`LEGACY`, the detector before issue 12)."""
    if name == "K0":
        return LtiStepper(design, "k0")
    if name == "K":
        return LtiStepper(design, "k")
    if name == "GIMC":
        return GimcStepper(design, threshold, mode="k")
    if name == "GIMC_detector":
        return GimcStepper(design, threshold, mode="auto", **switch_kw)
    if name == "GIMC_legacy":
        return GimcStepper(design, threshold, mode="auto", **{**LEGACY, **switch_kw})
    raise ValueError(f"controller {name!r} is not one of {CONTROLLERS + ('GIMC_legacy',)}")


def _reference_profile(scenario: Scenario, n: int, step_m: float, step_back_s: float | None) -> list:
    """The set-point offset of each sample: the scenario's reference events (the first sample with
    ``k Ts >= t_s``, to 1e-12 s, as the faults; equal times in the given order), or the legacy
    step (``step_m`` from ``step_time_s`` on, back to 0 from ``step_back_s``)."""
    t = np.arange(n) * TS_S
    ref = np.zeros(n)
    if scenario.references:
        if scenario.step_time_s is not None or step_back_s is not None or step_m != STEP_M:
            raise ValueError("a scenario with reference events takes no step_time_s, step_m or step_back_s")
        for t_s, value in sorted(scenario.references, key=lambda e: e[0]):
            ref[t >= t_s - 1e-12] = value
        return ref.tolist()
    if scenario.step_time_s is not None:
        ref[t >= scenario.step_time_s] = step_m
    if step_back_s is not None:
        ref[t >= step_back_s] = 0.0
    return ref.tolist()


def _stall_samples(stalls, n: int) -> np.ndarray:
    """Per sample: 0 = the controller runs, 1 = stalled, 2 = first sample after a stall."""
    st = np.zeros(n, dtype=np.int8)
    for t0, dur in stalls:
        k0, k1 = int(round(t0 / TS_S)), int(round((t0 + dur) / TS_S))
        st[k0:min(k1, n)] = 1
        if k1 < n:
            st[k1] = 2
    return st


#: how long after a late command arrives the controller learns of it (the plant's event through
#: both executors: measured 1-3 ms live; the model takes 2 ms)
LATE_NOTICE_S = 2e-3


def late_notices(transport_s: np.ndarray, n: int, limit_s: float = LATE_COMMAND_S) -> dict:
    """{controller sample: samples late} for the commands whose transport exceeds ``limit_s``:
    the plant node's ``late_command`` events as the controller receives them (the largest, where
    several land on one sample)."""
    out: dict = {}
    for k in np.flatnonzero(transport_s > limit_s).tolist():
        at = int(np.ceil((k * TS_S + transport_s[k] + LATE_NOTICE_S) / TS_S - 1e-9))
        if at < n:
            out[at] = max(out.get(at, 0), int(transport_s[k] / TS_S))
    return out


# long: the closed loop with faults, steps and stalls in one frame (read once per study)
def simulate(design: GimcDesign, controller: str, scenario: Scenario, threshold: float,
             latency_s: float = 0.0, noise_std_m: float = 2e-6, seed: int = 1,
             step_m: float = STEP_M, step_back_s: float | None = None, stalls=(),
             stall_mode: str = "skip", hold_on_stall: bool = False, jitter: Jitter | None = None,
             wire_float32: bool = False, late_command_s: float | None = None, **switch_kw) -> Trace:
    """Closed loop: sample, step the controller, queue the command ``latency_s`` later (the
    timing model of the ROS service), integrate one sample. ``switch_kw`` go to
    :class:`GimcStepper` (detector, rule, ramp_s, switch_init, ...). ``stalls``: (t_s,
    duration_s) in which the controller does not run (:data:`STALL_MODES`); ``hold_on_stall``:
    it calls ``hold_evidence(missed samples)`` when it resumes, as the controller node does.
    ``jitter``: per-sample latency (:class:`Jitter`, seeded by ``seed``) added to ``latency_s``;
    ``late_command_s`` (the nodes use ``LATE_COMMAND_S``; None: off): a command whose jitter exceeds it
    is announced as the plant node does, and the controller calls ``hold_evidence(samples late)``
    at its first step at least ``LATE_NOTICE_S`` after the command arrived (:func:`late_notices`).
    ``wire_float32``: the controller gets the measurement as the ``gap`` topic carries it
    (``sensor_msgs/Range.range`` is a float32: ~0.5 nm at 5 mm), for sample-exact live twins.
    Faults (plant parameters) apply at the first sample with ``k Ts >= t_s``, equal times in the
    given order, before that sample's measurement (as plant_sim_node); ``scenario.plant`` sets
    parameters at t = 0."""
    if stall_mode not in STALL_MODES:
        raise ValueError(f"stall_mode {stall_mode!r} is not one of {STALL_MODES}")
    plant = dict(scenario.plant)
    mass = plant.pop("mass_kg", None)
    if "noise_std_m" in plant:
        raise ValueError("the sensor noise is simulate's noise_std_m argument, not a Scenario.plant entry")
    sim = MaglevSimulator(SimConfig(params=design.params, noise_std_m=noise_std_m, seed=seed, **plant))
    if mass is not None:
        sim.mass_kg = float(mass)
    ctl = make_controller(controller, design, threshold, **switch_kw)
    n = int(round(scenario.duration_s / TS_S))
    out = {k: np.zeros(n) for k in ("t", "gap", "ref", "cur", "cmd", "r", "f", "e")}
    flags = {k: np.zeros(n, dtype=bool) for k in ("sw", "gated", "held")}
    stalled = _stall_samples(stalls, n)
    lat = np.full(n, latency_s) if jitter is None else latency_s + jitter.latencies(n, seed)
    notices = late_notices(lat - latency_s, n, late_command_s) if late_command_s and jitter is not None else {}
    queue, missed = [], 0
    faults = sorted(scenario.faults, key=lambda f: f[0])
    refs = _reference_profile(scenario, n, step_m, step_back_s)
    fi = 0
    X = design.params.gap_op_m
    res = ctl.result
    for k in range(n):
        t = k * TS_S
        while fi < len(faults) and faults[fi][0] <= t + 1e-12:
            setattr(sim, faults[fi][1], faults[fi][2])
            fi += 1
        ref = refs[k]
        y = sim.measure()
        if wire_float32:
            y = float(np.float32(y))
        if stalled[k] == 1:
            missed += 1
            if stall_mode == "backlog":
                queue.append((y, ref))
        else:
            if stalled[k] == 2 and hold_on_stall and hasattr(ctl, "hold_evidence"):
                ctl.hold_evidence(missed)
            if notices and k in notices and hasattr(ctl, "hold_evidence"):
                ctl.hold_evidence(notices[k])
            for yq, rq in queue:
                ctl.step(yq, rq)
            queue.clear()
            missed = 0
            res = ctl.step(y, ref)
            sim.command(res.current_A, float(lat[k]))
        out["t"][k] = t
        out["gap"][k] = sim.gap_m
        out["ref"][k] = X + ref
        out["cur"][k] = sim.current_A
        out["cmd"][k] = res.current_A
        out["r"][k] = getattr(res, "residual_r", 0.0)
        out["f"][k] = getattr(res, "residual_f", 0.0)
        out["e"][k] = getattr(res, "energy", 0.0)
        flags["gated"][k] = getattr(res, "gated", False)
        flags["held"][k] = getattr(res, "held", False)
        flags["sw"][k] = res.switch_on
        sim.advance()
    return Trace(out["t"], out["gap"], out["ref"], out["cur"], out["cmd"], out["r"], out["f"], flags["sw"],
                 list(sim.events), sim.saturated_commands + ctl.saturated, out["e"], flags["gated"],
                 flags["held"])


def _step_segment(tr: Trace, scenario: Scenario, step_m: float):
    """(samples, time origin, size) of the step the step metrics describe, or None: the legacy
    step over the whole window; with reference events, the first change of the set-point at or
    after the window start, up to the next change."""
    if not scenario.references:
        if scenario.step_time_s is None:
            return None
        return tr.t_s >= scenario.window_start_s - 1e-12, scenario.window_start_s, step_m
    final = {}
    for t_s, value in sorted(scenario.references, key=lambda e: e[0]):
        final[t_s] = value  # equal times: the last one is in force
    changes, prev = [], 0.0
    for t_s, value in final.items():
        if value != prev:
            changes.append((t_s, value - prev))
            prev = value
    later = [c for c in changes if c[0] >= scenario.window_start_s - 1e-12]
    if not later:
        return None
    t0, size = later[0]
    t_end = later[1][0] if len(later) > 1 else np.inf
    return (tr.t_s >= t0 - 1e-12) & (tr.t_s < t_end - 1e-12), t0, size


def metrics(tr: Trace, scenario: Scenario, step_m: float = STEP_M) -> dict:
    """Step-response and stability metrics on the evaluation window (2 % settling band); the step
    metrics (overshoot, rise and settling time) describe the step of :func:`_step_segment`."""
    w = tr.t_s >= scenario.window_start_s - 1e-12
    t = tr.t_s[w] - scenario.window_start_s
    err = tr.gap_m[w] - tr.ref_m[w]
    touched = [e for e in tr.events if e.kind in ("touch", "drop")]
    tail = t >= t[-1] - 0.3
    final_rms = float(np.sqrt(np.mean(err[tail] ** 2)))
    final_std = float(np.std(err[tail]))
    m = {
        "levitated": bool(not touched and np.max(np.abs(err[tail])) < 0.5e-3),
        "contact_events": [[e.t_s, e.kind] for e in touched],
        "iae": float(np.sum(np.abs(err)) * TS_S),
        "max_abs_deviation_m": float(np.max(np.abs(err))),
        "final_rms_error_m": final_rms,
        # sustained oscillation: standard deviation of the error over the last 0.3 s above 10 um
        # (noise alone gives ~2 um; a constant offset, e.g. from a sensor fault, does not count)
        "oscillating": bool(final_std > OSCILLATION_RMS_M),
        "peak_abs_r": float(np.max(np.abs(tr.r))),
        "switch_times_s": ([0.0] if tr.switch[0] else [])
        + [float(tr.t_s[i]) for i in np.flatnonzero(np.diff(tr.switch.astype(int)) == 1) + 1],
        "switches": int(np.sum(np.diff(tr.switch.astype(int)) != 0) + (1 if tr.switch[0] else 0)),
        "current_min_A": float(np.min(tr.current_A)),
        "current_max_A": float(np.max(tr.current_A)),
        "saturated_commands": tr.saturated,
    }
    step = _step_segment(tr, scenario, step_m)
    if step is not None:
        seg, t0, size = step
        t = tr.t_s[seg] - t0
        # normalised response: 0 at the pre-step set-point, 1 at the new one
        resp = (tr.gap_m[seg] - (tr.ref_m[seg][0] - size)) / size
        i10 = np.flatnonzero(resp >= 0.1)
        i90 = np.flatnonzero(resp >= 0.9)
        m["overshoot_pct"] = float(max(0.0, (np.max(resp) - 1.0) * 100.0))
        m["rise_time_s"] = float(t[i90[0]] - t[i10[0]]) if len(i10) and len(i90) else None
        outside = np.flatnonzero(np.abs(resp - 1.0) > 0.02)
        m["settling_time_s"] = (float(t[outside[-1] + 1]) if len(outside) and outside[-1] + 1 < len(t)
                                else (0.0 if not len(outside) else None))
    else:
        m["overshoot_pct"] = None
        m["rise_time_s"] = None
        m["settling_time_s"] = None
    return m
