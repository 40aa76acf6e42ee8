"""The ROS 2 subcommands of ``gimc``: ``param get|set``, ``echo``, ``monitor``, ``record``, ``demo``.

The ``ros2`` command line is not on the package registries; these do what the workflow needs
through the standard interfaces (rcl_interfaces parameter services, the service's topics).
rclpy is imported inside the handlers, so the offline subcommands work without it.

Every process started here gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the caller set
a range; the domain is ``--domain`` or ``$ROS_DOMAIN_ID``.
"""
from __future__ import annotations

import math
import sys
import threading
import time

from ..ros.topics import TOPICS, lookup
from .args import DOMAIN, bounded


def _cmd_param(args) -> int:
    from ..ros.session import RosSession, parse_value

    try:
        with RosSession(domain=args.domain, spin=False) as s:
            if args.action == "get":
                v = s.get_params(args.node, [args.name], timeout=args.timeout)[args.name]
                print(f"{args.node} {args.name} = {v!r}")
                return 0
            if args.value is None:
                print("param set needs a VALUE", file=sys.stderr)
                return 2
            d = s.describe(args.node, args.name, timeout=args.timeout)
            value = parse_value(args.value, d.type if d is not None and d.type else None)
            ok, reason = s.set_param(args.node, args.name, value, timeout=args.timeout)
            if ok:
                print(f"{args.node} {args.name} := {value!r} (accepted)")
                return 0
            print(f"{args.node}: set {args.name} {value!r} refused: {reason}", file=sys.stderr)
            return 1
    except (TimeoutError, KeyError) as e:
        print(f"gimc param: {e}", file=sys.stderr)
        return 3


def _fmt_msg(topic: str, m) -> str:
    if topic == "/diagnostics":
        return "\n".join(f"[{s.name}] level={int.from_bytes(s.level, 'little') if isinstance(s.level, bytes) else s.level}"
                         f" {s.message}: " + ", ".join(f"{kv.key}={kv.value}" for kv in s.values)
                         for s in m.status)
    if hasattr(m, "header"):
        st = m.header.stamp
        t = f"{st.sec}.{st.nanosec:09d}"
        if hasattr(m, "range"):
            return f"t={t} range={m.range:.7f} m"
        return (f"t={t} name={list(m.name)} position={list(m.position)} velocity={list(m.velocity)} "
                f"effort={list(m.effort)}")
    return str(m.data)


def _cmd_echo(args) -> int:
    from ..ros.session import RosSession

    try:
        key = lookup(args.topic).name
    except KeyError as e:
        print(f"gimc echo: {e}", file=sys.stderr)
        return 2
    n = {"count": 0}
    stop = threading.Event()

    def cb(m):
        if stop.is_set():
            return
        n["count"] += 1
        if n["count"] % args.every == 0:
            print(_fmt_msg(key, m), flush=True)
        if args.count and n["count"] >= args.count * args.every:
            stop.set()

    with RosSession(domain=args.domain) as s:
        s.subscribe(key, cb)
        try:
            stop.wait(args.timeout if args.timeout > 0 else None)
        except KeyboardInterrupt:
            pass
    if args.count and n["count"] < args.count * args.every:
        print(f"gimc echo: received {n['count']} message(s) on {key}", file=sys.stderr)
        return 1
    return 0


