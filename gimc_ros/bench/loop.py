"""``gimc bench``: the 1 kHz loop of the real nodes, stage by stage, against the machine's floor.

"ours" (``plant_sim_node`` + ``controller_node``), "floor" (two C processes on rcl doing only a
1 kHz ping-pong with the same wheels, Fast DDS and QoS: ``../shared/floor/run.sh`` when present,
or ``--floor PATH``) and "baseline" (:mod:`gimc_ros.bench.baseline`, a plain-rclpy pair) run one
after the other, each as two processes over real DDS (LOCALHOST discovery, a domain of their own).

Per sample k, from the nodes' ``--stats-out`` probes (aligned by the measurement's stamp):

* ``wake_late``: how late the plant's tick left its sleep (the loop's wake-up lateness);
* ``gap_publish``: the plant's publish call; ``to_controller``: from the end of that call to the
  controller's take (DDS transit + the controller's wake-up);
* ``unpack``, ``step``, ``command_publish``: the controller's take -> publish path
  (``monitor_publish``, after the command, is reported but is not on the path);
* ``to_plant``: from the end of the command's publish to the plant's take;
* ``apply``: unpack + queue in the simulator;
* ``latency``: sample instant t_k -> command applied (the sum, measured directly).

The stages cover every answered sample. The summary's ``latency_us`` counts, as the floor counts
its round trips, the answers taken in their own sample's wait (:func:`latency_split`; their share
is ``same_sample_share``); ``latency_all_us`` every answer.

A deadline is *missed* when a tick leaves its sleep more than half a period late. CPU time and peak
RSS of each process come from ``os.wait4``. Machines are noisy: compare with the floor run in the
same minutes, never with figures from another day.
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
from ..sim.realtime import percentiles_us

DEFAULT_FLOOR = Path(__file__).resolve().parents[3] / "shared" / "floor" / "run.sh"

#: SCHED_FIFO priority asked for by our nodes (refused gracefully, and logged, without the right);
#: $GIMC_BENCH_RT_PRIORITY overrides it (0 = normal scheduling)
RT_PRIORITY = int(os.environ.get("GIMC_BENCH_RT_PRIORITY", "50"))


def _commands(kind: str, duration: float, rate: float, tmp: Path, hot_path: str = "native") -> tuple[list, list]:
    py = sys.executable
    if kind == "baseline":
        ctl = [py, "-m", "gimc_ros.bench.baseline", "controller", "--out", str(tmp / "ctl.json")]
        plant = [py, "-m", "gimc_ros.bench.baseline", "plant", "--duration", str(duration), "--rate", str(rate),
                 "--out", str(tmp / "plant.json")]
    else:
        rt = f"rt_priority:={RT_PRIORITY}"
        ctl = [py, "-m", "controller_node", "--stats-out", str(tmp / "ctl.json"),
               "--ros-args", "-p", rt, "-p", f"hot_path:={hot_path}"]
        plant = [py, "-m", "plant_sim_node", "--stats-out", str(tmp / "plant.json"),
                 "--duration", str(duration), "--ros-args", "-p", f"rate_hz:={rate}", "-p", rt, "-p", f"hot_path:={hot_path}"]
    return ctl, plant


class _Proc:
    """A child process whose CPU time and peak RSS are read by wait4 when it ends."""

    def __init__(self, cmd, env, log):
        self.p = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.t0 = time.monotonic()
        self.rusage = None
        self.wall = None

    def wait(self, timeout: float) -> int:
        if self.rusage is not None:  # reaped already
            return self.p.returncode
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

    def cpu_s(self) -> float | None:
        """CPU time (s) used so far, all threads (/proc; None once it has ended)."""
        try:
            with open(f"/proc/{self.p.pid}/stat") as fh:
                f = fh.read().rsplit(")", 1)[1].split()
            return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            return None

    def interrupt(self):
        if self.p.returncode is None:
            os.killpg(self.p.pid, signal.SIGINT)

    def resources(self, steady=None) -> dict:
        """Whole-run CPU (start-up included: imports, the design) and peak RSS; ``steady``:
        (cpu_s, wall_s) over the running loop only, as ``steady_cpu_pct``."""
        ru = self.rusage
        cpu = ru.ru_utime + ru.ru_stime
        out = {"cpu_s": cpu, "cpu_pct": 100.0 * cpu / self.wall, "peak_rss_mb": ru.ru_maxrss / 1024.0}
        if steady is not None:
            out["steady_cpu_pct"] = 100.0 * steady[0] / steady[1]
        return out


#: steady-state CPU window: from this long after the plant starts to STEADY_TAIL_S before its end
STEADY_START_S, STEADY_TAIL_S = 5.0, 1.0


def _steady_cpu(procs, duration: float) -> list:
    """(cpu_s, wall_s) of each process over the steady window, or Nones (a short run, or one ended)."""
    span = duration - STEADY_START_S - STEADY_TAIL_S
    if span < 2.0:
        return [None] * len(procs)
    time.sleep(STEADY_START_S)
    t0, c0 = time.monotonic(), [p.cpu_s() for p in procs]
    time.sleep(span)
    t1, c1 = time.monotonic(), [p.cpu_s() for p in procs]
    return [None if a is None or b is None else (b - a, t1 - t0) for a, b in zip(c0, c1)]


def _pct(a_us, qs=(50, 99, 99.9)) -> dict:
    """p50/p99/p99.9/max of microsecond values (NaN ignored; None when empty, for JSON)."""
    d = percentiles_us(np.asarray(a_us, dtype=float) * 1e3, qs)
    return {k: (None if v != v else v) for k, v in d.items()}


def run_one(kind: str, duration: float, rate: float, domain: int, hog: bool = False, hot_path: str = "native") -> dict:
    with tempfile.TemporaryDirectory(prefix=f"gimc-bench-{kind}-") as d:
        tmp = Path(d)
        log = open(tmp / "log.txt", "w")
        ctl_cmd, plant_cmd = _commands(kind, duration, rate, tmp, hot_path)
        env = ros_env(domain)
        ctl, plant = _Proc(ctl_cmd, env, log), None
        try:
            time.sleep(1.0)
            plant = _Proc(plant_cmd, env, log)
            steady_ctl, steady_plant = _steady_cpu((ctl, plant), duration)
            plant.wait(duration * 3 + 60)
        finally:
            for proc in (x for x in (plant, ctl) if x is not None):  # the plant ended by itself unless interrupted
                proc.interrupt()
                try:
                    proc.wait(20)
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
    lat_own, lat_all, share = latency_split(p, period_ns)
    res = {
        "samples": int(p["published"]),
        "expected_samples": int(p.get("scheduled", p["published"])),
        "answered": answered,
        "missed_deadlines": int(np.sum(late > period_ns / 2)),
        "stall_skips": int(p.get("stall_skips", 0)),  # wake-ups > 5 ms late (among the missed deadlines)
        "missed_samples": int(p.get("scheduled", p["published"]) - p["published"]) + int(len(lat) - answered),
        "period_error_us": _pct(np.abs(late) / 1e3, (50, 99)),
        "latency_us": lat_own, "latency_all_us": lat_all, "same_sample_share": share,
        "step_us": _pct(np.asarray(c["step_ns"], dtype=float) / 1e3, (50, 99)),
        # ours only: stamp -> the controller's receive (the forward half of the latency)
        "forward_latency_us": _pct(np.asarray(c.get("rx_latency_ns", []), dtype=float) / 1e3),
        "plant": plant.resources(steady_plant),
        "controller": ctl.resources(steady_ctl),
        "ball": {"gap_m": p.get("gap_m"), "contact": p.get("contact")},
    }
    if kind == "ours":
        res["stages_us"] = {k: _pct(v) for k, v in breakdown(p, c).items()}
    res["_series"] = {"late_us": (late / 1e3).tolist(), "latency_us": (lat / 1e3).tolist()}
    return res


def latency_split(p: dict, period_ns: float) -> tuple[dict, dict, float]:
    """The plant's probes -> (latency over the answers taken in their own sample's wait, as the
    floor's ping counts an echo taken in its own period's wait, timed at the take; latency over
    every answer; the share of answers in their own wait). Latency is t_k -> queued
    (``latency_ns`` + ``command_apply_ns``); a probe set without the own-wait mark
    (``publish_to_command_ns``, the baseline's) takes the answers within one period."""
    lat = np.asarray(p["latency_ns"], dtype=float)
    apply = p.get("command_apply_ns") or []
    tot = lat + np.nan_to_num(np.asarray(apply, dtype=float)) if len(apply) == len(lat) else lat
    answered = np.isfinite(tot)
    mark = p.get("publish_to_command_ns") or []
    own = np.isfinite(np.asarray(mark, dtype=float)) & answered if len(mark) == len(lat) else answered & (tot < period_ns)
    share = float(own.sum() / answered.sum()) if answered.any() else 0.0
    return _pct(tot[own] / 1e3), _pct(tot / 1e3), share


def breakdown(p: dict, c: dict) -> dict:
    """Per-stage times (us) of every answered sample, from the plant's and the controller's probes."""
    P = float(p["period_ns"])
    slot = np.asarray(p["slot"], dtype=float)
    n = len(slot)
    cs = np.round((np.asarray(c["stamp_rel_ns"], dtype=float) + (c["stamp_base_ns"] - p["stamp0_ns"])) / P)
    kc = np.searchsorted(slot, cs)  # the plant sample each measurement belongs to
    ok = (kc < n) & (slot[np.minimum(kc, n - 1)] == cs)
    kc = kc[ok]
    pa = {k: np.asarray(p[key], dtype=float)[kc] for k, key in (
        ("late", "tick_lateness_ns"), ("pub", "gap_publish_ns"), ("lat", "latency_ns"), ("apply", "command_apply_ns"))}
    ca = {k: np.asarray(c[key], dtype=float)[ok] for k, key in (
        ("rx", "rx_latency_ns"), ("unpack", "unpack_ns"), ("step", "step_ns"), ("pub", "command_publish_ns"),
        ("mon", "monitor_publish_ns"))}
    ctl = ca["unpack"] + ca["step"] + ca["pub"]
    return {k: v / 1e3 for k, v in {
        "wake_late": pa["late"], "gap_publish": pa["pub"], "to_controller": ca["rx"] - pa["late"] - pa["pub"],
        "unpack": ca["unpack"], "step": ca["step"], "command_publish": ca["pub"], "to_plant": pa["lat"] - ca["rx"] - ctl,
        "apply": pa["apply"], "latency": pa["lat"] + pa["apply"], "monitor_publish": ca["mon"]}.items()}


def run_floor(script: Path, duration: float, rate: float, domain: int) -> dict | None:
    """The C floor (``run.sh VENV SECONDS RATE``): its JSON line, or None if it is not there."""
    if not script.is_file():
        return None
    env = ros_env(domain)
    r = subprocess.run(["bash", str(script), sys.prefix, str(int(duration)), str(int(rate))], env=env,
                       capture_output=True, text=True, timeout=duration * 3 + 120)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode != 0 or not lines:
        raise RuntimeError(f"floor run failed ({r.returncode}): {r.stderr[-2000:]}")
    return json.loads(lines[-1])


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


def bench(duration: float, rate: float, hog: bool, domain: int, out: Path | None,
          floor: Path = DEFAULT_FLOOR, baseline: bool = True, hot_path: str = "native") -> dict:
    h = Hog() if hog else None
    try:
        ours = run_one("ours", duration, rate, domain, hot_path=hot_path)
        fl = run_floor(floor, duration, rate, domain + 2)
        base = run_one("baseline", duration, rate, domain + 1) if baseline else None
    finally:
        if h:
            h.stop()
    res = {"rate_hz": rate, "duration_s": duration, "hog": hog, "hot_path": hot_path, "machine": machine(),
           "ours": ours, "floor": fl, "baseline": base}
    if fl is not None:
        res["ratio_ours_over_floor"] = {q: ours["latency_us"][q] / fl["rtt_us"][q] for q in ("p50", "p99", "p999")
                                        if ours["latency_us"][q] and fl["rtt_us"].get(q)}
    if base is not None:
        res["ratio_ours_over_baseline"] = {k: {q: (ours[k][q] / base[k][q] if ours[k][q] and base[k][q] else None)
                                               for q in ours[k]} for k in ("latency_us", "period_error_us", "step_us")}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        _plots(res, out)
    for r in (ours, base):
        if r is not None:
            r.pop("_series", None)
    if out is not None:
        (out / "bench.json").write_text(json.dumps(res, indent=2))
    return res


def sweep(rates, duration: float, domain: int, floor: Path | None = None, hot_path: str = "native") -> list[dict]:
    """Our loop at each rate, then the C floor at the same rate (when ``floor`` exists). The
    missed share counts, as the floor does, deadlines more than half a period late and samples
    not answered within their own period (or never published); a rate holds when under 0.1 %
    are missed, and holds next to the floor when ours is at most 0.1 points above the floor's."""
    rows = []
    for i, r in enumerate(rates):
        o = run_one("ours", duration, r, domain + 2 * i, hot_path=hot_path)
        o.pop("_series", None)
        late = o["answered"] - round(o["same_sample_share"] * o["answered"])  # answered, but after their period
        share = min(1.0, (o["missed_samples"] + late + o["missed_deadlines"]) / max(1, o["expected_samples"]))
        row = {"rate_hz": r, "missed_share": share, "holds": share < 1e-3,
               "latency_p50_us": o["latency_us"]["p50"], "latency_p99_us": o["latency_us"]["p99"],
               "latency_all_p99_us": o["latency_all_us"]["p99"],
               "missed_deadlines": o["missed_deadlines"], "missed_samples": o["missed_samples"], "samples": o["samples"],
               "same_sample_share": o["same_sample_share"]}
        f = run_floor(floor, duration, r, domain + 2 * i + 1) if floor is not None else None
        if f is not None:
            n = max(1, f.get("samples", 0))
            f_share = (f.get("missed_deadlines", 0) + n - f.get("answered", n)) / n
            row.update({"floor_missed_share": f_share, "floor_holds": f_share < 1e-3,
                        "holds_next_to_floor": share <= f_share + 1e-3,
                        "floor_rtt_p99_us": f.get("rtt_us", {}).get("p99")})
        rows.append(row)
    return rows


def _plots(res: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    for name in ("ours", "baseline"):
        if res[name] is None:
            continue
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
