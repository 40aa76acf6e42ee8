"""The ROS 2 side of the ``gimc`` command: ``demo``, ``param get|set``, ``echo``, ``monitor``.

The ``ros2`` command line is not on the package registries; these subcommands do what the
workflow needs through the standard interfaces (rcl_interfaces parameter services, the
project's topics). rclpy is imported lazily, inside the handlers, so ``gimc`` works without it
for the offline subcommands.

Every process this module starts gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the
caller set a range; the domain is ``--domain`` or ``$ROS_DOMAIN_ID``.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

def _topics() -> dict:
    from gimc_ros.recording import RECORD_TOPICS  # the one table of the service's topics

    out = {}
    for name, (msgtype, kind) in RECORD_TOPICS.items():
        pkg, _, typ = msgtype.split("/")
        out[name] = (f"{pkg}.msg", typ, kind)
    return out


# topic -> (package.msg module, type name, qos key)
TOPICS = _topics()


def ros_env(domain: int | None = None, base: dict | None = None) -> dict:
    env = dict(os.environ if base is None else base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain is not None:
        env["ROS_DOMAIN_ID"] = str(domain)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _apply_env(domain: int | None) -> None:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain is not None:
        os.environ["ROS_DOMAIN_ID"] = str(domain)


def topic_type(topic: str):
    import importlib

    key = topic if topic in TOPICS else topic.lstrip("/")
    if key not in TOPICS:
        key = "/" + key if "/" + key in TOPICS else None
    if key is None:
        raise KeyError(f"unknown topic {topic!r}; known: {', '.join(TOPICS)}")
    mod, name, qos = TOPICS[key]
    return key, getattr(importlib.import_module(mod), name), qos


def qos_for(kind: str):
    from gimc_ros.nodes.common import DIAG_QOS, LATCHED_QOS, SENSOR_QOS

    return {"sensor": SENSOR_QOS, "latched": LATCHED_QOS, "diag": DIAG_QOS}[kind]


class RosSession:
    """An rclpy context of its own, one node, a SingleThreadedExecutor spinning in a thread;
    blocking helpers for the parameter services and for subscriptions. Usable by tests too."""

    def __init__(self, name: str = "gimc_cli", domain: int | None = None):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        _apply_env(domain)
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context, domain_id=domain)
        self.node = Node(f"{name}_{os.getpid()}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()
        self._clients = {}

    def _spin(self):
        from rclpy.executors import ExternalShutdownException

        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except (ExternalShutdownException, Exception):  # noqa: BLE001 - shutting down
            pass

    def close(self) -> None:
        try:
            self.context.try_shutdown()
        except Exception:  # noqa: BLE001
            pass
        self._thread.join(timeout=2.0)
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        except Exception:  # noqa: BLE001
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---------------------------------------------------------------- services
    def _client(self, srv_type, name: str):
        key = (srv_type, name)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, name)
        return self._clients[key]

    def call(self, srv_type, name: str, request, timeout: float = 5.0):
        cli = self._client(srv_type, name)
        if not cli.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"service {name} not available after {timeout} s")
        # Just after discovery Fast DDS may drop the response ("failed to send response"): the
        # server has not matched our reply reader yet. Re-send (all our requests are idempotent).
        end = time.monotonic() + timeout
        attempt = 0.5
        while True:
            done = threading.Event()
            fut = cli.call_async(request)
            fut.add_done_callback(lambda f: done.set())
            left = end - time.monotonic()
            if done.wait(max(0.05, min(attempt, left))):
                return fut.result()
            cli.remove_pending_request(fut)
            attempt = min(attempt * 2, 2.0)
            if time.monotonic() >= end:
                raise TimeoutError(f"service {name} did not answer within {timeout} s")

    @staticmethod
    def _target(node: str) -> str:
        return node if node.startswith("/") else "/" + node

    def get_params(self, node: str, names: list[str], timeout: float = 5.0) -> dict:
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        req = GetParameters.Request(names=list(names))
        res = self.call(GetParameters, self._target(node) + "/get_parameters", req, timeout)
        if len(res.values) != len(names):
            raise KeyError(f"{node}: parameters {names} not all declared")
        out = {}
        for n, v in zip(names, res.values):
            if v.type == 0:
                raise KeyError(f"{node} has no parameter {n!r}")
            out[n] = parameter_value_to_python(v)
        return out

    def describe(self, node: str, name: str, timeout: float = 5.0):
        from rcl_interfaces.srv import DescribeParameters

        res = self.call(DescribeParameters, self._target(node) + "/describe_parameters",
                        DescribeParameters.Request(names=[name]), timeout)
        return res.descriptors[0] if res.descriptors else None

    def set_param(self, node: str, name: str, value, timeout: float = 5.0) -> tuple[bool, str]:
        """Set one parameter with its Python value (float/int/str/bool) -> (accepted, reason)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        p = Parameter(name, value=value).to_parameter_msg()
        res = self.call(SetParameters, self._target(node) + "/set_parameters",
                        SetParameters.Request(parameters=[p]), timeout)
        r = res.results[0]
        return bool(r.successful), r.reason

    def set_param_msg(self, node: str, param_msg, timeout: float = 5.0) -> tuple[bool, str]:
        from rcl_interfaces.srv import SetParameters

        res = self.call(SetParameters, self._target(node) + "/set_parameters",
                        SetParameters.Request(parameters=[param_msg]), timeout)
        r = res.results[0]
        return bool(r.successful), r.reason

    def trigger(self, name: str, timeout: float = 5.0):
        from std_srvs.srv import Trigger

        return self.call(Trigger, name, Trigger.Request(), timeout)

    # ---------------------------------------------------------------- topics
    def subscribe(self, topic: str, callback):
        key, mtype, qos = topic_type(topic)
        return self.node.create_subscription(mtype, key, callback, qos_for(qos))

    def wait_for(self, predicate, timeout: float, period: float = 0.02) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            time.sleep(period)
        return bool(predicate())


