"""``gimc``: the project's command line (one parser; the ROS commands import rclpy lazily).

    gimc design [--json] [--no-write]      synthesise K0, K; calibrate J_th; write the artefact
    gimc sim --list | --scenario NAME|all --out DIR   the paper's experiments, offline
    gimc latency [--json]                   the timing model: latency budget study
    gimc bench-step [--steps N]             p50/p99 time of one GIMC step
    gimc study NAME|all --out DIR           scenarios, switching, calibration, faults, sweep, bode
    gimc bench [--duration S] [--rate HZ] [--hog] [--sweep] [--json]   the real loop, stage by stage
    gimc demo | param | echo | monitor | record | docs    the ROS 2 service (see README)
"""
from __future__ import annotations

import argparse
import signal

from . import bench, offline, ros_commands


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gimc", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    offline.add_subcommands(sub)
    bench.add_subcommands(sub)
    ros_commands.add_subcommands(sub)
    return ap


def _interrupt(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv=None) -> int:
    """SIGTERM and SIGHUP (``timeout``, ``kill``, a closed terminal) stop a command as Ctrl-C
    does: the nodes that ``up``, ``demo``, ``bench`` and ``soak`` started run in their own
    process groups, and only the commands' Ctrl-C cleanup stops them. An ignored SIGINT (a
    script's ``&``) is restored, so the nodes do not inherit it."""
    args = build_parser().parse_args(argv)
    for s in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, _interrupt)
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # started as `gimc ... &` from a script:
        signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C works, and the nodes inherit it
    return int(args.func(args) or 0)
