"""``gimc demo``: both nodes as processes, the 1 mm step, the 1.5 ms delay, the switch, live."""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

from ..control.plant import NOMINAL, STABILITY_DELAY_S
from ..ros.session import RosSession, ros_env, start_node, stop_node
from .live import Live


def run_demo(args) -> int:
    """The demo: start the nodes, step, fault, watch; write metrics.json, demo.png, trace.csv."""
    import random

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    domain = args.domain if args.domain is not None else int(os.environ.get("ROS_DOMAIN_ID", random.randint(100, 230)))
    env = ros_env(domain)
    plant_args = ["--ros-args", "-p", f"timing:={args.timing}", "-p", "true_state_every:=5",
                  "-p", f"rt_priority:={args.rt_priority}"]
    ctl_args = ["--ros-args", "-p", f"rt_priority:={args.rt_priority}"]
    print(f"gimc demo: ROS_DOMAIN_ID={domain}, LOCALHOST discovery, timing={args.timing}, logs in {out}")
    procs = [start_node("plant_sim_node", env, out / "plant_sim.log", plant_args),
             start_node("controller_node", env, out / "controller.log", ctl_args)]
    interrupted, rc, metrics, live = False, 0, {}, None
    try:
        with RosSession("gimc_demo", domain=domain) as s:
            live = Live(s, record=True, fast_extras=False)
            thr = s.get_params("/controller", ["threshold"], timeout=20.0)["threshold"]
            print(f"threshold J_th = {thr:.3e} m")
            times = _run_case(s, live, thr, args.duration)
            if times is None:
                return 1
            metrics = _demo_metrics(live, thr, *times, args)
    except KeyboardInterrupt:
        interrupted = True
        print("\ngimc demo: interrupted, stopping the nodes")
    except (TimeoutError, KeyError) as e:
        print(f"gimc demo: {e}", file=sys.stderr)
        rc = 1
    finally:
        codes = [stop_node(p) for p in procs]
    if metrics:
        metrics["node_exit_codes"] = codes
        _write_outputs(metrics, live, out)
        if not metrics.get("levitated"):
            print("gimc demo: the ball did not stay levitated (see metrics.json)", file=sys.stderr)
            rc = rc or 1
    return 130 if interrupted else rc


def _run_case(s: RosSession, live: Live, thr: float, duration_s: float):
    """Wait for levitation, command the step, inject the delay 0.5 s later, print |r| and the
    switches; returns (t_step, t_fault) in plant time, or None if the ball never levitated."""
    if not s.wait_for(lambda: live.t_plant > 0.3, 30.0):
        print("gimc demo: the plant did not start", file=sys.stderr)
        return None
    if abs(live.true_gap - NOMINAL.gap_op_m) > 0.5e-3:
        print(f"gimc demo: ball not levitating (gap {live.true_gap * 1e3:.3f} mm)", file=sys.stderr)
        return None
    print(f"ball levitating at {live.true_gap * 1e3:.3f} mm; commanding the 1 mm step")
    ok, reason = s.set_param("/controller", "reference_m", 0.001)
    t_step = live.t_plant
    print(f"  t={t_step:7.3f} s  reference_m := 0.001 ({'accepted' if ok else reason})")
    t_fault, n_switch, last_print = None, 0, 0.0
    while live.t_plant - t_step < duration_s:
        t = live.t_plant
        if t_fault is None and t - t_step >= 0.5:
            ok, reason = s.set_param("/plant_sim", "delay_s", STABILITY_DELAY_S)
            t_fault = live.t_plant
            print(f"  t={t_fault:7.3f} s  delay_s := {STABILITY_DELAY_S} ({'accepted' if ok else reason})")
        while n_switch < len(live.switch_log):
            ts, name = live.switch_log[n_switch]
            n_switch += 1
            if not ts >= 0 or n_switch == 1 and name == "K0":  # the latched initial state
                continue
            print(f"  t={ts:7.3f} s  SWITCH -> active controller {name}")
        if time.monotonic() - last_print > 0.1:
            last_print = time.monotonic()
            r = abs(live.r)
            print(f"  t={t:7.3f} s  gap {live.true_gap * 1e3:7.4f} mm  |r| {r:.3e} {'>' if r > thr else ' '} J_th "
                  f"{thr:.3e}  {live.active}", flush=True)
        time.sleep(0.01)
    return t_step, t_fault


def _write_outputs(metrics: dict, live: Live, out: Path) -> None:
    _demo_plots(metrics.pop("_traces"), metrics, out)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=_json_default))
    t_fault = metrics.get("fault_time_s")
    with open(out / "trace.csv", "w") as fh:  # for `gimc study calibration --recording`
        fh.write("t_s,r,fault\n")
        for t, r in live.rec_r:
            fh.write(f"{t:.6f},{r:.9e},{int(t_fault is not None and t >= t_fault)}\n")
    print(f"wrote {out / 'metrics.json'}, {out / 'demo.png'}, {out / 'trace.csv'}")
    print(json.dumps({k: metrics[k] for k in ("levitated", "switch_times_s", "max_abs_deviation_m",
                                              "final_rms_error_m") if k in metrics}))


