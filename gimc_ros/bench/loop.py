"""``gimc bench``: the 1 kHz loop of the real nodes against a plain-rclpy baseline, same probes.

For each implementation ("ours": ``plant_sim_node`` + ``controller_node``; "baseline":
:mod:`gimc_ros.bench_baseline`) the two nodes run as separate processes over real DDS (LOCALHOST
discovery, a domain of their own) for ``--duration`` seconds at ``--rate`` Hz, one after the
other, and each writes its probes at exit:

* plant: the lateness of every tick against the ideal schedule t0 + k Ts (period error), and the
  latency from each measurement's stamp to the arrival of the command answering it;
* controller: the compute time of every control step.

CPU time and peak RSS of each process come from ``os.wait4``. The probes are not identical in
one respect, and it favours the baseline: our plant measures latency and lateness from the
*scheduled* instant t0 + k Ts, the baseline from the moment its timer callback runs (it
stamps each measurement then, as its users do), so its own lateness is not in its latency. A deadline is *missed* when a tick
starts more than half a period late. Figures are reported as p50 / p99 / p99.9 / max and as
ratios ours / baseline; on these shared 2-core machines ratios from one run are what counts.

At rates above 1 kHz (``--sweep``) the plant still advances one 1 ms sample per tick, so the
simulation runs faster than real time: the figures are about the loop's timing only.
"""
from __future__ import annotations

import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..ros.session import ros_env

#: SCHED_FIFO priority asked for by our nodes (refused gracefully, and logged, without the right);
#: $GIMC_BENCH_RT_PRIORITY overrides it (0 = normal scheduling)
RT_PRIORITY = int(os.environ.get("GIMC_BENCH_RT_PRIORITY", "20"))


def _commands(kind: str, duration: float, rate: float, tmp: Path) -> tuple[list, list]:
    py = sys.executable
    if kind == "baseline":
        ctl = [py, "-m", "gimc_ros.bench.baseline", "controller", "--out", str(tmp / "ctl.json")]
        plant = [py, "-m", "gimc_ros.bench.baseline", "plant", "--duration", str(duration), "--rate", str(rate),
                 "--out", str(tmp / "plant.json")]
    else:
        rt = f"rt_priority:={RT_PRIORITY}"
        ctl = [py, "-m", "controller_node", "--stats-out", str(tmp / "ctl.json"),
               "--ros-args", "-p", rt]
        plant = [py, "-m", "plant_sim_node", "--stats-out", str(tmp / "plant.json"),
                 "--duration", str(duration), "--ros-args", "-p", f"rate_hz:={rate}", "-p", rt]
    return ctl, plant


class _Proc:
    """A child process whose CPU time and peak RSS are read by wait4 when it ends."""

    def __init__(self, cmd, env, log):
        self.p = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.t0 = time.monotonic()
        self.rusage = None
        self.wall = None

    def wait(self, timeout: float) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            pid, status, ru = os.wait4(self.p.pid, os.WNOHANG)
            if pid:
                self.rusage, self.wall = ru, time.monotonic() - self.t0
                self.p.returncode = os.waitstatus_to_exitcode(status)
                return self.p.returncode
            time.sleep(0.05)
        os.killpg(self.p.pid, signal.SIGKILL)
        _, status, ru = os.wait4(self.p.pid, 0)
        self.rusage, self.wall = ru, time.monotonic() - self.t0
        raise TimeoutError(f"{self.p.args[:4]} did not finish in {timeout} s")

    def interrupt(self):
        if self.p.returncode is None:
            os.killpg(self.p.pid, signal.SIGINT)

    def resources(self) -> dict:
        ru = self.rusage
        cpu = ru.ru_utime + ru.ru_stime
        return {"cpu_s": cpu, "cpu_pct": 100.0 * cpu / self.wall, "peak_rss_mb": ru.ru_maxrss / 1024.0}


def _pct(a, qs=(50, 99, 99.9)) -> dict:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if not a.size:
        return {**{_key(q): None for q in qs}, "max": None}
    return {**{_key(q): float(np.percentile(a, q)) for q in qs}, "max": float(a.max())}


def _key(q) -> str:
    return "p" + str(q).replace(".", "")


