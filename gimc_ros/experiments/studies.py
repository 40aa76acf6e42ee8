"""Studies beyond the paper: switching strategies, threshold calibration, more faults, the
delay x mass survival sweep, and the Bode plots of K0, K and Q (Fig. 5).

``gimc study NAME --out DIR`` (NAME in :data:`STUDIES` or ``all``) writes ``DIR/NAME.json``,
``DIR/NAME.md`` (the table) and PNG plots. Everything is seeded and reproducible. The runs of
:data:`PARALLEL_STUDIES` are spread over a :class:`~.parallel.Backend` (``--workers``,
``--scheduler``: all local cores by default, or a Dask cluster) with the same results on any of
them (docs/scaling.md); the sweeps are in :mod:`.sweep`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..control.design import GimcDesign, load_artefact, load_threshold
from ..control.plant import PERTURBED_DELAY_S, PERTURBED_MASS_KG, STABILITY_DELAY_S, TS_S
from ..sim.closedloop import Scenario, metrics, simulate
from .calibration import MARGIN
from .detection import detection_study, late_study, stall_study
from .parallel import Backend, map_cells, session
from .scenarios import SCENARIOS, run_scenarios
from .sweep import SWEEP_DELAYS_S, SWEEP_MASSES_KG, fine_sweep_study, sweep_study  # noqa: F401 (API)
from .tables import fmt, scenario_table, write_study

SETTLE_BAND_M = 20e-6  #: settling band after a fault: 2 % of the 1 mm step

#: switching strategies compared by :func:`switching_study` (keyword arguments of GimcStepper;
#: 'residual': the |r|-only detector of the paper, 'combined' the default, docs/detection.md)
STRATEGIES = {
    "paper: memoryless, hard": dict(rule="memoryless", ramp_s=0.0, switch_init="running", detector="residual"),
    "latched, hard": dict(rule="latched", ramp_s=0.0, switch_init="running", detector="residual"),
    "hysteresis+dwell, hard": dict(rule="hysteresis", ramp_s=0.0, switch_init="running", detector="residual"),
    "latched, Q running, ramp 0.1 s": dict(rule="latched", ramp_s=0.1, switch_init="running", detector="residual"),
    "latched, Q reset, ramp 0.1 s": dict(rule="latched", ramp_s=0.1, switch_init="q_reset", detector="residual"),
    "latched, K reset, ramp 0.1 s": dict(rule="latched", ramp_s=0.1, switch_init="k_reset", detector="residual"),
    "latched, K reset, hard": dict(rule="latched", ramp_s=0.0, switch_init="k_reset", detector="residual"),
    "latched, bumpless, hard (before issue 12)": dict(rule="latched", ramp_s=0.0, switch_init="bumpless",
                                                      detector="residual"),
    "backoff, bumpless, hard": dict(rule="backoff", ramp_s=0.0, switch_init="bumpless", detector="residual"),
    "combined: latched, bumpless, hard": dict(rule="latched", ramp_s=0.0, switch_init="bumpless"),
    "combined: evidence, bumpless, hard (default)": dict(rule="evidence", ramp_s=0.0, switch_init="bumpless"),
}
DEFAULT_STRATEGY = "combined: evidence, bumpless, hard (default)"
HARD_STRATEGY = "paper: memoryless, hard"


def _after_fault(tr, t_fault: float, t_end: float | None = None) -> dict:
    w = tr.t_s >= t_fault
    if t_end is not None:
        w &= tr.t_s < t_end
    err = tr.gap_m[w] - tr.ref_m[w]
    t = tr.t_s[w]
    out = np.flatnonzero(np.abs(err) > SETTLE_BAND_M)
    sw = np.flatnonzero(np.diff(tr.switch.astype(int)) == 1) + 1
    sw = sw[tr.t_s[sw] >= t_fault]
    return {
        "peak_abs_deviation_m": float(np.max(np.abs(err))),
        "fault_to_switch_s": float(tr.t_s[sw[0]] - t_fault) if len(sw) else None,
        "settling_time_s": (float(t[out[-1] + 1] - t_fault) if len(out) and out[-1] + 1 < len(t)
                            else (0.0 if not len(out) else None)),
    }


def switching_study(design: GimcDesign, threshold: float, out: Path | None = None) -> dict:
    """Peak deviation, fault-to-switch time, settling time and switch count per strategy on the
    stability run and the perturbed plant; switch count on the noisy nominal plant."""
    stab, pert, nom = SCENARIOS["stability"], SCENARIOS["perturbed_step"], SCENARIOS["nominal_step"]
    res = {}
    traces = {}
    for name, kw in STRATEGIES.items():
        row = {}
        for lab, sc, t_f, t_end in (("stability", stab, 0.5, None), ("perturbed", pert, 0.5, 1.5)):
            tr = simulate(design, "GIMC_detector", sc, threshold, **kw)
            m = metrics(tr, sc)
            row[lab] = {**_after_fault(tr, t_f, t_end), "switches": m["switches"],
                        "levitated": m["levitated"], "oscillating": m["oscillating"]}
            traces[(name, lab)] = tr
        nominal_switches = [metrics(simulate(design, "GIMC_detector", nom, threshold, seed=s, **kw), nom)["switches"]
                            for s in (1, 2, 3)]
        row["nominal_switches"] = int(sum(nominal_switches))
        res[name] = row
    hard = res[HARD_STRATEGY]
    for row in res.values():
        for lab in ("stability", "perturbed"):
            row[lab]["peak_ratio_vs_hard"] = hard[lab]["peak_abs_deviation_m"] / row[lab]["peak_abs_deviation_m"]
    if out is not None:
        _switching_plot(traces, out)
        lines = ["| strategy | run | levitated | peak dev (mm) | x better than hard | fault->switch (s) | settling (s) | switches |",
                 "|---|---|---|---|---|---|---|---|"]
        for name, row in res.items():
            for lab in ("stability", "perturbed"):
                r = row[lab]
                lines.append(f"| {name} | {lab} | {r['levitated']} | {r['peak_abs_deviation_m'] * 1e3:.3f} | "
                             f"{r['peak_ratio_vs_hard']:.1f} | {fmt(r['fault_to_switch_s'], '.3f')} | {fmt(r['settling_time_s'], '.3f')} | "
                             f"{r['switches']} |")
        lines.append("")
        lines.append("Switches on the nominal plant with sensor noise (3 seeds, 1 mm step): "
                     + ", ".join(f"{n}: {r['nominal_switches']}" for n, r in res.items()))
        _write(out, "switching", res, lines)
    return res


def _switching_plot(traces, out: Path):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 1, figsize=(10, 8))
    for (name, lab), tr in traces.items():
        a = ax[0] if lab == "stability" else ax[1]
        a.plot(tr.t_s, (tr.gap_m - tr.ref_m) * 1e3, lw=1, label=name)
    ax[0].set_title("stability run: 1.5 ms delay at 0.5 s")
    ax[1].set_title("perturbed plant: Table II at 0.5 s, 1 mm step at 1.5 s")
    ax[0].set_ylim(-1, 1)
    ax[1].set_ylim(-3, 3)
    for a in ax:
        a.set_ylabel("gap - reference (mm)")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    ax[1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(out / "switching.png", dpi=110)
    plt.close(fig)


# -- threshold calibration -----------------------------------------------------------------------
CAL_THRESHOLDS = np.logspace(-5.3, -3.7, 33)
DETECTION_FAULTS = {
    "delay 1.5 ms": [(0.5, "delay_s", STABILITY_DELAY_S)],
    "Table II": [(0.5, "mass_kg", PERTURBED_MASS_KG), (0.5, "delay_s", PERTURBED_DELAY_S)],
    "coil gain 0.7": [(0.5, "coil_gain", 0.7)],
    "force +1 N": [(0.5, "force_disturbance_N", 1.0)],
}


def _calibration_cell(args):
    """One run of the calibration study, |r| only and K0 in the loop: ``(design, seed, None)``
    a nominal run (its max |r|), ``(design, 1, (name, faults))`` a fault at 0.5 s (|r| over time)."""
    design, seed, fault = args
    if fault is None:
        nom = Scenario("nominal", "", 2.0, 0.2, [], 0.0)
        return np.max(np.abs(simulate(design, "GIMC_detector", nom, 1.0, seed=seed, detector="residual").r))
    sc = Scenario(fault[0], "", 2.5, None, fault[1], 0.5)
    return np.abs(simulate(design, "GIMC_detector", sc, 1.0, seed=seed, detector="residual").r)


def calibration_study(design: GimcDesign, threshold: float, out: Path | None = None,
                      seeds=range(1, 11), recording: Path | None = None, backend: Backend | None = None) -> dict:
    """False-alarm rate (nominal runs with noise and the 1 mm step, share of runs whose |r|
    crosses the threshold) and detection delay (fault at 0.5 s, K0 in the loop) over a range of
    thresholds; J_th by (7) from the offline runs and, if given, from a recording."""
    seeds = list(seeds)
    runs = map_cells(_calibration_cell, [(design, s, None) for s in seeds]
                     + [(design, 1, item) for item in DETECTION_FAULTS.items()], backend, label="calibration")
    peaks = np.array(runs[:len(seeds)])
    far = [float(np.mean(peaks > th)) for th in CAL_THRESHOLDS]
    delays = {}
    for fname, r in zip(DETECTION_FAULTS, runs[len(seeds):]):
        t = np.arange(len(r)) * TS_S
        row = []
        for th in CAL_THRESHOLDS:
            hit = np.flatnonzero((r > th) & (t >= 0.5))
            row.append(float(t[hit[0]] - 0.5) if len(hit) else None)
        delays[fname] = row
    res = {"thresholds": CAL_THRESHOLDS.tolist(), "false_alarm_rate": far, "detection_delay_s": delays,
           "offline": {"nominal_max_abs_r": float(peaks.max()), "J_th": MARGIN * float(peaks.max()), "runs": len(peaks)},
           "J_th_in_use": threshold}
    if recording is not None:
        res["recording"] = threshold_from_recording(recording)
    if out is not None:
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
        ax[0].semilogx(CAL_THRESHOLDS, far, "k.-")
        ax[0].set_xlabel("threshold (m)")
        ax[0].set_ylabel("false-alarm rate (share of nominal runs)")
        for fname, row in delays.items():
            ax[1].semilogx(CAL_THRESHOLDS, [np.nan if d is None else d for d in row], ".-", label=fname)
        ax[1].set_xlabel("threshold (m)")
        ax[1].set_ylabel("detection delay (s)")
        for a in ax:
            a.axvline(threshold, color="r", ls="--", label="J_th")
            a.grid(alpha=0.3)
        ax[1].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "calibration.png", dpi=110)
        plt.close(fig)
        i = int(np.argmin(np.abs(CAL_THRESHOLDS - threshold)))
        lines = [f"J_th in use {threshold:.3e} m; offline estimate by (7): {MARGIN} x {peaks.max():.3e} = "
                 f"{MARGIN * peaks.max():.3e} m over {len(peaks)} nominal runs.", "",
                 "| threshold (m) | false-alarm rate | " + " | ".join(f"delay: {f} (s)" for f in delays) + " |",
                 "|---|---|" + "---|" * len(delays)]
        for j in sorted({0, i - 4, i - 2, i, i + 2, i + 4, len(CAL_THRESHOLDS) - 1}):
            if 0 <= j < len(CAL_THRESHOLDS):
                lines.append(f"| {CAL_THRESHOLDS[j]:.2e} | {far[j]:.2f} | "
                             + " | ".join(fmt(delays[f][j], '.3f') for f in delays) + " |")
        if "recording" in res:
            rr = res["recording"]
            lines += ["", f"From the recording {recording}: max |r| {rr['max_abs_r']:.3e} over "
                          f"{rr['samples']} samples, J_th = {rr['J_th']:.3e} m."]
        _write(out, "calibration", res, lines)
    return res


def threshold_from_recording(path: Path, margin: float = MARGIN) -> dict:
    """J_th by (7) from a recording of the live service on the nominal plant: a CSV with a
    column ``r`` (or ``abs_r``), as ``gimc demo`` writes it (``trace.csv``; only rows with
    column ``fault`` == 0, if present, i.e. before the delay is injected)."""
    import csv

    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{path}: no samples")
    key = "r" if "r" in rows[0] else "abs_r"
    if key not in rows[0]:
        raise ValueError(f"{path}: needs a column 'r' or 'abs_r', has {list(rows[0])}")
    vals = [abs(float(x[key])) for x in rows if x.get("fault", "0") in ("0", "False", "")]
    if not vals:
        raise ValueError(f"{path}: no nominal (fault == 0) samples")
    return {"samples": len(vals), "max_abs_r": max(vals), "J_th": margin * max(vals), "margin": margin}


# -- more faults -------------------------------------------------------------------------------
FAULTS = {
    "delay 1.5 ms": [(0.5, "delay_s", STABILITY_DELAY_S)],
    "delay 3 ms": [(0.5, "delay_s", 3e-3)],
    "mass 0.197 kg": [(0.5, "mass_kg", PERTURBED_MASS_KG)],
    "mass 0.45 kg": [(0.5, "mass_kg", 0.45)],
    "Table II (0.197 kg + 1 ms)": [(0.5, "mass_kg", PERTURBED_MASS_KG), (0.5, "delay_s", PERTURBED_DELAY_S)],
    "sensor gain 0.9": [(0.5, "sensor_gain", 0.9)],
    "sensor bias +0.5 mm": [(0.5, "sensor_bias_m", 0.5e-3)],
    "coil gain 0.7": [(0.5, "coil_gain", 0.7)],
    "force +1 N": [(0.5, "force_disturbance_N", 1.0)],
}


FAULT_CONTROLLERS = ("K0", "K", "GIMC_legacy", "GIMC_detector")


def _fault_cell(args) -> dict:
    """One controller against one fault of :data:`FAULTS` (ball at X, fault at 0.5 s)."""
    design, threshold, fname, faults, c = args
    sc = Scenario(fname, "", 3.0, None, faults, 0.5, FAULT_CONTROLLERS)
    m = metrics(simulate(design, c, sc, threshold), sc)
    # sensor faults move the true gap on purpose: survival = no contact, no oscillation
    up = not m["contact_events"]
    after = [t for t in m["switch_times_s"] if t >= 0.5]  # a switch before the fault is a false alarm
    return {"survives": up and not m["oscillating"], "levitated": up,
            "oscillating": m["oscillating"], "max_abs_deviation_m": m["max_abs_deviation_m"],
            "detected": bool(after), "false_alarm": len(after) < len(m["switch_times_s"]),
            "switch_s": after[0] if after else None}


def fault_study(design: GimcDesign, threshold: float, out: Path | None = None, backend: Backend | None = None) -> dict:
    """Which faults GIMC detects and survives, against K0 and K (ball at X, fault at 0.5 s)."""
    rows = iter(map_cells(_fault_cell, [(design, threshold, f, faults, c) for f, faults in FAULTS.items()
                                        for c in FAULT_CONTROLLERS], backend, label="faults"))
    res = {f: {c: next(rows) for c in FAULT_CONTROLLERS} for f in FAULTS}
    if out is not None:
        lines = ["| fault (at 0.5 s) | K0 | K | GIMC detects | GIMC survives | GIMC switch (s) | |r| only: detects "
                 "/ survives / switch (s) | peak dev K0 / K / |r| only / GIMC (mm) |", "|---|---|---|---|---|---|---|---|"]
        sv = lambda r: "survives" if r["survives"] else ("oscillates" if r["levitated"] else "falls/touches")
        for fname, row in res.items():
            g, o = row["GIMC_detector"], row["GIMC_legacy"]
            lines.append(f"| {fname} | {sv(row['K0'])} | {sv(row['K'])} | {g['detected']} | {g['survives']} | "
                         f"{fmt(g['switch_s'], '.3f')} | {o['detected']} / {o['survives']} / {fmt(o['switch_s'], '.3f')} | "
                         + " / ".join(f"{row[c]['max_abs_deviation_m'] * 1e3:.2f}"
                                      for c in ("K0", "K", "GIMC_legacy", "GIMC_detector")) + " |")
        lines.append("")
        lines.append("Sensor gain and bias faults move the true gap by design (the loop regulates the "
                     "*measured* gap). A bias step is seen only through the transient it causes (|r| "
                     "crosses J_th briefly); a constant bias or a gain error at rest is indistinguishable "
                     "from a set-point change, so |r| cannot see it; the combined detector's energy sees "
                     "the jump of the measurement at the fault instant (GIMC_legacy: |r| only, latched).")
        _write(out, "faults", res, lines)
    return res


# -- Bode plots (Fig. 5) -----------------------------------------------------------------------
def bode_study(design: GimcDesign, threshold: float, out: Path | None = None) -> dict:

    w = np.logspace(-1, np.log10(np.pi / design.dt * 0.999), 600)
    arte = load_artefact()
    curves = {"K0 (continuous)": arte["K0"][0](1j * w), "K (continuous)": arte["K"][0](1j * w),
              "K0 (Tustin, 1 kHz)": design.k0.freqresp(w)[:, 0, 0], "K (Tustin, 1 kHz)": design.k.freqresp(w)[:, 0, 0],
              "Q (1 kHz)": design.q.freqresp(w)[:, 0, 0]}
    if out is not None:
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
        for lab, h in curves.items():
            ls = "--" if "continuous" in lab else "-"
            ax[0].semilogx(w, 20 * np.log10(np.abs(h)), ls, label=lab)
            ax[1].semilogx(w, np.degrees(np.unwrap(np.angle(h))), ls, label=lab)
        ax[0].set_ylabel("gain (dB)")
        ax[1].set_ylabel("phase (deg)")
        ax[1].set_xlabel("frequency (rad/s)")
        ax[0].set_title("Controllers (Fig. 5) and the Youla parameter Q")
        for a in ax:
            a.grid(alpha=0.3, which="both")
        ax[0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "bode.png", dpi=110)
        plt.close(fig)
    return {"omega_rad_s": [float(w[0]), float(w[-1])], "curves": list(curves)}


def scenario_study(design: GimcDesign, threshold: float, out: Path | None = None) -> dict:
    """The paper's experiments (``gimc sim --scenario all``): plots and metrics of every scenario."""

    res = run_scenarios(design, threshold, out if out is not None else Path("out/study"))
    if out is not None:
        lines = []
        for n, mets in res.items():
            lines += [f"{n}: {SCENARIOS[n].description} ({n}.png)", "```", scenario_table(mets), "```", ""]
        _write(out, "scenarios", res, lines)
    return res


STUDIES = {"scenarios": scenario_study, "switching": switching_study, "calibration": calibration_study, "faults": fault_study,
           "sweep": sweep_study, "bode": bode_study, "detection": detection_study, "sweep_fine": fine_sweep_study,
           "stall": stall_study, "late": late_study}


_write = write_study


#: the studies whose runs are spread over a :class:`~.parallel.Backend` (the others run a few
#: simulations in process)
PARALLEL_STUDIES = ("calibration", "faults", "sweep", "sweep_fine", "detection", "stall", "late")


def run(names, out: Path, recording: Path | None = None, backend: Backend | None = None) -> dict:
    """Run the studies ``names`` into ``out``; ``backend``: where their cells run (default: a
    process pool on all local cores; the results do not depend on it)."""
    out.mkdir(parents=True, exist_ok=True)
    design, thr = GimcDesign.build(), load_threshold()
    results = {}
    with session(backend) as be:  # 'local-dask': one LocalCluster for all the studies
        for n in names:
            kw = {"recording": recording} if n == "calibration" and recording else {}
            if n in PARALLEL_STUDIES:
                kw["backend"] = be
            results[n] = STUDIES[n](design, thr, out, **kw)
    return results