def _cmd_monitor(args) -> int:
    from ..ros.session import RosSession
    from .live import Live

    with RosSession(domain=args.domain) as s:
        live = Live(s)
        thr = None
        end = time.monotonic() + args.duration if args.duration > 0 else math.inf
        try:
            while time.monotonic() < end:
                if thr is None:
                    try:
                        thr = s.get_params(args.controller, ["threshold"], timeout=0.5)["threshold"]
                    except (TimeoutError, KeyError):
                        thr = None
                c = live.diag.get(args.controller, {})
                p = live.diag.get("/plant_sim", {})
                bar = ""
                if thr and math.isfinite(live.r):
                    frac = min(abs(live.r) / thr, 2.0)
                    bar = "#" * int(frac * 20) + " " * (40 - int(frac * 20))
                    bar = bar[:20] + "|" + bar[20:]
                lines = [
                    "gimc monitor   (Ctrl-C to quit)",
                    f"  t_plant    {live.t_plant:10.3f} s",
                    f"  gap        {live.true_gap * 1e3:10.4f} mm   (set-point offset "
                    f"{c.get('reference_m', math.nan) * 1e3 if isinstance(c.get('reference_m'), float) else math.nan:.3f} mm)",
                    f"  current    {live.current:10.4f} A    command {live.cmd:.4f} A",
                    f"  |r|        {abs(live.r):10.3e} m    threshold {thr if thr else math.nan:.3e} m",
                    f"  |r|/J_th   [{bar}]",
                    f"  switch     {live.switch}    active {live.active}    mode {c.get('mode', '?')}",
                    f"  controller rate {c.get('rate_hz', math.nan):7.1f} Hz  latency p50/p99 "
                    f"{c.get('latency_p50_us', math.nan):7.1f}/{c.get('latency_p99_us', math.nan):7.1f} us  "
                    f"missed {c.get('missed_samples', '?')}  step p99 {c.get('step_p99_us', math.nan):.1f} us",
                    f"  plant      rate {p.get('rate_hz', math.nan):7.1f} Hz  published {p.get('published', '?')}"
                    f"  answered {p.get('answered', '?')}  delay {p.get('delay_s', math.nan)} s  mass "
                    f"{p.get('mass_kg', math.nan)} kg",
                    f"  events     {', '.join(e.get('kind', '?') for e in live.events[-6:])}",
                ]
                sys.stdout.write("\x1b[H\x1b[2J" + "\n".join(lines) + "\n")
                sys.stdout.flush()
                time.sleep(args.period)
        except KeyboardInterrupt:
            pass
    return 0


def _cmd_record(args) -> int:
    from ..ros.session import apply_env

    apply_env(args.domain)
    from ..ros import recorder

    argv = ["recorder_node", "--out", args.out]
    for flag, v in (("--topics", args.topics), ("--duration", args.duration), ("--stats-out", args.stats_out),
                    ("--depth", args.depth)):
        if v is not None:
            argv += [flag, str(v)]
    if args.namespace:
        argv += ["--ros-args", "-r", f"__ns:={args.namespace}"]
    return recorder.main(argv)


def _cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(args)


def _cmd_up(args) -> int:
    """Both nodes with their params files, like launch/gimc.launch.py, until Ctrl-C or a node exits."""
    import os
    import signal as sig
    from pathlib import Path

    from ..ros.session import ros_env, start_node, stop_node

    params = Path(__file__).resolve().parents[2] / "params"  # a source checkout (editable install)
    if not params.is_dir():
        params = Path(sys.prefix) / "share" / "gimc_ros" / "params"  # a wheel's data files
    files = {"plant": args.plant_params or str(params / "plant_sim.yaml"),
             "controller": args.controller_params or str(params / "controller.yaml")}
    for f in files.values():
        if not Path(f).is_file():
            print(f"gimc up: params file {f!r} does not exist", file=sys.stderr)
            return 2
    env = ros_env(args.domain)
    common = ["--ros-args"] + (["-r", f"__ns:={args.ns}"] if args.ns else [])
    faults = [a for kv in args.set or () for a in ("-p", kv.replace("=", ":=", 1))]
    procs = [start_node("plant_sim_node", env, None, common + ["--params-file", files["plant"], *faults]),
             start_node("controller_node", env, None, common + ["--params-file", files["controller"]])]
    print(f"gimc up: plant_sim_node (pid {procs[0].pid}) and controller_node (pid {procs[1].pid}) in "
          f"namespace {args.ns or '/'}, ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', env.get('ROS_DOMAIN_ID', '0'))}; "
          "Ctrl-C stops both")
    try:
        while all(p.poll() is None for p in procs):
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        for s in (sig.SIGINT, sig.SIGTERM, sig.SIGHUP):  # a second signal must not cut the cleanup short
            sig.signal(s, sig.SIG_IGN)
        codes = [stop_node(p) for p in procs]
    stopped = (0, None, -2, 130, -15, 143)  # clean, or ended by the SIGINT / SIGTERM of stop_node
    bad = [(name, c) for name, c in zip(("plant_sim_node", "controller_node"), codes) if c not in stopped]
    for name, c in bad:
        print(f"gimc up: {name} exited with {c}", file=sys.stderr)
    return 1 if bad else 0


def _cmd_docs(args) -> int:
    from ..ros.docgen import write_or_check

    stale = write_or_check(args.check)
    for p in stale:
        print(f"{'stale' if args.check else 'wrote'} {p}")
    if args.check and stale:
        print("gimc docs --check: generated files differ from the specs; run `gimc docs`", file=sys.stderr)
        return 1
    return 0


