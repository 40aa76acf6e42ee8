"""Detector threshold J_th by (7), and the loop-latency budget of the timing model.

J_th (7) is the largest |r| the nominal plant (Delta = 0) produces over the admissible inputs.
We estimate it from nominal closed-loop runs of the nonlinear simulator with K0 in the loop and
q never applied (so r is what the detector sees before any switch): the sensor-noise model,
every seed in ``SEEDS``, the reference move the service sees (the 1 mm step, gap 5 -> 6 mm), and the loop
latencies 0 and the latency budget (|r| grows with the latency, so the two ends bound it). J_th = ``MARGIN`` x that maximum.

Measured limitation of |r| alone: moving the ball *up* by 1 mm (6 -> 5 mm, or 5 -> 4 mm) excites
the magnet's nonlinearity much more, |r| up to about 1.4e-4, three times J_th. The combined
detector's set-point gate handles it: :func:`calibrate_detector` gives, by (7) over the nominal
runs of :data:`DETECTOR_PROFILES` (sensor noise, at rest and +-1 mm moves both ways and back,
seeds ``SEEDS``, latencies 0 and the budget, and the live loop's latency jitter
:data:`~gimc_ros.sim.closedloop.LIVE_JITTER` over seeds ``JITTER_SEEDS``), E_th = ``MARGIN`` x the largest energy statistic and
J_step = ``MARGIN`` x the largest |r| inside the set-point gates; and S_th, the threshold of the
persistent statistic s (a slow EWMA of the clipped (f - r)^2), = ``MARGIN`` x the largest s over
those runs *and* the long at-rest runs of :func:`long_rest_runs` (s has a 1 s time constant: the
short runs alone underestimate its nominal peak). ``gimc design`` stores all three in the artefact
(``gimc design`` passes them to :func:`gimc_ros.control.design.save_artefact`).

Scale: f is a prediction error of the gap in metres (M~ has unit feed-through), and r is its
2 Hz low-pass, so J_th is a few tens of micrometres. The paper's 4.5e-5 is of the same order,
but it belongs to its own L and units and the agreement should not be read as more than that.

The runs are independent (each seeded by its own arguments): they are spread over a
:class:`~.parallel.Backend` (``backend``; default: a process pool on all local cores), with the
same results as one after the other.
"""
from __future__ import annotations

import numpy as np

from ..control.design import GimcDesign
from ..control.detector import ENERGY_TAU_S, GATE_S, PERSIST_CLIP_M2, PERSIST_TAU_S
from ..control.plant import TS_S
from ..sim.closedloop import LIVE_JITTER, Scenario, metrics, simulate
from .parallel import Backend, map_cells
from .scenarios import SCENARIOS

MARGIN = 1.5
SEEDS = (1, 2, 3)
#: seeds of the jittered calibration runs (the energy's peak is set by the latency tail: more seeds)
JITTER_SEEDS = tuple(range(1, 9))
#: the reference profile of the calibration runs: +1 mm at 0.2 s, held for 1 s
CALIBRATION = Scenario("calibration", "nominal plant, 1 mm step", 1.2, 0.2, [], 0.2, ("GIMC_detector",))
#: latencies studied by the timing model: 0 to 0.9 ms in 0.1 ms, and a full sample late
LATENCIES_S = tuple(round(0.1e-3 * i, 6) for i in range(10)) + (1e-3,)


def _max_abs_r_run(args) -> float:
    design, lat, seed = args
    tr = simulate(design, "GIMC_detector", CALIBRATION, threshold=1.0, latency_s=lat, seed=seed, detector="residual")
    return float(np.max(np.abs(tr.r)))


def nominal_max_abs_r(design: GimcDesign, latencies_s=(0.0,), seeds=SEEDS, backend: Backend | None = None) -> float:
    peaks = map_cells(_max_abs_r_run, [(design, lat, s) for lat in latencies_s for s in seeds], backend, label="J_th")
    return max([0.0, *peaks])


#: nominal reference profiles for :func:`calibrate_detector`: (name, step_m, step time s, back time s)
DETECTOR_PROFILES = (("rest", 0.0, None, None), ("down 1 mm", 1e-3, 0.6, None), ("up 1 mm", -1e-3, 0.6, None),
                     ("down 1 mm and back", 1e-3, 0.6, 1.5), ("up 1 mm and back", -1e-3, 0.6, 1.5))
DETECTOR_RUN_S = 2.5