def parse_value(text: str, ptype: int | None = None):
    """Turn the command-line ``text`` into a Python value of parameter type ``ptype``
    (rcl_interfaces ParameterType), or guess (bool, int, float, str) when unknown."""
    low = text.strip().lower()
    if ptype == 1:  # BOOL
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        return text
    if ptype == 2:  # INTEGER
        try:
            return int(text)
        except ValueError:
            return text
    if ptype == 3:  # DOUBLE
        try:
            return float(text)
        except ValueError:
            return text
    if ptype == 4:  # STRING
        return text
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def diag_values(status) -> dict:
    out = {}
    for kv in status.values:
        v = kv.value
        try:
            out[kv.key] = float(v) if v not in ("True", "False") else v == "True"
        except ValueError:
            out[kv.key] = v
    return out


# ============================================================================================
# handlers
# ============================================================================================
def _cmd_param(args) -> int:
    try:
        with RosSession(domain=args.domain) as s:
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
    try:
        key, _, _ = topic_type(args.topic)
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


class _Live:
    """Latest values of the project's topics, for monitor and demo."""

    def __init__(self, s: RosSession, record: bool = False, fast_extras: bool = True):
        self.gap = math.nan
        self.t_plant = math.nan
        self.true_gap = math.nan
        self.current = math.nan
        self.cmd = math.nan
        self.r = math.nan
        self.switch = None
        self.active = "?"
        self.events = []
        self.switch_log = []
        self.diag = {}
        self.record = record
        self.rec_state = []  # (t_sim, gap, current)
        self.rec_r = []  # (t_wall, r)
        self.stamp0_ns = None
        self._lock = threading.Lock()
        s.subscribe("true_state", self._state)
        s.subscribe("residual", self._r)
        s.subscribe("active_controller", self._active)
        s.subscribe("events", self._event)
        s.subscribe("/diagnostics", self._diag)
        if fast_extras:  # two more 1 kHz streams: the monitor shows them, the demo does not
            s.subscribe("switch_state", self._switch)
            s.subscribe("coil_current", self._cmd)

    def _state(self, m):
        st = m.header.stamp
        if self.stamp0_ns is None:
            return  # the plant's 'start' event (latched) gives the stamp of sample 0
        self.t_plant = (st.sec * 1_000_000_000 + st.nanosec - self.stamp0_ns) * 1e-9
        self.true_gap, self.current = m.position[0], m.effort[0]
        if self.record:
            self.rec_state.append((self.t_plant, self.true_gap, self.current))

    def _r(self, m):
        self.r = m.data
        if self.record:
            self.rec_r.append((self.t_plant, m.data))

    def _cmd(self, m):
        self.cmd = m.effort[0] if m.effort else math.nan

    def _switch(self, m):
        self.switch = m.data

    def _active(self, m):
        self.active = m.data
        self.switch_log.append((self.t_plant, m.data))

    def _event(self, m):
        try:
            e = json.loads(m.data)
        except ValueError:
            e = {"raw": m.data}
        if e.get("kind") == "start":
            self.stamp0_ns = int(e["stamp0_ns"])
        self.events.append(e)

    def _diag(self, m):
        for st in m.status:
            self.diag[st.name.split(":")[0]] = diag_values(st)


def _cmd_monitor(args) -> int:
    with RosSession(domain=args.domain) as s:
        live = _Live(s)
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