def run_one(kind: str, duration: float, rate: float, domain: int, hog: bool = False) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"gimc-bench-{kind}-") as d:
        tmp = Path(d)
        log = open(tmp / "log.txt", "w")
        ctl_cmd, plant_cmd = _commands(kind, duration, rate, tmp)
        env = ros_env(domain)
        ctl = _Proc(ctl_cmd, env, log)
        time.sleep(1.0)
        plant = _Proc(plant_cmd, env, log)
        try:
            plant.wait(duration * 3 + 60)
        finally:
            ctl.interrupt()
            try:
                ctl.wait(20)
            except TimeoutError:
                pass
            log.close()
        logtext = (tmp / "log.txt").read_text()
        try:
            p = json.loads((tmp / "plant.json").read_text())
            c = json.loads((tmp / "ctl.json").read_text())
        except FileNotFoundError as e:
            raise RuntimeError(f"{kind}: a node wrote no probes ({e}); log:\n{logtext[-3000:]}") from None
    period_ns = 1e9 / rate
    late = np.asarray(p["tick_lateness_ns"], dtype=float)
    lat = np.asarray(p["latency_ns"], dtype=float)
    answered = int(np.isfinite(lat).sum())
    res = {
        "samples": int(p["published"]),
        "expected_samples": int(p.get("expected", p["published"])),
        "answered": answered,
        "missed_deadlines": int(np.sum(late > period_ns / 2)),
        "missed_samples": int(p.get("expected", p["published"]) - p["published"]) + int(len(lat) - answered),
        "period_error_us": _pct(np.abs(late) / 1e3, (50, 99)),
        "latency_us": _pct(lat / 1e3),
        "same_sample_share": float(np.mean(lat[np.isfinite(lat)] < period_ns)) if answered else 0.0,
        "step_us": _pct(np.asarray(c["step_ns"], dtype=float) / 1e3, (50, 99)),
        # ours only: stamp -> the controller's receive (the forward half of the latency)
        "forward_latency_us": _pct(np.asarray(c.get("rx_latency_ns", []), dtype=float) / 1e3),
        "plant": plant.resources(),
        "controller": ctl.resources(),
        "ball": {"gap_m": p.get("gap_m"), "contact": p.get("contact")},
    }
    res["_series"] = {"late_us": (late / 1e3).tolist(), "latency_us": (lat / 1e3).tolist()}
    return res


def machine() -> dict:
    try:
        import importlib.metadata as md

        rclpy_v = md.version("ros-jazzy-rclpy")
    except Exception:  # noqa: BLE001
        rclpy_v = "unknown"
    return {"cores": os.cpu_count(), "kernel": platform.release(), "python": platform.python_version(),
            "rclpy": rclpy_v, "rmw": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp (default)"),
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


class Hog:
    """A busy loop on the other core for the duration of a run (``--hog``)."""

    def __init__(self):
        self.p = subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True)

    def stop(self):
        os.killpg(self.p.pid, signal.SIGKILL)
        self.p.wait()


def bench(duration: float, rate: float, hog: bool, domain: int, out: Path | None) -> dict:
    h = Hog() if hog else None
    try:
        ours = run_one("ours", duration, rate, domain)
        base = run_one("baseline", duration, rate, domain + 1)
    finally:
        if h:
            h.stop()
    ratio = {}
    for k in ("latency_us", "period_error_us", "step_us"):
        ratio[k] = {q: (ours[k][q] / base[k][q] if ours[k][q] and base[k][q] else None) for q in ours[k]}
    res = {"rate_hz": rate, "duration_s": duration, "hog": hog, "machine": machine(),
           "ours": ours, "baseline": base, "ratio_ours_over_baseline": ratio}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        _plots(res, out)
    for r in (ours, base):
        r.pop("_series", None)
    if out is not None:
        (out / "bench.json").write_text(json.dumps(res, indent=2))
    return res


def sweep(rates, duration: float, domain: int) -> list[dict]:
    rows = []
    for i, r in enumerate(rates):
        o = run_one("ours", duration, r, domain + 2 * i)
        o.pop("_series", None)
        share = (o["missed_samples"] + o["missed_deadlines"]) / max(1, o["expected_samples"])
        rows.append({"rate_hz": r, "missed_share": share, "holds": share < 1e-3,
                     "latency_p99_us": o["latency_us"]["p99"], "missed_deadlines": o["missed_deadlines"],
                     "missed_samples": o["missed_samples"], "samples": o["samples"]})
    return rows


def _plots(res: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    for name in ("ours", "baseline"):
        s = res[name]["_series"]
        lat = np.asarray(s["latency_us"], dtype=float)
        lat = lat[np.isfinite(lat)]
        ax[0].hist(np.log10(np.maximum(lat, 1)), bins=120, alpha=0.6, label=name)
        late = np.asarray(s["late_us"], dtype=float)
        ax[1].plot(np.arange(len(late)) / res["rate_hz"], late, lw=0.5, label=name)
    ax[0].set_xlabel("log10 latency (us): measurement stamp -> command at the plant")
    ax[0].set_ylabel("samples")
    ax[1].set_xlabel("time (s)")
    ax[1].set_ylabel("tick lateness (us)")
    ax[1].set_yscale("symlog", linthresh=10)
    for a in ax:
        a.legend()
        a.grid(alpha=0.3)
    fig.suptitle(f"{res['rate_hz']:.0f} Hz, {res['duration_s']:.0f} s" + (", CPU hog" if res["hog"] else ""))
    fig.tight_layout()
    fig.savefig(out / ("bench_hog.png" if res["hog"] else "bench.png"), dpi=110)
    plt.close(fig)