# long: one argparse table of the ROS subcommands, read top to bottom
def add_subcommands(subparsers) -> None:
    """Register demo, param, echo, record, monitor and docs on an argparse ``subparsers`` object."""
    def common(p):
        p.add_argument("--domain", type=DOMAIN, default=None,
                       help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID; demo: random 100-230)")

    p = subparsers.add_parser("demo", help="start both nodes on a scenario file (default: 1 mm step at 0.3 s, "
                              "1.5 ms delay at 0.8 s), live |r| vs J_th and switches; the offline twin; "
                              "plots, metrics.json, trace.csv")
    common(p)
    p.add_argument("--out", default="out/demo", help="output directory")
    p.add_argument("--scenario-file", default=None, metavar="FILE",
                   help="the case to run live (docs/scenario-files.md; default: the shipped demo.yaml)")
    p.add_argument("--duration", type=bounded(float, 0.5, 600, unit="s"), default=None,
                   help="plant seconds to run (default: the scenario's duration_s)")
    p.add_argument("--timing", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--rt-priority", type=bounded(int, 0, 99), default=50,
                   help="SCHED_FIFO priority for both nodes (0: normal scheduling; refused "
                        "without CAP_SYS_NICE, then the nodes run normally and log it)")
    p.set_defaults(func=_cmd_demo)

    p = subparsers.add_parser("param", help="get/set a node parameter via the parameter services")
    common(p)
    p.add_argument("action", choices=("get", "set"))
    p.add_argument("node", help="e.g. /controller or /plant_sim")
    p.add_argument("name")
    p.add_argument("value", nargs="?")
    p.add_argument("--timeout", type=bounded(float, 0, 600, lo_open=True, unit="s"), default=5.0)
    p.set_defaults(func=_cmd_param)

    p = subparsers.add_parser("echo", help="print a project topic: " + ", ".join(TOPICS))
    common(p)
    p.add_argument("topic")
    p.add_argument("--count", type=bounded(int, 0, 10**9), default=0, help="stop after N printed messages")
    p.add_argument("--every", type=bounded(int, 1, 10**6), default=1, help="print every N-th message")
    p.add_argument("--timeout", type=bounded(float, 0, 86400, unit="s"), default=0.0,
                   help="give up after S seconds (0: never)")
    p.set_defaults(func=_cmd_echo)

    p = subparsers.add_parser("record", help="record every message of the service's topics to a rosbag2 "
                              "bag (MCAP), as recorder_node does")
    common(p)
    p.add_argument("--out", required=True, help="bag directory to create (must not exist)")
    p.add_argument("--topics", default=None, help="comma-separated topics (default: all)")
    p.add_argument("--duration", type=bounded(float, 0, 86400, lo_open=True, unit="s"), default=None, metavar="S",
                   help="stop after S seconds")
    p.add_argument("--stats-out", default=None, metavar="PATH", help="per-topic counts as JSON at exit")
    p.add_argument("--depth", type=bounded(int, 1, 1_000_000), default=None, help="history kept per 1 kHz topic (default 2000)")
    p.add_argument("--namespace", default=None, help="record the rig in this namespace, e.g. /rig2")
    p.set_defaults(func=_cmd_record)

    p = subparsers.add_parser("monitor", help="live text view of gap, current, |r| vs J_th, mode")
    common(p)
    p.add_argument("--controller", default="/controller")
    p.add_argument("--period", type=bounded(float, 0.01, 60, unit="s"), default=0.2)
    p.add_argument("--duration", type=bounded(float, 0, 86400, unit="s"), default=0.0,
                   help="stop after S seconds (0: never)")
    p.set_defaults(func=_cmd_monitor)

    p = subparsers.add_parser("up", help="start both nodes with their params files (what "
                              "launch/gimc.launch.py does, for pip installs)")
    common(p)
    p.add_argument("--ns", default="", help="namespace of the rig, e.g. /rig2")
    p.add_argument("--plant-params", default=None, help="plant params file (default params/plant_sim.yaml)")
    p.add_argument("--controller-params", default=None, help="controller params file (default params/controller.yaml)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="a plant parameter, e.g. delay_s=0.0015")
    p.set_defaults(func=_cmd_up)

    p = subparsers.add_parser("docs", help="write params/*.yaml, docs/parameters.md and docs/topics.md "
                              "from the parameter specs and the topic table")
    p.add_argument("--check", action="store_true", help="only check; exit 1 if a file has drifted")
    p.set_defaults(func=_cmd_docs)
