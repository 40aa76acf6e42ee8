"""``gimc``: the project's command line.

    gimc design [--json] [--no-write]      synthesise K0, K; calibrate J_th; write the artefact
    gimc sim --list | --scenario NAME|all --out DIR   the paper's experiments, offline
    gimc latency [--json]                   the timing model: latency budget study
    gimc bench-step [--steps N]             p50/p99 time of one GIMC step
    gimc study NAME|all --out DIR           scenarios, switching, calibration, faults, sweep, bode
    gimc bench [--duration S] [--rate HZ] [--hog] [--sweep] [--json]   the real loop vs plain rclpy

The ROS 2 subcommands (demo, param, echo, monitor) come from :mod:`gimc_ros.ros_cli`.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _fmt(x):
    return f"{x:.4g}" if isinstance(x, float) else str(x)


def cmd_design(args) -> int:
    from .calibration import calibrate
    from .design import ARTEFACT, GimcDesign, report, save_artefact, synthesize_all

    designs = synthesize_all(timeout_s=args.timeout)
    rep = report(designs)
    cal = calibrate(GimcDesign.build(designs))
    rep["threshold"] = cal["threshold"]
    rep["latency_budget_s"] = cal["latency_budget_s"]
    rep["latency_rows"] = cal["latency_rows"]
    if not args.no_write:
        save_artefact(designs, cal["threshold"]["threshold"], cal["latency_budget_s"])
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
                  f"GM {_fmt(m['gain_margin_lower_db'])} / {_fmt(m['gain_margin_upper_db'])} dB, "
                  f"delay margin {m['delay_margin_s'] * 1e3:.3f} ms")
    print(f"Q: order {rep['Q']['order']}, stable {rep['Q']['stable']}")
    t = rep["threshold"]
    print(f"J_th = {t['threshold']:.3e} m ({t['margin']} x nominal max |r| {t['nominal_max_abs_r']:.3e})")
    print(f"latency budget = {rep['latency_budget_s'] * 1e3:.2f} ms")
    if not args.no_write:
        print(f"wrote {ARTEFACT}")
    return 0


def cmd_sim(args) -> int:
    from .design import GimcDesign, load_threshold
    from .scenarios import SCENARIOS, run_scenarios

    if args.list:
        for s in SCENARIOS.values():
            print(f"{s.name:16s} {s.description}")
        return 0
    names = list(SCENARIOS) if args.scenario == "all" else [args.scenario]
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


def scenario_table(mets: dict) -> str:
    lines = [f"   {'controller':14s} {'levitated':>9s} {'oscill.':>7s} {'overshoot%':>10s} {'rise s':>7s} "
             f"{'settle s':>8s} {'IAE':>9s} {'max|dev| mm':>11s} {'peak|r|':>9s}  switches at (s)"]
    for c, m in mets.items():
        lines.append(f"   {c:14s} {str(m['levitated']):>9s} {str(m['oscillating']):>7s} {_fmt(m['overshoot_pct']):>10s} "
                     f"{_fmt(m['rise_time_s']):>7s} {_fmt(m['settling_time_s']):>8s} {m['iae']:9.3e} "
                     f"{m['max_abs_deviation_m'] * 1e3:11.3f} {m['peak_abs_r']:9.2e}  {[round(t, 4) for t in m['switch_times_s'][:4]]}")
    return "\n".join(lines)


def cmd_latency(args) -> int:
    from .calibration import add_stability_rows, k0_latency_rows, latency_budget
    from .design import GimcDesign, load_threshold

    d = GimcDesign.build()
    rows = add_stability_rows(d, k0_latency_rows(d), load_threshold())
    budget = latency_budget(rows)
    if args.json:
        print(json.dumps({"latency_budget_s": budget, "rows": rows}, indent=2))
        return 0
    print("latency  K0 overshoot%  K0 settle s  K0 IAE      stability: levitated  max|dev| mm  switch s")
    for r in rows:
        print(f"{r['latency_s'] * 1e3:5.1f}ms {r['K0_overshoot_pct']:13.2f} {_fmt(r['K0_settling_time_s']):>11s} "
              f"{r['K0_iae']:.3e}  {str(r['stability_levitated']):>20s} {r['stability_max_abs_deviation_m'] * 1e3:12.3f}"
              f"  {[round(t, 4) for t in r['stability_switch_times_s'][:1]]}")
    print(f"latency budget: {budget * 1e3:.2f} ms")
    return 0


def cmd_bench_step(args) -> int:
    import gc

    import numpy as np

    from .design import GimcDesign, load_threshold
    from .stepper import GimcStepper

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


def cmd_study(args) -> int:
    from .studies import STUDIES, run

    names = list(STUDIES) if args.name == "all" else [args.name]
    if any(n not in STUDIES for n in names):
        print(f"unknown study {args.name!r}; choose from {list(STUDIES)} or 'all'", file=sys.stderr)
        return 2
    out = Path(args.out)
    run(names, out, Path(args.recording) if args.recording else None)
    for n in names:
        md = out / f"{n}.md"
        if md.exists():
            print(f"== {n}\n{md.read_text()}")
    print(f"wrote {out}/")
    return 0


def cmd_bench(args) -> int:
    from .bench import bench, sweep

    out = Path(args.out)
    if args.sweep:
        rates = [float(r) for r in args.rates.split(",")]
        rows = sweep(rates, args.duration, args.domain)
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(json.dumps(rows, indent=2))
        if args.json:
            print(json.dumps(rows, indent=2))
        else:
            print("rate Hz   samples  missed deadlines  missed samples  share     latency p99 us  holds")
            for r in rows:
                print(f"{r['rate_hz']:7.0f} {r['samples']:9d} {r['missed_deadlines']:17d} {r['missed_samples']:15d}"
                      f"  {r['missed_share']:.5f}  {_fmt(r['latency_p99_us']):>14s}  {r['holds']}")
            held = [r["rate_hz"] for r in rows if r["holds"]]
            print(f"highest rate that holds (< 0.1 % missed): {max(held) if held else None} Hz")
        return 0
    res = bench(args.duration, args.rate, args.hog, args.domain, out)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    m = res["machine"]
    print(f"{res['rate_hz']:.0f} Hz for {res['duration_s']:.0f} s{' with a CPU hog' if res['hog'] else ''}; "
          f"{m['cores']} cores, Linux {m['kernel']}, Python {m['python']}, rclpy {m['rclpy']}, {m['rmw']}")
    rows = [("samples published / expected", lambda r: f"{r['samples']} / {r['expected_samples']}"),
            ("answered", lambda r: str(r["answered"])),
            ("missed deadlines (> Ts/2 late)", lambda r: str(r["missed_deadlines"])),
            ("period error p50/p99/max us", lambda r: "/".join(_fmt(r["period_error_us"][k]) for k in ("p50", "p99", "max"))),
            ("latency p50/p99/p99.9/max us", lambda r: "/".join(_fmt(r["latency_us"][k]) for k in ("p50", "p99", "p999", "max"))),
            ("command within the same sample", lambda r: f"{100 * r['same_sample_share']:.2f} %"),
            ("step p50/p99 us", lambda r: "/".join(_fmt(r["step_us"][k]) for k in ("p50", "p99"))),
            ("plant CPU % / peak RSS MB", lambda r: f"{r['plant']['cpu_pct']:.0f} / {r['plant']['peak_rss_mb']:.0f}"),
            ("controller CPU % / peak RSS MB", lambda r: f"{r['controller']['cpu_pct']:.0f} / {r['controller']['peak_rss_mb']:.0f}")]
    print(f"{'':34s} {'ours':>28s} {'baseline':>28s}")
    for lab, f in rows:
        print(f"{lab:34s} {f(res['ours']):>28s} {f(res['baseline']):>28s}")
    rat = res["ratio_ours_over_baseline"]
    print("ratio ours/baseline: latency p50 {} p99 {} p99.9 {}; period error p99 {}; step p99 {}".format(
        *(_fmt(x) for x in (rat["latency_us"]["p50"], rat["latency_us"]["p99"], rat["latency_us"]["p999"],
                            rat["period_error_us"]["p99"], rat["step_us"]["p99"]))))
    print(f"wrote {out}/bench.json and plots")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gimc", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("design", help="synthesise K0 and K, calibrate J_th, write the artefact, print the report")
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-write", action="store_true", help="do not overwrite the artefact")
    p.add_argument("--timeout", type=float, default=60.0, help="time limit of each slycot call (s)")
    p.set_defaults(func=cmd_design)
    p = sub.add_parser("sim", help="run the paper's experiments offline on the nonlinear simulator")
    p.add_argument("--scenario", default="all")
    p.add_argument("--list", action="store_true")
    p.add_argument("--out", default="out/sim")
    p.add_argument("--latency", type=float, default=0.0, help="loop latency of the timing model (s)")
    p.add_argument("--threshold", type=float, default=None, help="J_th (default: the calibrated one)")
    p.set_defaults(func=cmd_sim)
    p = sub.add_parser("latency", help="latency-budget study of the timing model")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_latency)
    p = sub.add_parser("bench-step", help="time the GIMC step (p50/p99)")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_step)
    p = sub.add_parser("study", help="studies beyond the paper: tables and plots")
    p.add_argument("name", help="scenarios | switching | calibration | faults | sweep | bode | all")
    p.add_argument("--out", default="out/study")
    p.add_argument("--recording", default=None, help="CSV trace of the live service for the calibration study")
    p.set_defaults(func=cmd_study)
    p = sub.add_parser("bench", help="benchmark the real 1 kHz loop against a plain-rclpy baseline")
    p.add_argument("--duration", type=float, default=60.0, help="seconds per run (default 60)")
    p.add_argument("--rate", type=float, default=1000.0, help="sample rate in Hz (default 1000)")
    p.add_argument("--hog", action="store_true", help="run a CPU hog (busy loop) meanwhile")
    p.add_argument("--sweep", action="store_true", help="rate sweep of our loop instead")
    p.add_argument("--rates", default="1000,2000,5000,10000", help="rates of the sweep (Hz)")
    p.add_argument("--domain", type=int, default=77, help="first ROS_DOMAIN_ID to use")
    p.add_argument("--out", default="out/bench")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
    try:
        from . import ros_cli
    except ImportError:  # ROS layer not installed or broken: offline commands still work
        ros_cli = None
    if ros_cli is not None:
        ros_cli.add_subcommands(sub)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