# ---------------------------------------------------------------------------------- demo
def start_node(module: str, env: dict, log_path: Path | None, args: list[str] = ()) -> subprocess.Popen:
    out = open(log_path, "w") if log_path else subprocess.DEVNULL
    return subprocess.Popen([sys.executable, "-m", module, *args], env=env, stdout=out,
                            stderr=subprocess.STDOUT, start_new_session=True)


def stop_node(p: subprocess.Popen, timeout: float = 5.0) -> int | None:
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGINT)
        except ProcessLookupError:
            pass
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout)
    return p.returncode


def _cmd_demo(args) -> int:
    import random

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    domain = args.domain if args.domain is not None else int(os.environ.get("ROS_DOMAIN_ID", random.randint(100, 230)))
    env = ros_env(domain)
    plant_args = ["--ros-args", "-p", f"timing:={args.timing}", "-p", "true_state_every:=5",
                  "-p", f"rt_priority:={args.rt_priority}"]
    ctl_args = ["--ros-args", "-p", f"rt_priority:={args.rt_priority}"]
    print(f"gimc demo: ROS_DOMAIN_ID={domain}, LOCALHOST discovery, timing={args.timing}, logs in {out}")
    procs = [start_node("gimc_ros.nodes.plant_sim_node", env, out / "plant_sim.log", plant_args),
             start_node("gimc_ros.nodes.controller_node", env, out / "controller.log", ctl_args)]
    interrupted = False
    rc = 0
    metrics = {}
    try:
        with RosSession("gimc_demo", domain=domain) as s:
            live = _Live(s, record=True, fast_extras=False)
            thr = s.get_params("/controller", ["threshold"], timeout=20.0)["threshold"]
            print(f"threshold J_th = {thr:.3e} m")
            if not s.wait_for(lambda: live.t_plant > 0.3, 30.0):
                print("gimc demo: the plant did not start", file=sys.stderr)
                return 1
            if abs(live.true_gap - 5e-3) > 0.5e-3:
                print(f"gimc demo: ball not levitating (gap {live.true_gap * 1e3:.3f} mm)", file=sys.stderr)
                return 1
            print(f"ball levitating at {live.true_gap * 1e3:.3f} mm; commanding the 1 mm step")
            ok, reason = s.set_param("/controller", "reference_m", 0.001)
            t_step = live.t_plant
            print(f"  t={t_step:7.3f} s  reference_m := 0.001 ({'accepted' if ok else reason})")
            fault_done = False
            t_fault = None
            n_switch = 0
            last_print = 0.0
            while live.t_plant - t_step < args.duration:
                t = live.t_plant
                if not fault_done and t - t_step >= 0.5:
                    ok, reason = s.set_param("/plant_sim", "delay_s", 0.0015)
                    t_fault = live.t_plant
                    fault_done = True
                    print(f"  t={t_fault:7.3f} s  delay_s := 0.0015 ({'accepted' if ok else reason})")
                while n_switch < len(live.switch_log):
                    ts, name = live.switch_log[n_switch]
                    n_switch += 1
                    if not ts >= 0 or n_switch == 1 and name == "K0":  # the latched initial state
                        continue
                    print(f"  t={ts:7.3f} s  SWITCH -> active controller {name}")
                if time.monotonic() - last_print > 0.1:
                    last_print = time.monotonic()
                    r = abs(live.r)
                    mark = ">" if r > thr else " "
                    print(f"  t={t:7.3f} s  gap {live.true_gap * 1e3:7.4f} mm  |r| {r:.3e} {mark} J_th "
                          f"{thr:.3e}  {live.active}", flush=True)
                time.sleep(0.01)
            metrics = _demo_metrics(live, thr, t_step, t_fault, args)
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
    return 130 if interrupted else rc


def _json_default(o):
    try:
        return o.tolist()
    except AttributeError:
        return repr(o)


