"""``gimc bench``: the real 1 kHz loop (both nodes as processes) against the floor and a baseline."""
from __future__ import annotations

import json
from pathlib import Path

from ..bench.loop import DEFAULT_FLOOR
from ..experiments.tables import fmt
from .args import DOMAIN, bounded


def cmd_bench(args) -> int:
    from ..bench.loop import bench, sweep

    out = Path(args.out)
    if args.sweep:
        rates = [float(r) for r in args.rates.split(",")]
        floor = Path(args.floor) if args.floor and Path(args.floor).exists() else None
        rows = sweep(rates, args.duration, args.domain, floor, args.hot_path)
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(json.dumps(rows, indent=2))
        if args.json:
            print(json.dumps(rows, indent=2))
        else:
            print("rate Hz   samples  missed deadlines  missed samples  share     latency p50/p99/p99 all us  holds"
                  "   floor share  floor rtt p99 us  floor holds")
            for r in rows:
                lat = f"{fmt(r['latency_p50_us'])}/{fmt(r['latency_p99_us'])}/{fmt(r['latency_all_p99_us'])}"
                fl = (f"   {r['floor_missed_share']:.5f}  {fmt(r['floor_rtt_p99_us']):>16s}  {r['floor_holds']}"
                      if "floor_holds" in r else "   (no floor)")
                print(f"{r['rate_hz']:7.0f} {r['samples']:9d} {r['missed_deadlines']:17d} {r['missed_samples']:15d}"
                      f"  {r['missed_share']:.5f}  {lat:>26s}  {str(r['holds']):5s}" + fl)
            for key, who in (("holds", "ours"), ("floor_holds", "the floor"),
                             ("holds_next_to_floor", "ours within 0.1 points of the floor's share")):
                held = [r["rate_hz"] for r in rows if r.get(key)]
                print(f"highest rate that holds (< 0.1 % missed), {who}: {max(held) if held else None} Hz")
        return 0
    res = bench(args.duration, args.rate, args.hog, args.domain, out, Path(args.floor), not args.no_baseline,
                hot_path=args.hot_path)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print_report(res)
    print(f"wrote {out}/bench.json and plots")
    return 0


def _cpu(r: dict) -> str:
    steady = r.get("steady_cpu_pct")
    return f"{r['cpu_pct']:.0f} ({'-' if steady is None else f'{steady:.0f}'}) / {r['peak_rss_mb']:.0f}"


def print_report(res: dict) -> None:
    """The bench's tables: the stage breakdown, then ours against the floor and the baseline."""
    m, o = res["machine"], res["ours"]
    hog = " with a CPU hog" if res["hog"] else ""
    print(f"{res['rate_hz']:.0f} Hz for {res['duration_s']:.0f} s{hog}, hot path {res.get('hot_path')}; "
          f"{m['cores']} cores, Linux {m['kernel']}, Python {m['python']}, rclpy {m['rclpy']}, {m['rmw']}")
    print(f"{'stage (us)':26s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>9s}")
    for k, v in o["stages_us"].items():
        print(f"{k:26s} " + " ".join(f"{fmt(v[q], '.1f'):>8s}" for q in ("p50", "p99", "p999")) + f" {fmt(v['max'], '.1f'):>9s}")
    fl = res.get("floor")
    if fl:
        r = fl["rtt_us"]
        print(f"floor (C ping-pong) rtt    {r['p50']:8.1f} {r['p99']:8.1f} {r['p999']:8.1f} {r['max']:9.1f}"
              f"   missed deadlines {fl['missed_deadlines']}")
        rat = res["ratio_ours_over_floor"]
        print("ours / floor: " + ", ".join(f"{q} {v:.2f}" for q, v in rat.items()))
    rows = [("samples published / scheduled", lambda r: f"{r['samples']} / {r['expected_samples']}"),
            ("missed deadlines (> Ts/2 late; stalls)",
             lambda r: f"{r['missed_deadlines']} ({r.get('stall_skips', 0)} stall skips)"),
            ("latency p50/p99/p99.9 us", lambda r: "/".join(fmt(r["latency_us"][k], ".0f") for k in ("p50", "p99", "p999"))),
            ("command within its sample", lambda r: f"{100 * r['same_sample_share']:.2f} %"),
            ("latency, every answer p50/p99/p99.9",
             lambda r: "/".join(fmt(r["latency_all_us"][k], ".0f") for k in ("p50", "p99", "p999"))),
            ("plant CPU % (steady) / peak RSS MB", lambda r: _cpu(r["plant"])),
            ("controller CPU % (steady) / RSS MB", lambda r: _cpu(r["controller"]))]
    base = res.get("baseline")
    print(f"{'':32s} {'ours':>22s} {'baseline' if base else '':>22s}")
    for lab, f in rows:
        print(f"{lab:32s} {f(o):>22s} {f(base) if base else '':>22s}")


def cmd_soak(args) -> int:
    from ..bench.soak import soak

    res = soak(args.duration, args.domain, args.stalls, not args.no_fault, log_dir=Path(args.out))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "soak.json").write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))
    ok = res.get("switches") == 0 and not res.get("contacts") and (args.no_fault or res.get("fault_switch_s") is not None)
    return 0 if ok else 1


def add_subcommands(sub) -> None:
    """Register ``bench`` and ``soak`` on an argparse ``sub`` (subparsers) object."""
    p = sub.add_parser("soak", help="the nominal plant under ordinary use (steps, CLI processes, optional "
                       "host stalls): spontaneous switches, stale gaps, then the 1.5 ms fault's switch time")
    p.add_argument("--duration", type=bounded(float, 10, 86400, unit="s"), default=600.0)
    p.add_argument("--stalls", type=bounded(int, 0, 10000), default=0, help="SIGSTOP/SIGCONT the controller "
                   "for 5-20 ms this many times")
    p.add_argument("--no-fault", action="store_true", help="skip the final 1.5 ms delay fault")
    p.add_argument("--domain", type=DOMAIN, default=79)
    p.add_argument("--out", default="out/soak")
    p.set_defaults(func=cmd_soak)

    p = sub.add_parser("bench", help="benchmark the real 1 kHz loop against a plain-rclpy baseline")
    p.add_argument("--duration", type=bounded(float, 1, 3600, unit="s"), default=60.0, help="seconds per run (default 60)")
    p.add_argument("--rate", type=bounded(float, 100, 20000, unit="Hz"), default=1000.0, help="sample rate in Hz (default 1000)")
    p.add_argument("--hog", action="store_true", help="run a CPU hog (busy loop) meanwhile")
    p.add_argument("--sweep", action="store_true", help="rate sweep of our loop instead")
    p.add_argument("--rates", default="1000,2000,5000,10000", help="rates of the sweep (Hz)")
    p.add_argument("--domain", type=DOMAIN, default=77, help="first ROS_DOMAIN_ID to use")
    p.add_argument("--out", default="out/bench")
    p.add_argument("--floor", default=str(DEFAULT_FLOOR), help="the C floor's run.sh (skipped if missing)")
    p.add_argument("--no-baseline", action="store_true", help="skip the plain-rclpy baseline")
    p.add_argument("--hot-path", choices=("native", "python"), default="native",
                   help="both nodes' hot_path parameter: the controller's measurement -> command path and the "
                   "plant's sleep -> publish -> wait")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
