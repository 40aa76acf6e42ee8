"""Studies of the detector (issue 12, docs/detection.md): the calibration of both statistics
(false alarms against detection delay), host stalls (the
evidence-hold window of :meth:`gimc_ros.control.stepper.GimcStepper.hold_evidence`) and late
commands (the limit of the plant's late_command notices).

``gimc study detection``, ``gimc study stall`` and ``gimc study late`` (``--out DIR``) (the fine sweep,
``gimc study sweep_fine``, is in :mod:`.sweep`). Seeded and reproducible; the runs are spread over the
workers of a :class:`~.parallel.Backend` (all local cores by default) with the same results on any of them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..control.design import GimcDesign
from ..control.plant import PERTURBED_DELAY_S, PERTURBED_MASS_KG, STABILITY_DELAY_S, TS_S
from ..control.stepper import LATE_COMMAND_S
from ..sim.closedloop import LEGACY, LIVE_JITTER, Scenario, metrics, simulate
from .calibration import DETECTOR_PROFILES, nominal_detector_run, persistent_statistic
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


# -- late commands: the plant's late_command notices (docs/detection.md, "Late commands") ----------
#: notice limits studied (s); None: no late-command hold
LATE_LIMITS_S = (None, 2e-3, LATE_COMMAND_S, 5e-3)
LATE_REST_SEEDS = tuple(range(11, 27))  #: jittered at-rest runs of LATE_REST_S
LATE_REST_S = 30.0
LATE_FAULT_ONSETS_S = (0.8, 1.1, 1.4, 1.7, 2.0)
LATE_FAULT_SEEDS = tuple(range(1, 9))


def _late_rest_run(args) -> dict:
    """Peaks (x their thresholds) of a jittered nominal run at rest, outside gates and holds."""
    design, threshold, seed, limit = args
    tr = nominal_detector_run(design, DETECTOR_PROFILES[0], seed, 0.0, jitter=LIVE_JITTER,
                              duration_s=LATE_REST_S, late_command_s=limit)
    w = (tr.t_s >= 0.5 - 1e-12) & ~tr.gated & ~tr.held
    return {"e": float(tr.energy[w].max() / design.energy_threshold), "r": float(np.abs(tr.r)[w].max() / threshold),
            "s": float(persistent_statistic(tr, 0.5)[w].max() / design.persistent_threshold), "held": float(tr.held.mean())}


def _late_fault_run(args) -> float | None:
    """Switch-on delay (s) of a fault at ``onset`` under the live jitter; None if none (or one before it)."""
    design, threshold, fault, onset, seed, limit = args
    sc = Scenario("late", "", onset + 1.5, None, [(onset, a, v) for a, v in STALL_FAULTS[fault]], 0.0)
    tr = simulate(design, "GIMC_detector", sc, threshold, seed=seed, jitter=LIVE_JITTER, late_command_s=limit)
    if tr.switch[tr.t_s < onset - 1e-12].any():
        return None
    i = np.flatnonzero(tr.switch)
    return float(tr.t_s[i[0]] - onset) if len(i) else None


def late_study(design: GimcDesign, threshold: float, out: Path | None = None, backend: Backend | None = None) -> dict:
    """Per late-command notice limit (:data:`LATE_LIMITS_S`): peaks of the jittered 30-s rests and
    their held share; for none and LATE_COMMAND_S, the detection delays of the 1.5 ms delay and
    Table II under the same jitter."""
    rest = [(design, threshold, s, lim) for lim in LATE_LIMITS_S for s in LATE_REST_SEEDS]
    limits = (None, LATE_COMMAND_S)
    faults = [(design, threshold, f, o, s, lim) for lim in limits for f in STALL_FAULTS
              for o in LATE_FAULT_ONSETS_S for s in LATE_FAULT_SEEDS]
    rr = map_cells(_late_rest_run, rest, backend, label="late: rests")
    fr = map_cells(_late_fault_run, faults, backend, label="late: faults")
    res = {"rest": {}, "faults": {}}
    n = len(LATE_REST_SEEDS)
    for i, lim in enumerate(LATE_LIMITS_S):
        part = rr[i * n:(i + 1) * n]
        res["rest"][str(lim)] = {"over": sum(max(x["e"], x["r"], x["s"]) > 1.0 for x in part), "runs": n,
                                 **{k: max(x[k] for x in part) for k in ("e", "r", "s")},
                                 "held": float(np.mean([x["held"] for x in part]))}
    m = len(faults) // len(limits) // len(STALL_FAULTS)
    for i, (lim, f) in enumerate((lim, f) for lim in limits for f in STALL_FAULTS):
        d = fr[i * m:(i + 1) * m]
        ok = [x for x in d if x is not None]
        res["faults"][f"{f}, {lim}"] = {"switched": len(ok), "runs": m, "median_s": float(np.median(ok)) if ok else None,
                                       "max_s": max(ok, default=None)}
    if out is not None:
        lines = [f"Jittered at-rest runs of {LATE_REST_S:g} s (LIVE_JITTER, seeds {LATE_REST_SEEDS[0]}-{LATE_REST_SEEDS[-1]}):", "",
                 "| late_command above | runs over a threshold | peaks e / abs(r) / s (x threshold) | samples held |",
                 "|---|---|---|---|"]
        for lim, v in zip(LATE_LIMITS_S, res["rest"].values()):
            lab = "(no hold)" if lim is None else f"{lim * 1e3:g} ms"
            lines.append(f"| {lab} | {v['over']} / {v['runs']} | {v['e']:.2f} / {v['r']:.2f} / {v['s']:.2f} | {v['held'] * 100:.1f} % |")
        lines += ["", "| fault, notice limit | switched | median delay (s) | slowest (s) |", "|---|---|---|---|"]
        for k, v in res["faults"].items():
            lines.append(f"| {k} | {v['switched']} / {v['runs']} | {fmt(v['median_s'], '.3f')} | {fmt(v['max_s'], '.3f')} |")
        _write(out, "late", res, lines)
    return res
