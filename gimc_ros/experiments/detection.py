"""Studies of the detector (issue 12, docs/detection.md): the calibration of both statistics
(false alarms against detection delay) and host stalls (the
evidence-hold window of :meth:`gimc_ros.control.stepper.GimcStepper.hold_evidence`).

``gimc study detection --out DIR`` and ``gimc study stall --out DIR`` (the fine sweep,
``gimc study sweep_fine``, is in :mod:`.sweep`). Seeded and reproducible; the runs are spread over the
workers of a :class:`~.parallel.Backend` (all local cores by default) with the same results on any of them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..control.design import GimcDesign
from ..control.plant import PERTURBED_DELAY_S, PERTURBED_MASS_KG, STABILITY_DELAY_S, TS_S
from ..sim.closedloop import LEGACY, Scenario, metrics, simulate
from .calibration import DETECTOR_PROFILES, nominal_detector_run
from .parallel import Backend, map_cells
from .tables import fmt
from .tables import write_study as _write

# -- calibration of both statistics --------------------------------------------------------------
CAL_FACTORS = np.logspace(-0.5, 1.0, 31)  #: thresholds as multiples of the one in use
CAL_FAULTS = {
    "delay 1.5 ms": [(0.5, "delay_s", STABILITY_DELAY_S)],
    "Table II": [(0.5, "mass_kg", PERTURBED_MASS_KG), (0.5, "delay_s", PERTURBED_DELAY_S)],
    "0.4 kg + 1.5 ms": [(0.5, "mass_kg", 0.4), (0.5, "delay_s", STABILITY_DELAY_S)],
    "coil gain 0.7": [(0.5, "coil_gain", 0.7)],
}
#: nominal runs of the calibration study: seeds not used for calibrating the thresholds
CAL_SEEDS = tuple(range(101, 109))


def _nominal_peaks(args) -> tuple[float, float]:
    """Largest |r| (outside the gate) and energy of one nominal run with GIMC held on K0."""
    design, prof, seed = args
    tr = nominal_detector_run(design, prof, seed)
    w = tr.t_s >= 0.5 - 1e-12
    return float(np.max(np.abs(tr.r[w & ~tr.gated]))), float(np.max(tr.energy[w]))


def _fault_stats(args) -> tuple[np.ndarray, np.ndarray]:
    """|r| and the energy after a fault at 0.5 s with GIMC held on K0 (what the detector sees)."""
    design, faults = args
    sc = Scenario("fault", "", 2.5, None, faults, 0.5)
    tr = simulate(design, "GIMC_detector", sc, 1.0, rule="latched", energy_threshold=float("inf"),
                  persistent_threshold=float("inf"))
    w = tr.t_s >= 0.5
    return np.abs(tr.r[w]), tr.energy[w]


def _first(mask: np.ndarray) -> float | None:
    i = np.flatnonzero(mask)
    return float(i[0] * TS_S) if len(i) else None


def _detection_cell(args):
    """A nominal run's peaks (``(design, profile, seed)``) or a fault's statistics (``(design, faults)``)."""
    return _nominal_peaks(args) if len(args) == 3 else _fault_stats(args)


def detection_study(design: GimcDesign, threshold: float, out: Path | None = None,
                    backend: Backend | None = None) -> dict:
    """False-alarm rate over nominal runs (the profiles of the calibration, unseen seeds) and
    detection delay of four faults, against the threshold of each statistic alone."""
    eth = design.energy_threshold
    nominal = [(design, p, s) for s in CAL_SEEDS for p in DETECTOR_PROFILES]
    runs = map_cells(_detection_cell, nominal + [(design, f) for f in CAL_FAULTS.values()], backend, label="detection")
    peaks = np.array(runs[:len(nominal)])
    stats = dict(zip(CAL_FAULTS, runs[len(nominal):]))
    res = {"factors": CAL_FACTORS.tolist(), "J_th": threshold, "E_th": eth, "nominal_runs": len(peaks)}
    for k, (lab, th0) in enumerate((("abs_r", threshold), ("energy", eth))):
        res[lab] = {"false_alarm_rate": [float(np.mean(peaks[:, k] > f * th0)) for f in CAL_FACTORS],
                    "detection_delay_s": {n: [_first(st[k] > f * th0) for f in CAL_FACTORS]
                                          for n, st in stats.items()},
                    "nominal_max_over_threshold": float(peaks[:, k].max() / th0)}
    if out is not None:
        _detection_plot(res, out)
        i = int(np.argmin(np.abs(CAL_FACTORS - 1.0)))
        lines = [f"J_th = {threshold:.3e} m, E_th = {eth:.3e} m^2; {len(peaks)} nominal runs "
                 f"(profiles {', '.join(p[0] for p in DETECTOR_PROFILES)}; seeds {CAL_SEEDS[0]}-{CAL_SEEDS[-1]})", "",
                 "| statistic | threshold | false-alarm rate | " + " | ".join(f"delay: {f} (s)" for f in CAL_FAULTS) + " |",
                 "|---|---|---|" + "---|" * len(CAL_FAULTS)]
        for lab in ("abs_r", "energy"):
            for j in sorted({0, i - 5, i, i + 5, len(CAL_FACTORS) - 1}):
                r = res[lab]
                lines.append(f"| {lab} | {CAL_FACTORS[j]:.2f} x | {r['false_alarm_rate'][j]:.2f} | "
                             + " | ".join(fmt(r["detection_delay_s"][f][j], ".3f") for f in CAL_FAULTS) + " |")
        _write(out, "detection", res, lines)
    return res


def _detection_plot(res: dict, out: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for col, (lab, name) in enumerate((("abs_r", "|r| against J_th"), ("energy", "energy against E_th"))):
        r = res[lab]
        ax[0, col].semilogx(CAL_FACTORS, r["false_alarm_rate"], "k.-")
        ax[0, col].set_title(name)
        ax[0, col].set_ylabel("false-alarm rate (nominal runs)")
        for f, row in r["detection_delay_s"].items():
            ax[1, col].semilogx(CAL_FACTORS, [np.nan if v is None else v for v in row], ".-", label=f)
        ax[1, col].set_ylabel("detection delay (s)")
        ax[1, col].set_xlabel("threshold / the calibrated one")
        for a in ax[:, col]:
            a.axvline(1.0, color="r", ls="--")
            a.grid(alpha=0.3)
    ax[1, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "detection.png", dpi=100)
    plt.close(fig)


# -- host stalls -------------------------------------------------------------------------------
STALL_DURATIONS_S = (0.005, 0.01, 0.015, 0.02)
STALL_TIMES_S = (1.0, 1.337)
STALL_SEEDS = (1, 2)
#: evidence-hold windows studied (s); 0: hold_evidence not called
HOLD_WINDOWS_S = (0.0, 0.025, 0.05, 0.1, 0.15, 0.2, 0.3)
STALL_FAULTS = {"delay 1.5 ms": [("delay_s", STABILITY_DELAY_S)],
                "Table II": [("mass_kg", PERTURBED_MASS_KG), ("delay_s", PERTURBED_DELAY_S)]}
#: fault onsets relative to the stall: at its start, at its end, 50 ms after it
STALL_FAULT_OFFSETS = ("start", "end", "end+0.05")


def _stall_run(args) -> dict:
    """One run: nominal plant at rest (or a fault), a stall at t0; switch-on time after t0."""
    design, threshold, mode, dur, t0, seed, hold_s, fault, offset = args
    faults = []
    if fault:
        tf = t0 + {"start": 0.0, "end": dur, "end+0.05": dur + 0.05}[offset]
        faults = [(tf, a, v) for a, v in STALL_FAULTS[fault]]
    sc = Scenario("stall", "", t0 + 1.0, None, faults, 0.0)
    kw = dict(LEGACY) if hold_s is None else dict(hold_on_stall=hold_s > 0, evidence_hold_s=hold_s)
    tr = simulate(design, "GIMC_detector", sc, threshold, seed=seed, stalls=[(t0, dur)], stall_mode=mode, **kw)
    m = metrics(tr, sc)
    ref = faults[0][0] if faults else t0
    on = [t for t in m["switch_times_s"] if t >= 0.5]
    return {"switched": bool(on), "delay_s": (on[0] - ref) if on else None, "survives": m["levitated"]
            and not m["oscillating"]}


def stall_study(design: GimcDesign, threshold: float, out: Path | None = None,
                backend: Backend | None = None) -> dict:
    """False alarms of host stalls (:data:`STALL_DURATIONS_S`, both stall modes, at rest) for the
    |r|-only detector and the combined one per evidence-hold window; detection delay of the
    1.5 ms delay and Table II starting at, right after and 50 ms after a stall."""
    nominal = [(m, d, t0, s) for m in ("skip", "backlog") for d in STALL_DURATIONS_S
               for t0 in STALL_TIMES_S for s in STALL_SEEDS]
    labels = ("|r| only, no hold",) + tuple(f"combined, hold {h * 1e3:g} ms" for h in HOLD_WINDOWS_S)
    holds = (None,) + HOLD_WINDOWS_S
    jobs = [(design, threshold, m, d, t0, s, h, None, None) for h in holds for (m, d, t0, s) in nominal]
    fjobs = [(design, threshold, m, d, STALL_TIMES_S[0], 1, h, f, o) for h in HOLD_WINDOWS_S
             for f in STALL_FAULTS for o in STALL_FAULT_OFFSETS for m in ("skip", "backlog") for d in STALL_DURATIONS_S]
    rn = map_cells(_stall_run, jobs + fjobs, backend, label="stall")
    res = {"runs_per_window": len(nominal), "false_alarms": {}, "fault_delay_max_s": {}, "fault_missed": {}}
    for i, lab in enumerate(labels):
        res["false_alarms"][lab] = sum(r["switched"] for r in rn[i * len(nominal):(i + 1) * len(nominal)])
    fr = rn[len(jobs):]
    per = len(fr) // len(HOLD_WINDOWS_S)
    for i in range(len(HOLD_WINDOWS_S)):
        part = fr[i * per:(i + 1) * per]
        lab = labels[i + 1]
        res["fault_missed"][lab] = sum(not r["switched"] or not r["survives"] for r in part)
        res["fault_delay_max_s"][lab] = max((r["delay_s"] for r in part if r["switched"]), default=None)
    if out is not None:
        lines = [f"Host stalls of {', '.join(f'{d * 1e3:g}' for d in STALL_DURATIONS_S)} ms ('skip' and 'backlog', "
                 f"at {STALL_TIMES_S} s, seeds {STALL_SEEDS}: {len(nominal)} nominal runs per row); faults "
                 f"{', '.join(STALL_FAULTS)} at the stall's start, end and 50 ms after ({per} runs per row).", "",
                 "| detector | false alarms | faults missed or lost | slowest detection (s) |", "|---|---|---|---|"]
        for lab in labels:
            lines.append(f"| {lab} | {res['false_alarms'][lab]} / {len(nominal)} | "
                         f"{res['fault_missed'].get(lab, '-')} | {fmt(res['fault_delay_max_s'].get(lab), '.3f')} |")
        _write(out, "stall", res, lines)
    return res
