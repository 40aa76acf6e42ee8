"""The offline subcommands of ``gimc``: design, sim, latency, bench-step, study (no ROS)."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ..experiments.tables import fmt, scenario_table
from .args import bounded


def cmd_design(args) -> int:
    from ..control.design import ARTEFACT, GimcDesign, report, save_artefact, synthesize_all
    from ..experiments.calibration import calibrate, calibrate_detector

    designs = synthesize_all(timeout_s=args.timeout)
    rep = report(designs)
    cal = calibrate(GimcDesign.build(designs))
    rep["threshold"] = cal["threshold"]
    rep["latency_budget_s"] = cal["latency_budget_s"]
    rep["latency_rows"] = cal["latency_rows"]
    if not args.no_write:
        det = calibrate_detector(GimcDesign.build(designs), cal["latency_budget_s"])
        save_artefact(designs, cal["threshold"]["threshold"], cal["latency_budget_s"], det)
        rep["artefact"] = str(ARTEFACT)
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    for name in ("K0", "K"):
        r = rep[name]
        print(f"{name}: gamma = {r['gamma']:.4f}, order {r['order']} (discrete {r['order_discrete']})")
        print(f"  poles (rad/s): {[complex(*p) for p in r['poles']]}")
        print(f"  closed-loop poles (rad/s): {[complex(*p) for p in r['closed_loop_poles']]}")
        for lab in ("continuous", "sampled_1kHz"):
            m = r[lab]
            print(f"  {lab:13s} crossover {m['crossover_rad_s']:.1f} rad/s, PM {m['phase_margin_deg']:.1f} deg, "
                  f"GM {fmt(m['gain_margin_lower_db'])} / {fmt(m['gain_margin_upper_db'])} dB, "
                  f"delay margin {m['delay_margin_s'] * 1e3:.3f} ms")
    print(f"Q: order {rep['Q']['order']}, stable {rep['Q']['stable']}")
    t = rep["threshold"]
    print(f"J_th = {t['threshold']:.3e} m ({t['margin']} x nominal max |r| {t['nominal_max_abs_r']:.3e})")
    print(f"latency budget = {rep['latency_budget_s'] * 1e3:.2f} ms")
    if not args.no_write:
        print(f"wrote {ARTEFACT}")
    return 0


def cmd_sim(args) -> int:
    from ..control.design import GimcDesign, load_threshold
    from ..experiments.scenarios import SCENARIO_DIR, SCENARIOS, run_scenarios

    if args.list:
        for s in SCENARIOS.values():
            print(f"{s.name:16s} {s.description}  ({SCENARIO_DIR / (s.name + '.yaml')})")
        return 0
    if args.scenario_file is not None:
        return _sim_file(args)
    names = list(SCENARIOS) if args.scenario in (None, "all") else [args.scenario]
    for n in names:
        if n not in SCENARIOS:
            print(f"unknown scenario {n!r}; choose from {list(SCENARIOS)} or 'all'", file=sys.stderr)
            return 2
    thr = load_threshold() if args.threshold is None else args.threshold
    out = Path(args.out)
    all_metrics = run_scenarios(GimcDesign.build(), thr, out, names, args.latency)
    for n, mets in all_metrics.items():
        print(f"== {n}: {SCENARIOS[n].description}  -> {out / (n + '.png')}")
        print(scenario_table(mets))
    payload = all_metrics[names[0]] if len(names) == 1 else all_metrics
    (out / "metrics.json").write_text(json.dumps(payload, indent=2))
    print(f"wrote {out / 'metrics.json'}")
    return 0


def _sim_file(args) -> int:
    """``gimc sim --scenario-file``: validate (exit 2 on a bad file, nothing run), run every
    controller and seed, write the plot of the first seed and metrics.json."""
    from ..control.design import GimcDesign, load_threshold
    from ..experiments.scenarios import run_scenario_file
    from ..ros.scenario_file import ScenarioFileError, load_scenario_file

    try:
        sf = load_scenario_file(args.scenario_file)
    except ScenarioFileError as e:
        print(f"gimc sim: {e}", file=sys.stderr)
        return 2
    thr = load_threshold() if args.threshold is None else args.threshold
    lat = sf.latency_s if args.latency is None else args.latency
    out = Path(args.out)
    res = run_scenario_file(GimcDesign.build(), sf, thr, out, lat)
    for seed in sf.seeds:
        print(f"== {sf.name} (seed {seed}, latency {lat * 1e3:g} ms): {sf.description}  -> {out / (sf.name + '.png')}")
        print(scenario_table({c: r[seed] for c, r in res.items()}))
    payload = {"scenario": sf.name, "file": str(Path(args.scenario_file).resolve()), "description": sf.description,
               "threshold_m": thr, "latency_s": lat, "noise_std_m": sf.noise_std_m, "seeds": list(sf.seeds),
               "metrics": {c: {str(seed): {k: m[k] for k in sf.metrics} for seed, m in r.items()} for c, r in res.items()}}
    (out / "metrics.json").write_text(json.dumps(payload, indent=2))
    print(f"wrote {out / 'metrics.json'}")
    return 0


def cmd_latency(args) -> int:
    from ..control.design import GimcDesign, load_threshold
    from ..experiments.calibration import add_stability_rows, k0_latency_rows, latency_budget

    d = GimcDesign.build()
    rows = add_stability_rows(d, k0_latency_rows(d), load_threshold())
    budget = latency_budget(rows)
    if args.json:
        print(json.dumps({"latency_budget_s": budget, "rows": rows}, indent=2))
        return 0
    print("latency  K0 overshoot%  K0 settle s  K0 IAE      stability: levitated  max|dev| mm  switch s")
    for r in rows:
        print(f"{r['latency_s'] * 1e3:5.1f}ms {r['K0_overshoot_pct']:13.2f} {fmt(r['K0_settling_time_s']):>11s} "
              f"{r['K0_iae']:.3e}  {str(r['stability_levitated']):>20s} {r['stability_max_abs_deviation_m'] * 1e3:12.3f}"
              f"  {[round(t, 4) for t in r['stability_switch_times_s'][:1]]}")
    print(f"latency budget: {budget * 1e3:.2f} ms")
    return 0


def cmd_bench_step(args) -> int:
    import gc

    import numpy as np

    from ..control.design import GimcDesign, load_threshold
    from ..control.stepper import GimcStepper

    st = GimcStepper(GimcDesign.build(), load_threshold())
    rng = np.random.default_rng(0)
    gaps = (5e-3 + 2e-6 * rng.standard_normal(args.steps)).tolist()
    times = np.empty(args.steps)
    step = st.step
    clock = time.perf_counter_ns
    for g in gaps[:1000]:
        step(g, 0.0)
    gc.collect()
    gc.freeze()
    gc.disable()
    for i, g in enumerate(gaps):
        t0 = clock()
        step(g, 0.0)
        times[i] = clock() - t0
    gc.enable()
    us = times / 1e3
    res = {"steps": args.steps, "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
           "p999_us": float(np.percentile(us, 99.9)), "max_us": float(us.max())}
    print(json.dumps(res) if args.json else
          f"GIMC step over {args.steps} steps: p50 {res['p50_us']:.2f} us, p99 {res['p99_us']:.2f} us, "
          f"p99.9 {res['p999_us']:.2f} us, max {res['max_us']:.1f} us")
    return 0


def scheduler_address(text: str) -> str:
    """argparse ``type`` of ``gimc study --scheduler``: a Dask address (or 'local-dask'), and Dask installed."""
    import argparse

    from ..experiments.parallel import DASK_MISSING, check_scheduler, dask_available

    try:
        check_scheduler(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    if not dask_available():
        raise argparse.ArgumentTypeError(DASK_MISSING)
    return text


def add_study_backend_options(p) -> None:
    """``--workers``, ``--scheduler``, ``--progress`` of ``gimc study`` (where the cells run)."""
    import argparse

    p.add_argument("--workers", type=bounded(int, 1, 1024), default=None,
                   help="local worker processes (default: all cores; 1: serial, in process; with --scheduler "
                        "local-dask: the cluster's size; ignored with a remote scheduler)")
    p.add_argument("--scheduler", type=scheduler_address, default=None,
                   help="run the cells on a Dask cluster: tcp://host:port of a `dask scheduler` (its workers need "
                        "this gimc_ros version), or local-dask (a LocalCluster on this host); results are identical")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress bar on stderr (default: when stderr is a terminal)")


def cmd_study(args) -> int:
    from ..experiments.parallel import Backend, BackendError
    from ..experiments.studies import STUDIES, run

    names = list(STUDIES) if args.name == "all" else [args.name]
    if any(n not in STUDIES for n in names):
        print(f"unknown study {args.name!r}; choose from {list(STUDIES)} or 'all'", file=sys.stderr)
        return 2
    out = Path(args.out)
    backend = Backend(workers=args.workers, scheduler=args.scheduler, progress=args.progress)
    t0 = time.monotonic()
    try:
        run(names, out, Path(args.recording) if args.recording else None, backend=backend)
    except BackendError as e:
        print(f"gimc study: {e}", file=sys.stderr)
        return 1
    for n in names:
        md = out / f"{n}.md"
        if md.exists():
            print(f"== {n}\n{md.read_text()}")
    print(f"wrote {out}/ in {time.monotonic() - t0:.1f} s ({backend.describe()})")
    return 0


def add_subcommands(sub) -> None:
    """Register the offline subcommands on an argparse ``sub`` (subparsers) object."""
    p = sub.add_parser("design", help="synthesise K0 and K, calibrate J_th, write the artefact, print the report")
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-write", action="store_true", help="do not overwrite the artefact")
    p.add_argument("--timeout", type=bounded(float, 0, 3600, lo_open=True, unit="s"), default=60.0,
                    help="time limit of each slycot call (s)")
    p.set_defaults(func=cmd_design)
    p = sub.add_parser("sim", help="run the paper's experiments (or a scenario file) offline on the nonlinear simulator")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scenario", default=None, help="a shipped scenario (--list) or 'all' (the default)")
    g.add_argument("--scenario-file", default=None, help="a scenario file of one's own (docs/scenario-files.md)")
    g.add_argument("--list", action="store_true")
    p.add_argument("--out", default="out/sim")
    p.add_argument("--latency", type=bounded(float, 0, 0.01, unit="s"), default=None,
                   help="loop latency of the timing model (s; default: the scenario's latency_s)")
    p.add_argument("--threshold", type=bounded(float, 0, 0.01, lo_open=True, unit="m"), default=None,
                    help="J_th (default: the calibrated one)")
    p.set_defaults(func=cmd_sim)
    p = sub.add_parser("latency", help="latency-budget study of the timing model")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_latency)
    p = sub.add_parser("bench-step", help="time the GIMC step (p50/p99)")
    p.add_argument("--steps", type=bounded(int, 1, 10_000_000), default=100_000)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_step)
    p = sub.add_parser("study", help="studies beyond the paper: tables and plots")
    p.add_argument("name", help="scenarios | switching | calibration | faults | sweep | sweep_fine | detection | "
                                "stall | late | bode | all")
    p.add_argument("--out", default="out/study")
    p.add_argument("--recording", default=None, help="CSV trace of the live service for the calibration study")
    add_study_backend_options(p)
    p.set_defaults(func=cmd_study)