def nominal_detector_run(design: GimcDesign, profile, seed: int, latency_s: float = 0.0, **kw):
    """One nominal run of a :data:`DETECTOR_PROFILES` profile with GIMC held on K0 (thresholds
    that never fire): the trace carries r, f, the energy statistic and the gate. ``kw`` go to
    :func:`simulate` (e.g. ``jitter``), except ``duration_s`` (default :data:`DETECTOR_RUN_S`)."""
    name, step_m, t_step, t_back = profile
    kw = dict(dict(rule="latched", energy_threshold=float("inf"), step_threshold=1.0,
                   persistent_threshold=float("inf")), **kw)
    duration_s = kw.pop("duration_s", DETECTOR_RUN_S)
    sc = Scenario(name, "", duration_s, t_step, [], 0.0)
    return simulate(design, "GIMC_detector", sc, 1.0, latency_s=latency_s, seed=seed,
                    step_m=step_m if step_m else 1e-3, step_back_s=t_back, **kw)


def persistent_statistic(tr, arm_after_s: float = 0.5, tau_s: float = PERSIST_TAU_S,
                         clip_m2: float = PERSIST_CLIP_M2) -> np.ndarray:
    """The persistent statistic s of a trace, as the stepper computes it (same samples as the
    energy: armed, not gated, not held; the same float arithmetic, so bit-identical)."""
    a, c = TS_S / tau_s, clip_m2
    upd = ((tr.t_s >= arm_after_s - 1e-12) & ~tr.gated & ~tr.held).tolist()
    out = np.zeros(len(upd))
    s = 0.0
    for k, (d, u) in enumerate(zip((tr.f - tr.r).tolist(), upd)):
        if u:
            z = d * d
            if z > c:
                z = c
            s = s + a * (z - s)
        out[k] = s
    return out


def _detector_peaks_run(args) -> tuple[float, float, float, float]:
    """Energy, |r| inside (0 if never gated) and outside the gates, and the persistent statistic s
    of one nominal run, after arming."""
    design, prof, seed, lat, jitter, arm_after_s, duration_s = args
    tr = nominal_detector_run(design, prof, seed, lat, jitter=jitter, duration_s=duration_s)
    w = tr.t_s >= arm_after_s - 1e-12
    a = np.abs(tr.r)
    r_in = float(np.max(a[w & tr.gated])) if np.any(w & tr.gated) else 0.0
    s = float(np.max(persistent_statistic(tr, arm_after_s)))
    return float(np.max(tr.energy[w])), r_in, float(np.max(a[w & ~tr.gated])), s


def nominal_detector_peaks(design: GimcDesign, latencies_s=(0.0,), seeds=SEEDS,
                           profiles=DETECTOR_PROFILES, arm_after_s: float = 0.5, jitter=None,
                           backend: Backend | None = None, duration_s: float = DETECTOR_RUN_S) -> dict:
    """Largest energy statistic, |r| inside and |r| outside the set-point gates and persistent
    statistic s, after arming."""
    runs = map_cells(_detector_peaks_run, [(design, prof, seed, lat, jitter, arm_after_s, duration_s)
                                           for lat in latencies_s for seed in seeds for prof in profiles],
                     backend, label="E_th, J_step, S_th")
    e, r_in, r_out, s = (max([0.0, *col]) for col in zip(*runs)) if runs else (0.0, 0.0, 0.0, 0.0)
    return {"max_energy": e, "max_abs_r_in_gate": r_in, "max_abs_r_outside_gate": r_out, "max_slow": s}


#: the long at-rest calibration runs of S_th (s): with the jitter seeds ``JITTER_SEEDS`` at latency
#: 0, and at the constant latencies 0 and the budget with seeds ``LONG_SEEDS``
LONG_RUN_S = 20.0
LONG_SEEDS = (1, 2)


def long_rest_runs(design: GimcDesign, budget_s: float, jitter_seeds=JITTER_SEEDS, jitter=LIVE_JITTER,
                   seeds=LONG_SEEDS, backend: Backend | None = None) -> dict:
    """Peaks of the long at-rest runs (:data:`LONG_RUN_S`), constant latencies and jittered."""
    rest = DETECTOR_PROFILES[:1]
    const = nominal_detector_peaks(design, (0.0, budget_s), seeds, rest, backend=backend, duration_s=LONG_RUN_S)
    jit = (nominal_detector_peaks(design, (0.0,), jitter_seeds, rest, jitter=jitter, backend=backend,
                                  duration_s=LONG_RUN_S) if jitter else const)
    return {"constant_latency_peaks": const, "jitter_peaks": jit}


