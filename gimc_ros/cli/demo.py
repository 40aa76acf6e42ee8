"""``gimc demo``: both nodes as processes running a scenario file live (default: the 1 mm step,
then the 1.5 ms delay, the switch), watched on the topics; the offline twin of the same file
beside it. Writes metrics.json, demo.png and trace.csv (docs/scenario-files.md)."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from ..ros.session import RosSession, ros_env, start_node, stop_node
from .live import Live

DEMO_SCENARIO = "demo"  #: the shipped scenario the demo runs without --scenario-file


def _node_args(args, spec, path: Path, out: Path, duration_s: float):
    plant = ["--duration", repr(duration_s), "--trace-out", str(out / "plant_trace.csv"), "--ros-args",
             "-p", f"timing:={args.timing}", "-p", "true_state_every:=5", "-p", f"rt_priority:={args.rt_priority}",
             "-p", f"scenario_file:={path}", "-p", f"seed:={spec.seeds[0]}",
             "-p", "wait_for_subscribers:=2"]  # the controller and the demo's own session
    if args.timing == "lockstep":  # the offline timing model, exactly
        plant += ["-p", f"lockstep_latency_s:={spec.latency_s!r}", "-p", "lockstep_timeout_s:=2.0"]
    ctl = ["--trace-out", str(out / "controller_trace.csv"), "--ros-args",
           "-p", f"rt_priority:={args.rt_priority}", "-p", f"scenario_file:={path}"]
    return plant, ctl


def run_demo(args) -> int:
    """Start the nodes on the scenario, watch until the plant has run it, then write the outputs."""
    import random

    from ..experiments.scenarios import SCENARIO_DIR
    from ..ros.scenario_file import ScenarioFileError, load_scenario_file

    path = Path(args.scenario_file) if args.scenario_file else SCENARIO_DIR / f"{DEMO_SCENARIO}.yaml"
    try:
        spec = load_scenario_file(path)
    except ScenarioFileError as e:
        print(f"gimc demo: {e}", file=sys.stderr)
        return 2
    duration_s = args.duration if args.duration is not None else spec.duration_s
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for f in ("plant_trace.csv", "controller_trace.csv"):
        (out / f).unlink(missing_ok=True)
    domain = args.domain if args.domain is not None else int(os.environ.get("ROS_DOMAIN_ID", random.randint(100, 230)))
    plant_args, ctl_args = _node_args(args, spec, path.resolve(), out, duration_s)
    print(f"gimc demo: scenario {spec.name!r} ({spec.description}), {duration_s:g} s, timing={args.timing}, "
          f"ROS_DOMAIN_ID={domain}, LOCALHOST discovery, logs in {out}")
    env = ros_env(domain)
    interrupted, rc, live, procs = False, 0, None, []
    try:
        with RosSession("gimc_demo", domain=domain) as s:
            # subscribed before the nodes start: the plant holds sample 0 for this session too
            live = Live(s, record=False, fast_extras=False, count_gap=True)
            procs = [start_node("plant_sim_node", env, out / "plant_sim.log", plant_args),
                     start_node("controller_node", env, out / "controller.log", ctl_args)]
            thr = s.get_params("/controller", ["threshold"], timeout=20.0)["threshold"]
            print(f"threshold J_th = {thr:.3e} m")
            rc = _watch(s, live, thr, procs[0], duration_s, args.timing)
    except KeyboardInterrupt:
        interrupted = True
        print("\ngimc demo: interrupted, stopping the nodes")
    except (TimeoutError, KeyError) as e:
        print(f"gimc demo: {e}", file=sys.stderr)
        rc = 1
    finally:
        codes = [stop_node(p) for p in procs]
    if interrupted:
        return 130
    if rc:
        return rc
    from .demo_report import report

    return report(out, spec, thr, duration_s, args.timing, live, codes)


def _watch(s: RosSession, live: Live, thr: float, plant, duration_s: float, timing: str) -> int:
    """Print the plant time, gap, |r| and every switch until the plant has run ``duration_s``
    (it stops itself); 1 if it never started or hung."""
    if not s.wait_for(lambda: live.t_plant >= 0.0, 30.0):
        print("gimc demo: the plant did not start", file=sys.stderr)
        return 1
    budget_s = 30.0 + duration_s * (20.0 if timing == "lockstep" else 1.5)
    t_end = time.monotonic() + budget_s
    seen = [0, 0]  # events and switches printed so far
    last_print = 0.0
    while plant.poll() is None:
        if time.monotonic() > t_end:
            print(f"gimc demo: the plant did not finish {duration_s:g} s within {budget_s:.0f} s", file=sys.stderr)
            return 1
        _print_new(live, seen)
        if time.monotonic() - last_print > 0.1:
            last_print = time.monotonic()
            r = abs(live.r)
            print(f"  t={live.t_plant:7.3f} s  gap {live.true_gap * 1e3:7.4f} mm  |r| {r:.3e} "
                  f"{'>' if r > thr else ' '} J_th {thr:.3e}  {live.active}", flush=True)
        time.sleep(0.01)
    time.sleep(0.1)  # the controller answers the last sample (before its lost-peer timeout)
    _print_new(live, seen)
    return 0


def _print_new(live: Live, seen: list) -> None:
    """The plant's parameter and contact events and the switches not printed yet."""
    while seen[0] < len(live.events):
        e = live.events[seen[0]]
        seen[0] += 1
        if e.get("kind") in ("param", "touch", "drop"):
            print(f"  t={e.get('t_s', 0.0):7.3f} s  plant {e}")
    while seen[1] < len(live.switch_log):
        ts, name = live.switch_log[seen[1]]
        seen[1] += 1
        if ts >= 0 and not (seen[1] == 1 and name == "K0"):  # not the latched initial state
            why = "  (no measurements: lost peer, coil off; at the end: the plant has stopped)" if name == "SAFE" else ""
            print(f"  t={ts:7.3f} s  SWITCH -> active controller {name}{why}", flush=True)
