"""``gimc soak``: the nominal plant under ordinary use, as a new user would run it, counting
spontaneous switches (the live-loop and detection issues' outcome figures).

The nodes start as ``ros2 run`` starts them (the console scripts with the shipped params files,
no extra flags). Every ``step_every_s`` the reference toggles between 0 and +1 mm; every
``cli_every_s`` a short-lived rclpy process (``gimc param get``) starts beside them. With
``stalls`` N, the controller process is also stopped (SIGSTOP) for 5-20 ms N times at random
instants (SIGCONT after): a host stall, which must not read as a plant fault. At the end, with
``fault``, the 1.5 ms delay is injected and the time to the switch measured; then, once the loop is back on K0, the same for Table II
(the lighter ball and its delay).

Reported: switch edges on the nominal plant (the controller's /diagnostics ``switches``: on and off
edges), contacts (the ball left its levitation), stale events (no measurement for 10 ms), the
plant's largest tick lateness and stall skips, the controller's missed samples and evidence holds,
and the fault's switch time (request accepted -> active_controller leaves K0).
"""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from ..control.plant import NOMINAL, PERTURBED_DELAY_S, PERTURBED_MASS_KG, STABILITY_DELAY_S
from ..ros.session import RosSession, diag_values, ros_env, stop_node

ROOT = Path(__file__).resolve().parents[2]


def _exe(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def soak(duration_s: float, domain: int, stalls: int = 0, fault: bool = True, step_every_s: float = 5.0,
         cli_every_s: float = 10.0, seed: int = 1, log_dir: Path | None = None) -> dict:
    """Run the scenario; returns the counts (see the module docstring)."""
    rng = random.Random(seed)
    env = ros_env(domain)
    log_dir = Path(log_dir or "out/soak")
    log_dir.mkdir(parents=True, exist_ok=True)
    procs = [subprocess.Popen([_exe("plant_sim_node"), "--ros-args", "--params-file", str(ROOT / "params/plant_sim.yaml")],
                              env=env, stdout=open(log_dir / "plant.log", "w"), stderr=subprocess.STDOUT,
                              start_new_session=True),
             subprocess.Popen([_exe("controller_node"), "--ros-args", "--params-file", str(ROOT / "params/controller.yaml")],
                              env=env, stdout=open(log_dir / "controller.log", "w"), stderr=subprocess.STDOUT,
                              start_new_session=True)]
    diag: dict = {}
    events: list = []
    res = {"duration_s": duration_s, "stalls_injected": 0, "cli_processes": 0, "steps": 0}
    try:
        with RosSession("gimc_soak", domain=domain) as s:
            s.subscribe("/diagnostics", lambda m: [diag.__setitem__(st.name.split(":")[0], diag_values(st)) for st in m.status])
            s.subscribe("events", lambda m: events.append(json.loads(m.data)))
            active = []
            s.subscribe("active_controller", lambda m: active.append((time.monotonic(), m.data)))
            if not s.wait_for(lambda: "/controller" in diag and diag["/controller"].get("received", 0) > 1000, 60):
                raise RuntimeError("the loop did not start")
            _ordinary_use(s, procs[1], env, duration_s, stalls, step_every_s, cli_every_s, rng, res)
            s.set_param("/controller", "reference_m", 0.0)
            time.sleep(2.0)
            res.update(_counts(diag, events))
            if fault:
                res["fault_switch_s"] = _fault(s, active)
                res["table2_switch_s"] = _table2(s, active)
    finally:
        res["node_exit_codes"] = [stop_node(p) for p in procs]
    return res


def _ordinary_use(s, ctl, env, duration_s, stalls, step_every_s, cli_every_s, rng, res) -> None:
    t0 = time.monotonic()
    stall_at = sorted(rng.uniform(5.0, duration_s - 1.0) for _ in range(stalls))
    next_step, next_cli, ref = t0 + step_every_s, t0 + cli_every_s, 0.0
    while (now := time.monotonic()) - t0 < duration_s:
        if now >= next_step:
            ref = 0.001 if ref == 0.0 else 0.0
            s.set_param("/controller", "reference_m", ref)
            res["steps"] += 1
            next_step += step_every_s
        if now >= next_cli:
            subprocess.Popen([_exe("gimc"), "param", "get", "/plant_sim", "mass_kg"], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            res["cli_processes"] += 1
            next_cli += cli_every_s
        if stall_at and now - t0 >= stall_at[0]:
            stall_at.pop(0)
            os.kill(ctl.pid, signal.SIGSTOP)
            time.sleep(rng.uniform(0.005, 0.020))
            os.kill(ctl.pid, signal.SIGCONT)
            res["stalls_injected"] += 1
        time.sleep(0.002)


def _counts(diag: dict, events: list) -> dict:
    c, p = diag.get("/controller", {}), diag.get("/plant_sim", {})
    return {"switches": int(c.get("switches", -1)), "stale_events": int(c.get("stale_events", -1)),
            "lost_peer_events": int(c.get("lost_peer_events", -1)), "missed_samples": int(c.get("missed_samples", -1)),
            "evidence_holds": int(c.get("evidence_holds", -1)),
            "held_fraction": float(c.get("held_samples", 0)) / max(1.0, float(c.get("received", 1))),
            "contacts": [e for e in events if e.get("kind") in ("touch", "drop")],
            "plant_stalls": sum(1 for e in events if e.get("kind") == "stall"),
            "late_command_events": sum(1 for e in events if e.get("kind") == "late_command"),
            "late_commands": int(p.get("late_commands", -1)), "own_stalls": int(c.get("own_stalls", -1)),
            "plant_max_tick_lateness_ms": p.get("max_tick_lateness_us", float("nan")) * 1e-3,
            "received": int(c.get("received", 0))}


def _fault(s, active: list) -> float | None:
    """The 1.5 ms delay on: wall time from the accepted request to active_controller leaving K0
    (None: not within 3 s)."""
    s.set_param("/plant_sim", "delay_s", STABILITY_DELAY_S)
    t0 = time.monotonic()
    ok = s.wait_for(lambda: any(t > t0 and n != "K0" for t, n in active), 3.0, 0.001)
    return min(t for t, n in active if t > t0 and n != "K0") - t0 if ok else None


def _table2(s, active: list, back_s: float = 15.0) -> float | None:
    """After the delay fault: the delay off, back on K0 (the evidence rule probes it), then Table
    II's mass and delay at once: wall time to active_controller K (None: not within 3 s, or
    never back on K0 within ``back_s``)."""
    s.set_param("/plant_sim", "delay_s", 0.0)
    t0 = time.monotonic()
    if not s.wait_for(lambda: any(t > t0 and n == "K0" for t, n in active), back_s, 0.01):
        return None
    time.sleep(1.0)
    s.set_param("/plant_sim", "mass_kg", PERTURBED_MASS_KG)
    t1 = time.monotonic()
    s.set_param("/plant_sim", "delay_s", PERTURBED_DELAY_S)
    ok = s.wait_for(lambda: any(t > t1 and n != "K0" for t, n in active), 3.0, 0.001)
    s.set_param("/plant_sim", "mass_kg", NOMINAL.mass_kg)
    s.set_param("/plant_sim", "delay_s", 0.0)
    return min(t for t, n in active if t > t1 and n != "K0") - t1 if ok else None