def calibrate_detector(design: GimcDesign, budget_s: float, margin: float = MARGIN,
                       seeds=SEEDS, jitter_seeds=JITTER_SEEDS, jitter=LIVE_JITTER, backend: Backend | None = None,
                       long_runs: bool = True) -> dict:
    """E_th, J_step and S_th by (7): ``margin`` x the largest value over the nominal runs at
    constant latencies 0 and ``budget_s`` (``seeds``) and with the live loop's latency jitter
    (:data:`gimc_ros.sim.closedloop.LIVE_JITTER`, ``jitter_seeds``); S_th also over the long
    at-rest runs (:func:`long_rest_runs`; ``long_runs=False``: without them, underestimated);
    see the module docstring."""
    const = nominal_detector_peaks(design, (0.0, budget_s), seeds, backend=backend)
    jit = nominal_detector_peaks(design, (0.0,), jitter_seeds, jitter=jitter, backend=backend) if jitter else const
    pk = {k: max(const[k], jit[k]) for k in const}
    long = (long_rest_runs(design, budget_s, jitter_seeds, jitter, backend=backend) if long_runs
            else {"constant_latency_peaks": {"max_slow": 0.0}, "jitter_peaks": {"max_slow": 0.0}})
    s_max = max(pk["max_slow"], long["constant_latency_peaks"]["max_slow"], long["jitter_peaks"]["max_slow"])
    return {"energy_threshold": margin * pk["max_energy"], "step_threshold": margin * pk["max_abs_r_in_gate"],
            "persistent_threshold": margin * s_max, **pk, "max_slow_with_long_runs": s_max,
            "long_rest_runs": long, "long_run_s": LONG_RUN_S, "persist_tau_s": PERSIST_TAU_S,
            "persist_clip_m2": PERSIST_CLIP_M2,
            "constant_latency_peaks": const, "jitter_peaks": jit, "margin": margin,
            "latencies_s": [0.0, budget_s], "seeds": list(seeds), "jitter_seeds": list(jitter_seeds),
            "jitter": repr(jitter), "energy_tau_s": ENERGY_TAU_S, "gate_s": GATE_S,
            "profiles": [p[0] for p in DETECTOR_PROFILES]}


def calibrate_threshold(design: GimcDesign, budget_s: float, margin: float = MARGIN,
                        backend: Backend | None = None) -> dict:
    base = nominal_max_abs_r(design, (0.0, budget_s), backend=backend)
    return {"threshold": margin * base, "nominal_max_abs_r": base, "margin": margin,
            "latencies_s": [0.0, budget_s], "seeds": list(SEEDS)}


#: K0 keeps its nominal performance while the IAE of its 1 mm step is within this factor of the
#: zero-latency IAE (and the ball levitates)
IAE_TOL = 1.05


def _k0_latency_run(args) -> dict:
    design, lat = args
    nom = SCENARIOS["nominal_step"]
    mk = metrics(simulate(design, "K0", nom, 1.0, latency_s=lat), nom)
    return {"latency_s": lat, "K0_overshoot_pct": mk["overshoot_pct"], "K0_settling_time_s": mk["settling_time_s"],
            "K0_iae": mk["iae"], "K0_levitated": mk["levitated"]}


def k0_latency_rows(design: GimcDesign, latencies_s=LATENCIES_S, backend: Backend | None = None) -> list[dict]:
    """K0's nominal 1 mm step metrics for each loop latency of the timing model."""
    return map_cells(_k0_latency_run, [(design, lat) for lat in latencies_s], backend, label="K0 latency")


def _stability_run(args) -> dict:
    design, threshold, lat = args
    stab = SCENARIOS["stability"]
    ms = metrics(simulate(design, "GIMC_detector", stab, threshold, latency_s=lat), stab)
    return dict(stability_levitated=ms["levitated"], stability_max_abs_deviation_m=ms["max_abs_deviation_m"],
                stability_switch_times_s=ms["switch_times_s"][:3])


def add_stability_rows(design: GimcDesign, rows: list[dict], threshold: float,
                       backend: Backend | None = None) -> list[dict]:
    """Add, for each latency, whether the stability run (GIMC with detector, 1.5 ms delay at
    0.5 s) ends levitated, its peak deviation and switch time."""
    runs = map_cells(_stability_run, [(design, threshold, row["latency_s"]) for row in rows], backend, label="stability")
    for row, extra in zip(rows, runs):
        row.update(extra)
    return rows


def latency_budget(rows: list[dict]) -> float:
    """Largest studied latency up to which every row keeps K0's nominal performance (IAE within
    ``IAE_TOL``) and, where studied, the stability run ends levitated."""
    ref_iae = rows[0]["K0_iae"]
    budget = 0.0
    for row in rows:
        ok = (row["K0_levitated"] and row["K0_iae"] <= IAE_TOL * ref_iae
              and row.get("stability_levitated", True))
        if not ok:
            break
        budget = row["latency_s"]
    return budget


def calibrate(design: GimcDesign, backend: Backend | None = None) -> dict:
    """Budget from K0's performance, J_th over latencies up to it, then the stability check."""
    rows = k0_latency_rows(design, backend=backend)
    budget = latency_budget(rows)
    thr = calibrate_threshold(design, budget, backend=backend)
    add_stability_rows(design, rows, thr["threshold"], backend=backend)
    budget = latency_budget(rows)
    return {"latency_budget_s": budget, "threshold": thr, "latency_rows": rows}