def _json_default(o):
    try:
        return o.tolist()
    except AttributeError:
        return repr(o)


def _demo_metrics(live: Live, thr: float, t_step: float, t_fault, args) -> dict:
    """The live run's metrics, computed by the simulator's own :func:`metrics` on a Trace built
    from the recorded topics, plus the offline simulation of the same case for comparison."""
    import numpy as np

    from ..sim.closedloop import STEP_M, Scenario, Trace, metrics

    st = np.array(live.rec_state) if live.rec_state else np.zeros((0, 3))
    r = np.array(live.rec_r) if live.rec_r else np.zeros((0, 2))
    switches = [(t, n) for t, n in live.switch_log if t >= 0]
    X = NOMINAL.gap_op_m
    sc = Scenario("demo", "demo", t_step + args.duration, t_step,
                  [(t_fault, "delay_s", STABILITY_DELAY_S)] if t_fault is not None else [], t_step)
    touched = [e for e in live.events if e.get("kind") in ("touch", "drop")]
    m = {"threshold_m": thr, "step_time_s": t_step, "fault_time_s": t_fault,
         "active_controller_log": switches, "samples_recorded": int(len(st)),
         "diagnostics": live.diag, "_traces": {"state": st, "r": r}}
    if len(st) > 1:
        t = st[:, 0]
        on = np.zeros(len(t), dtype=bool)  # switch on (q applied) from active_controller
        for ts, name in switches:
            on[t >= ts] = name in ("K0->K", "K")
        r_at = np.interp(t, r[:, 0], r[:, 1]) if len(r) else np.zeros(len(t))
        tr = Trace(t, st[:, 1], np.where(t >= t_step, X + STEP_M, X), st[:, 2], st[:, 2], r_at,
                   np.zeros(len(t)), on, [], 0)
        mk = metrics(tr, sc)
        m.update({k: mk[k] for k in ("levitated", "max_abs_deviation_m", "final_rms_error_m",
                                     "switch_times_s", "oscillating")})
        m["levitated"] = bool(m["levitated"] and not touched)
        m["peak_abs_r"] = float(np.max(np.abs(r[:, 1]))) if len(r) else None
    else:
        m.update({"levitated": False, "max_abs_deviation_m": None, "final_rms_error_m": None,
                  "switch_times_s": [], "peak_abs_r": None})
    m["contact_events"] = touched
    # the offline simulation of the same case, for comparison
    try:
        from ..control.design import GimcDesign
        from ..sim.closedloop import simulate

        lat = live.diag.get("/plant_sim", {}).get("latency_p50_us", 0.0)
        lat = float(lat) * 1e-6 if isinstance(lat, float) and math.isfinite(lat) else 0.0
        ctl = GimcDesign.build()
        tr = simulate(ctl, "GIMC_detector", sc, thr, latency_s=round(lat, 4))
        m["_traces"]["offline"] = np.column_stack([tr.t_s, tr.gap_m])
        m["offline_latency_s"] = round(lat, 4)
        sw = np.flatnonzero(np.diff(tr.switch.astype(int)) == 1)
        m["offline_switch_times_s"] = [float(tr.t_s[i + 1]) for i in sw]
    except Exception as e:  # noqa: BLE001 - the comparison is a bonus
        m["offline_error"] = repr(e)
    return m


def _demo_plots(tr: dict, m: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    st, r = tr["state"], tr["r"]
    fig, ax = plt.subplots(3, 1, figsize=(9, 9), sharex=False)
    if len(st):
        ax[0].plot(st[:, 0], st[:, 1] * 1e3, label="gap (ROS service)")
    if "offline" in tr:
        ax[0].plot(tr["offline"][:, 0], tr["offline"][:, 1] * 1e3, "--", label="offline simulation")
    for a in ax[:1]:
        if m.get("step_time_s") is not None:
            a.axvline(m["step_time_s"], color="k", lw=0.5)
        if m.get("fault_time_s") is not None:
            a.axvline(m["fault_time_s"], color="r", lw=0.5, label="delay 1.5 ms")
    ax[0].set_ylabel("gap [mm]")
    ax[0].legend()
    if len(r) and len(st):
        # r has no stamp: each value is placed at the plant time of the latest true_state
        ax[1].semilogy(r[:, 0], np.abs(r[:, 1]) + 1e-12, lw=0.6, label="|r|")
    ax[1].axhline(m["threshold_m"], color="r", label="J_th")
    for t in m.get("switch_times_s", []):
        ax[1].axvline(t, color="g", lw=0.8)
    ax[1].set_ylabel("|r| [m]")
    ax[1].legend()
    if len(st):
        ax[2].plot(st[:, 0], st[:, 2])
    ax[2].set_ylabel("coil current [A]")
    ax[2].set_xlabel("plant time [s]")
    fig.tight_layout()
    fig.savefig(out / "demo.png", dpi=110)
    plt.close(fig)
