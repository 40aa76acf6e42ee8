"""``gimc demo``'s outputs: the loop sample by sample from the nodes' own traces
(:mod:`gimc_ros.sim.trace`), its metrics by the simulator's :func:`metrics`, the offline twin of
the same scenario file and how far the two are apart; trace.csv, metrics.json, demo.png."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from ..control.plant import NOMINAL, TS_S
from ..sim import trace as sample_trace
from ..sim.schedule import sample_of

TRACE_COLUMNS = ("k", "t_s", "y_m", "gap_m", "current_A", "command_A", "r", "f_m", "switch_on", "fault")


def reference_series(spec, n: int) -> np.ndarray:
    """The reference offset per sample from the scenario's reference_m events (their samples by
    :func:`sample_of`, as the controller applies them)."""
    ref = np.zeros(n)
    for t, name, value in spec.timed_events():
        if name == "reference_m":
            ref[sample_of(t):] = value
    return ref


def first_fault_sample(spec) -> int | None:
    ks = [sample_of(t) for t, name, _ in spec.timed_events() if name != "reference_m"]
    return min(ks) if ks else None


def loop_trace(out: Path, spec) -> dict:
    """The plant's and the controller's traces joined on the stamp, with the reference and the
    fault flag; raises FileNotFoundError if a node wrote none."""
    j = sample_trace.join(sample_trace.read(out / "plant_trace.csv"), sample_trace.read(out / "controller_trace.csv"))
    n = len(j["k"])
    j["t_s"] = j["k"] * TS_S
    j["ref_m"] = reference_series(spec, n)
    kf = first_fault_sample(spec)
    j["fault"] = (j["k"] >= kf) if kf is not None else np.zeros(n, dtype=bool)
    return j


def write_trace_csv(path: Path, j: dict) -> None:
    """One row per plant sample, floats as ``repr``: lockstep runs of one case are byte-identical
    (also what ``gimc study calibration --recording`` reads: columns ``r`` and ``fault``)."""
    cols = {"k": j["k"], "t_s": j["t_s"], "y_m": j["y_m"], "gap_m": j["gap_m"], "current_A": j["current_A"],
            "command_A": j["command_A"], "r": j["r_m"], "f_m": j["f_m"], "switch_on": j["switch_on"], "fault": j["fault"]}
    with open(path, "w") as fh:
        fh.write(",".join(TRACE_COLUMNS) + "\n")
        for i in range(len(j["k"])):
            row = [str(int(cols["k"][i])), repr(float(cols["t_s"][i]))]
            row += [repr(float(cols[c][i])) for c in TRACE_COLUMNS[2:8]]
            sw = cols["switch_on"][i]
            row += ["" if sw != sw else str(int(sw)), str(int(bool(cols["fault"][i])))]
            fh.write(",".join(row) + "\n")


def live_metrics(j: dict, spec, events: list) -> dict:
    from ..sim.closedloop import Trace, metrics

    sw = np.nan_to_num(j["switch_on"], nan=0.0) > 0.5
    tr = Trace(j["t_s"], j["gap_m"], NOMINAL.gap_op_m + j["ref_m"], j["current_A"], j["command_A"],
               np.nan_to_num(j["r_m"]), np.nan_to_num(j["f_m"]), sw, [], 0)
    m = metrics(tr, spec.to_scenario())
    touched = [e for e in events if e.get("kind") in ("touch", "drop")]
    m["levitated"] = bool(m["levitated"] and not touched)
    m["contact_events"] = touched
    m["samples"] = int(len(j["k"]))
    m["answered_samples"] = int(np.count_nonzero(j["answered"]))
    m["peak_abs_r"] = float(np.nanmax(np.abs(j["r_m"]))) if np.any(j["answered"]) else None
    return m


def offline_twin(spec, thr: float, latency_s: float, n: int):
    """The offline simulation of the same scenario file (GIMC with the detector, the node's
    defaults) with the given timing model; its first n samples."""
    from ..control.design import GimcDesign
    from ..sim.closedloop import simulate

    return simulate(GimcDesign.build(), "GIMC_detector", spec.to_scenario(), thr, latency_s=latency_s,
                    noise_std_m=spec.noise_std_m, seed=spec.seeds[0], wire_float32=True)


def compare(j: dict, tr) -> dict:
    """How far the live loop is from its offline twin, sample by sample."""
    n = min(len(j["k"]), len(tr.t_s))
    k = j["k"][:n]
    ok = j["answered"][:n] & (k < len(tr.t_s))
    kk = k[ok]
    d_gap = np.abs(j["gap_m"][:n][ok] - tr.gap_m[kk])
    d_cmd = np.abs(j["command_A"][:n][ok] - tr.command_A[kk])
    live_sw = [int(x) for x in kk[np.flatnonzero(np.diff(j["switch_on"][:n][ok]) != 0) + 1]]
    off_sw = [int(i) + 1 for i in np.flatnonzero(np.diff(tr.switch.astype(int)) != 0)]
    return {"compared_samples": int(len(kk)), "max_abs_gap_diff_m": float(d_gap.max()) if len(kk) else None,
            "max_abs_command_diff_A": float(d_cmd.max()) if len(kk) else None,
            "live_switch_samples": live_sw, "offline_switch_samples": off_sw}


def report(out: Path, spec, thr: float, duration_s: float, timing: str, live, codes) -> int:
    """Write trace.csv, metrics.json, demo.png; 1 if the ball was not kept levitated or a node
    wrote no trace."""
    try:
        j = loop_trace(out, spec)
    except (FileNotFoundError, IndexError, ValueError) as e:
        print(f"gimc demo: no complete node traces in {out} ({e}); see the logs there", file=sys.stderr)
        return 1
    m = {"scenario": spec.name, "timing": timing, "duration_s": duration_s, "threshold_m": thr,
         "node_exit_codes": codes, "diagnostics": live.diag if live else {}}
    m.update(live_metrics(j, spec, live.events if live else []))
    if timing == "lockstep":
        lat = spec.latency_s
    else:
        p50 = (live.diag if live else {}).get("/plant_sim", {}).get("latency_p50_us")
        lat = round(float(p50) * 1e-6, 4) if isinstance(p50, float) and math.isfinite(p50) else 0.0
    tr = offline_twin(spec, thr, lat, len(j["k"]))
    m["offline"] = {"latency_s": lat, **compare(j, tr),
                    "switch_times_s": [float(tr.t_s[i + 1]) for i in np.flatnonzero(np.diff(tr.switch.astype(int)) == 1)]}
    write_trace_csv(out / "trace.csv", j)
    (out / "metrics.json").write_text(json.dumps(m, indent=2, default=_json_default))
    _plot(j, tr, m, out)
    print(f"wrote {out / 'metrics.json'}, {out / 'demo.png'}, {out / 'trace.csv'}")
    print(json.dumps({k: m[k] for k in ("levitated", "switch_times_s", "max_abs_deviation_m", "final_rms_error_m",
                                        "samples", "answered_samples") if k in m}))
    o = m["offline"]
    print(f"offline twin (latency {o['latency_s'] * 1e3:.2f} ms): max |gap live - offline| "
          f"{o['max_abs_gap_diff_m']:.3e} m over {o['compared_samples']} samples; switches live at samples "
          f"{o['live_switch_samples']}, offline {o['offline_switch_samples']}")
    if not m.get("levitated"):
        print("gimc demo: the ball did not stay levitated (see metrics.json)", file=sys.stderr)
        return 1
    if any(c not in (0, None) for c in codes):
        print(f"gimc demo: a node exited with {codes} (plant, controller): see the logs in {out}", file=sys.stderr)
        return 1
    return 0


def _json_default(o):
    try:
        return o.tolist()
    except AttributeError:
        return repr(o)


def _plot(j: dict, tr, m: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    ax[0].plot(j["t_s"], j["gap_m"] * 1e3, label="gap (ROS service)")
    ax[0].plot(tr.t_s, tr.gap_m * 1e3, "--", label=f"offline twin (latency {m['offline']['latency_s'] * 1e3:.2f} ms)")
    ax[0].set_ylabel("gap [mm]")
    ax[0].legend()
    ax[1].semilogy(j["t_s"], np.abs(j["r_m"]) + 1e-12, lw=0.6, label="|r|")
    ax[1].axhline(m["threshold_m"], color="r", label="J_th")
    for t in m.get("switch_times_s", []):
        ax[1].axvline(t, color="g", lw=0.8)
    ax[1].set_ylabel("|r| [m]")
    ax[1].legend()
    ax[2].plot(j["t_s"], j["current_A"])
    ax[2].set_ylabel("coil current [A]")
    ax[2].set_xlabel("plant time [s]")
    ax[0].set_title(f"gimc demo: {m['scenario']} ({m['timing']})")
    fig.tight_layout()
    fig.savefig(out / "demo.png", dpi=110)
    plt.close(fig)