def _demo_metrics(live: _Live, thr: float, t_step: float, t_fault, args) -> dict:
    import numpy as np

    st = np.array(live.rec_state) if live.rec_state else np.zeros((0, 3))
    r = np.array(live.rec_r) if live.rec_r else np.zeros((0, 2))
    X = 5e-3
    ref = np.where(st[:, 0] >= t_step, X + 1e-3, X) if len(st) else st
    err = st[:, 1] - ref if len(st) else st
    tail = st[:, 0] >= st[-1, 0] - 0.3 if len(st) else st
    touched = [e for e in live.events if e.get("kind") in ("touch", "drop")]
    switches = [(t, n) for t, n in live.switch_log if t >= 0]
    m = {
        "threshold_m": thr,
        "step_time_s": t_step,
        "fault_time_s": t_fault,
        "levitated": bool(len(st) and not touched and np.max(np.abs(err[tail])) < 0.5e-3),
        "contact_events": touched,
        # switch-on edges: K0 (or SAFE) -> K0->K, or straight to K when ramp_s = 0
        "switch_times_s": [t for (t, n), prev in zip(switches, [None] + [n for _, n in switches[:-1]])
                           if n in ("K0->K", "K") and prev not in ("K0->K", "K")],
        "active_controller_log": switches,
        "max_abs_deviation_m": float(np.max(np.abs(err[st[:, 0] >= t_step]))) if len(st) else None,
        "final_rms_error_m": float(np.sqrt(np.mean(err[tail] ** 2))) if len(st) else None,
        "peak_abs_r": float(np.max(np.abs(r[:, 1]))) if len(r) else None,
        "samples_recorded": int(len(st)),
        "diagnostics": live.diag,
        "_traces": {"state": st, "r": r},
    }
    # the offline simulation of the same case, for comparison
    try:
        from gimc_ros.design import GimcDesign
        from gimc_ros.scenarios import Scenario, simulate

        lat = live.diag.get("/plant_sim", {}).get("latency_p50_us", 0.0)
        lat = float(lat) * 1e-6 if isinstance(lat, float) and math.isfinite(lat) else 0.0
        sc = Scenario("demo", "demo", t_step + args.duration, t_step,
                      [(t_fault, "delay_s", 0.0015)] if t_fault is not None else [], t_step)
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


def _cmd_record(args) -> int:
    _apply_env(args.domain)
    from gimc_ros.nodes import recorder_node

    argv = ["recorder_node", "--out", args.out]
    for flag, v in (("--topics", args.topics), ("--duration", args.duration), ("--stats-out", args.stats_out),
                    ("--depth", args.depth)):
        if v is not None:
            argv += [flag, str(v)]
    if args.namespace:
        argv += ["--ros-args", "-r", f"__ns:={args.namespace}"]
    return recorder_node.main(argv)


# ============================================================================================
def add_subcommands(subparsers) -> None:
    """Register demo, param, echo, record and monitor on an argparse ``subparsers`` object."""

    def common(p):
        p.add_argument("--domain", type=int, default=None,
                       help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID; demo: random 100-230)")

    p = subparsers.add_parser("demo", help="start both nodes, 1 mm step, 1.5 ms delay at +0.5 s, "
                              "live |r| vs J_th and switches; plots + metrics.json")
    common(p)
    p.add_argument("--out", default="out/demo", help="output directory")
    p.add_argument("--duration", type=float, default=3.0, help="seconds (plant time) after the step")
    p.add_argument("--timing", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--rt-priority", type=int, default=20,
                   help="SCHED_FIFO priority for both nodes (0: normal scheduling; refused "
                        "without CAP_SYS_NICE, then the nodes run normally and log it)")
    p.set_defaults(func=_cmd_demo)

    p = subparsers.add_parser("param", help="get/set a node parameter via the parameter services")
    common(p)
    p.add_argument("action", choices=("get", "set"))
    p.add_argument("node", help="e.g. /controller or /plant_sim")
    p.add_argument("name")
    p.add_argument("value", nargs="?")
    p.add_argument("--timeout", type=float, default=5.0)
    p.set_defaults(func=_cmd_param)

    p = subparsers.add_parser("echo", help="print a project topic: " + ", ".join(TOPICS))
    common(p)
    p.add_argument("topic")
    p.add_argument("--count", type=int, default=0, help="stop after N printed messages")
    p.add_argument("--every", type=int, default=1, help="print every N-th message")
    p.add_argument("--timeout", type=float, default=0.0, help="give up after S seconds (0: never)")
    p.set_defaults(func=_cmd_echo)

    p = subparsers.add_parser("record", help="record every message of the service's topics to a rosbag2 "
                              "bag (MCAP), as recorder_node does")
    common(p)
    p.add_argument("--out", required=True, help="bag directory to create (must not exist)")
    p.add_argument("--topics", default=None, help="comma-separated topics (default: all)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--stats-out", default=None, metavar="PATH", help="per-topic counts as JSON at exit")
    p.add_argument("--depth", type=int, default=None, help="history kept per 1 kHz topic (default 2000)")
    p.add_argument("--namespace", default=None, help="record the rig in this namespace, e.g. /rig2")
    p.set_defaults(func=_cmd_record)

    p = subparsers.add_parser("monitor", help="live text view of gap, current, |r| vs J_th, mode")
    common(p)
    p.add_argument("--controller", default="/controller")
    p.add_argument("--period", type=float, default=0.2)
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0: never)")
    p.set_defaults(func=_cmd_monitor)


def main(argv=None) -> int:
    """Stand-alone entry (``python -m gimc_ros.ros_cli``) until the lead's cli.py wires it in."""
    import argparse

    ap = argparse.ArgumentParser(prog="gimc")
    add_subcommands(ap.add_subparsers(dest="cmd", required=True))
    args = ap.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
