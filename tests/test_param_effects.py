"""Every runtime parameter of both nodes shown to take effect on the running loop (issue 14,
item 2): each is set through the real SetParameters service on real plant_sim_node and
controller_node processes over DDS, and the test asserts a change of a topic (or of a
diagnostic the loop computes) with a direction and a rough size, predicted independently:
from the force law (8)-(9) with Table I's constants written out below (not imported), from the
documented timing model, or from the parameter's documented meaning (docs/parameters.md).

One node pair for the whole module (lockstep: deterministic in sample count, whatever the load
of the machine); every check starts from the defaults and a reset of both nodes (``~/reset``).
Topics are read by one thread of the test (a wait set over raw subscriptions, no executor) and
indexed by sample k = (stamp - stamp of sample 0) / 1 ms, so the measured gap, the true state
and the command of the same sample join exactly. No latency or rate thresholds anywhere.

``test_every_runtime_parameter_has_an_effect_check`` enumerates the non-read-only specs of both
nodes: a new runtime parameter without a check here fails it.
"""
from __future__ import annotations

import fcntl
import functools
import json
import math
import os
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from conftest import stop_processes

ROOT = Path(__file__).resolve().parents[1]
#: a fixed ROS_DOMAIN_ID of this module's own (no other test file uses 174); it is also locked in
#: conftest's lock directory, so conftest's allocator (100-230) never hands it out while this
#: module runs, and two runs of this module wait for each other
DOMAIN = 174
LOCK_DIR = Path("/tmp/gimc_ros_domain_locks")
TS_S = 1e-3
X = 5e-3  #: operating gap

# Table I and the force law (8)-(9): m x'' = m g + F_d - c k (i / (x + x0))^2, written out here
# from the paper (not imported from the code under test)
M_KG, K_NM2_A2, X0_M, G_M_S2 = 0.357, 11.641e-4, 4.737e-3, 9.81


def eq_current(mass: float = M_KG, force: float = 0.0, coil: float = 1.0, gap: float = X) -> float:
    """Current that holds the ball still at ``gap``: c k (i/(x+x0))^2 = m g + F_d."""
    return (gap + X0_M) * math.sqrt((mass * G_M_S2 + force) / (coil * K_NM2_A2))


I_NOM = eq_current()  #: 0.5341 A
NMAX = 600_000  #: samples the tap can index (10 min of simulated time)

#: every runtime parameter and the test that shows its effect (checked against the specs)
EFFECT_CHECKS: dict[tuple[str, str], str] = {}


def effect(*params):
    """Register a test as the effect check of ``params`` ((node, name) pairs); the test fails if
    it did not set each of them to a non-default value through the parameter service."""
    def deco(fn):
        @functools.wraps(fn)
        def check(rig):
            n0 = len(rig.set_values)
            fn(rig)
            done = {(node, name) for node, name, v in rig.set_values[n0:] if v != rig.defaults[node][name]}
            missing = [p for p in params if p not in done]
            assert not missing, f"{fn.__name__} did not set {missing} through the parameter service"

        for p in params:
            EFFECT_CHECKS[p] = fn.__name__
        return check
    return deco


# ------------------------------------------------------------------------------------ the tap
class Tap:
    """One thread, one wait set over raw subscriptions to the 1 kHz topics: arrays indexed by
    sample k (NaN = not received). ``x, v, i``: true gap, rate, applied current (true_state);
    ``y``: measured gap (gap); ``u``: command (coil_current, stamp echoes its sample); ``sw``:
    switch_state, which carries no stamp: indexed by the sample of the command taken in the
    same round (the controller publishes it right after the command of that sample)."""

    TOPICS = ("coil_current", "switch_state", "true_state", "gap")

    def __init__(self, node):
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.type_support import check_is_valid_msg_type
        from sensor_msgs.msg import JointState, Range
        from std_msgs.msg import Bool

        # best effort like the writers; a deep history so that a slow moment of this process
        # does not lose samples
        qos = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                         depth=1000, durability=DurabilityPolicy.VOLATILE).get_c_qos_profile()
        types = {"true_state": JointState, "gap": Range, "coil_current": JointState, "switch_state": Bool}
        self._subs = []
        for name in self.TOPICS:
            check_is_valid_msg_type(types[name])
            with node.handle:
                self._subs.append((name, _rclpy.Subscription(node.handle, types[name], name, qos), types[name]))
        self._ws = _rclpy.WaitSet(len(self._subs), 0, 0, 0, 0, 0, node.context.handle)
        self.stamp0 = None
        self.x, self.v, self.i, self.y, self.u, self.sw = (np.full(NMAX, np.nan) for _ in range(6))
        self.k = -1  #: latest sample of true_state
        self._kc = -1
        self.count = dict.fromkeys(self.TOPICS, 0)  #: messages taken per topic (from sample 0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tap", daemon=True)
        self._thread.start()

    def _run(self):
        from gimc_ros.ros.cdr import unpack_bool, unpack_command, unpack_joint_state, unpack_range

        ws, subs = self._ws, self._subs
        while not self._stop.is_set():
            ws.clear_entities()
            for _, s, _ in subs:
                ws.add_subscription(s)
            try:
                ws.wait(50_000_000)
            except Exception:  # noqa: BLE001 - context shut down
                return
            # round robin, one message of each topic per round: the switch_state taken in a
            # round belongs to the command taken in it (published together per sample)
            more = True
            while more:
                more = False
                for name, s, t in subs:
                    m = s.take_message(t, True)
                    if m is None:
                        continue
                    more = True
                    if self.stamp0 is None:
                        continue
                    self.count[name] += 1
                    b = m[0]
                    if name == "switch_state":
                        if 0 <= self._kc < NMAX:
                            self.sw[self._kc] = unpack_bool(b)
                        continue
                    if name == "true_state":
                        sec, ns, _, _, pos, vel, eff = unpack_joint_state(b)
                    elif name == "gap":
                        sec, ns, val = unpack_range(b)
                    else:
                        sec, ns, val = unpack_command(b)
                    k = int(round((sec * 1_000_000_000 + ns - self.stamp0) * 1e-6))
                    if not 0 <= k < NMAX:
                        continue
                    if name == "true_state":
                        self.x[k], self.v[k], self.i[k] = pos[0], vel[0], eff[0]
                        if k > self.k:
                            self.k = k
                    elif name == "gap":
                        self.y[k] = val
                    else:
                        self.u[k] = val
                        self._kc = k

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=2.0)


# ------------------------------------------------------------------------------------ the rig
class Rig:
    """The two node processes, a RosSession (parameter services, events, active_controller,
    /diagnostics) and the tap; helpers that wait on simulated time (sample counts), never on
    the wall clock except as a timeout."""

    def __init__(self, logdir: Path):
        from rcl_interfaces.srv import SetParameters  # noqa: F401 - fail early without ROS

        from gimc_ros.control.design import load_threshold
        from gimc_ros.ros.session import RosSession
        from gimc_ros.ros.specs import controller_specs, plant_specs

        self.logdir = logdir
        self.defaults = {"/plant_sim": {s.name: s.default for s in plant_specs() if not s.read_only},
                         "/controller": {s.name: s.default for s in controller_specs(load_threshold())
                                         if not s.read_only}}
        self.changed: dict[tuple[str, str], object] = {}
        self.set_values: list[tuple[str, str, object]] = []  #: every value set through the service
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []
        self.lock = threading.Lock()
        self.events: list[dict] = []
        self.active: list[tuple[int, str]] = []  #: (latest sample at reception, name)
        self.diag: dict[str, list[tuple[int, dict]]] = {}
        self._env_saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
        self.s = RosSession("pytest_effects", domain=DOMAIN)
        self.tap = Tap(self.s.node)
        self.s.subscribe("events", self._on_event)
        self.s.subscribe("plant_clock", self._on_clock)
        self.s.subscribe("active_controller", self._on_active)
        self.s.subscribe("/diagnostics", self._on_diag)
        from std_srvs.srv import Trigger

        self._reset_cli = {n: self.s.node.create_client(Trigger, f"{n}/reset") for n in ("/plant_sim", "/controller")}

    # ---------------------------------------------------------------- processes
    def start(self):
        env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(DOMAIN),
                   PYTHONUNBUFFERED="1")
        env.pop("ROS_STATIC_PEERS", None)
        env.pop("GIMC_EXECUTOR", None)
        # lockstep, every true_state sample; the plant waits for two gap subscribers (the
        # controller and the tap), so the tap sees the run from sample 0
        plant = ("-p", "timing:=lockstep", "-p", "true_state_every:=1", "-p", "wait_for_subscribers:=2",
                 "-p", "seed:=11")
        # /diagnostics 5 times a second: the tests read the controller's state from it
        ctl = ("-p", "diagnostics_period_s:=0.2")
        for which, module, args in (("plant", "plant_sim_node", plant), ("controller", "controller_node", ctl)):
            log = self.logdir / f"{which}.log"
            with open(log, "w") as out:
                p = subprocess.Popen([sys.executable, "-m", module, "--ros-args", *args], env=env, cwd=ROOT,
                                     stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
            self.procs.append((which, p, log))
        end = time.monotonic() + 90
        # the plant waits for its own peers only: the tap's readers of the controller's topics
        # (and /diagnostics) may match later
        while self.tap.stamp0 is None or min(self.tap.count.values()) == 0 or len(self.diag) < 2:
            self.alive()
            assert "configure failed" not in self.procs[1][2].read_text(), self.logs()
            assert time.monotonic() < end, (f"the loop did not start within 90 s ({self.tap.count}, "
                                            f"diagnostics of {list(self.diag)}):\n{self.logs()}")
            time.sleep(0.05)

    def alive(self):
        for w, p, log in self.procs:
            assert p.poll() is None, f"{w} exited with {p.returncode}:\n{log.read_text()[-3000:]}"

    def logs(self) -> str:
        return "\n".join(f"--- {w}\n{log.read_text()[-2000:]}" for w, _, log in self.procs)

    def close(self):
        stop_processes([p for _, p, _ in self.procs])
        self.tap.stop()
        self.s.close()
        for k, v in self._env_saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

    # ---------------------------------------------------------------- callbacks (executor thread)
    def _on_clock(self, m):
        from gimc_ros.ros.plant_clock import parse

        if self.tap.stamp0 is None:
            self.tap.stamp0 = parse(m.data).stamp0_ns

    def _on_event(self, m):
        e = json.loads(m.data)
        with self.lock:
            self.events.append(e)

    def _on_active(self, m):
        with self.lock:
            self.active.append((self.tap.k, m.data))

    def _on_diag(self, m):
        from gimc_ros.ros.session import diag_values

        for st in m.status:
            with self.lock:
                self.diag.setdefault(st.name.split(":")[0], []).append((self.tap.k, diag_values(st)))

    # ---------------------------------------------------------------- simulated time
    @property
    def k(self) -> int:
        return self.tap.k

    def stamp_ns(self, k: int) -> int:
        return self.tap.stamp0 + k * 1_000_000

    def sample_of(self, stamp_ns: float) -> int:
        return int(round((stamp_ns - self.tap.stamp0) * 1e-6))

    def wait_k(self, k: int, timeout: float = 60.0) -> None:
        """Until the tap has seen sample ``k`` of true_state (simulated time k ms)."""
        end = time.monotonic() + timeout
        while self.tap.k < k:
            self.alive()
            assert time.monotonic() < end, f"sample {self.tap.k} < {k} after {timeout} s:\n{self.logs()}"
            time.sleep(0.01)

    def wait_for(self, predicate, what: str, timeout: float = 30.0):
        end = time.monotonic() + timeout
        while True:
            got = predicate()
            if got:
                return got
            self.alive()
            assert time.monotonic() < end, f"{what}: not within {timeout} s"
            time.sleep(0.01)

    # ---------------------------------------------------------------- parameters
    def set(self, node: str, name: str, value) -> None:
        """Set through the real SetParameters service (asserting it was accepted)."""
        ok, reason = self.s.set_param(node, name, value, timeout=20.0)
        assert ok, f"{node} {name} := {value!r} refused: {reason}"
        self.set_values.append((node, name, value))
        if value == self.defaults[node][name]:
            self.changed.pop((node, name), None)
        else:
            self.changed[(node, name)] = value

    def set_plant(self, name: str, value) -> int:
        """Set a plant parameter; the sample from which the plant applies it (its 'param' event:
        the change is made at the start of that sample, before it is measured)."""
        with self.lock:
            n0 = len(self.events)
        self.set("/plant_sim", name, value)

        def applied():
            with self.lock:
                ev = [e for e in self.events[n0:] if e.get("kind") == "param" and e.get("name") == name
                      and e.get("value") == value]
            return ev[-1] if ev else None

        return int(round(self.wait_for(applied, f"'param' event of {name} = {value!r}")["t_s"] / TS_S))

    def fence(self) -> int:
        """A sample by which everything set or reset before this call is in effect on both nodes:
        the plant's noise_std_m is set again to the value it has, and its 'param' event says at
        which sample that was applied. Every earlier service call was answered before, so the
        controller had made its change before the plant measured that sample, and the command
        (and the monitoring streams) of that sample and later ones use it. (The tap's own
        latest sample would not do: on a loaded machine it lags the loop.)"""
        name = "noise_std_m"
        return self.set_plant(name, self.changed.get(("/plant_sim", name), self.defaults["/plant_sim"][name]))

    def set_ctl(self, name: str, value) -> int:
        """Set a controller parameter; a sample from which it is in effect (:meth:`fence`)."""
        self.set("/controller", name, value)
        return self.fence()

    def diag_after(self, node: str, n0: int, key: str, predicate=lambda d: True, timeout: float = 30.0) -> dict:
        """The first /diagnostics of ``node`` after index ``n0`` that has ``key`` and passes."""
        def found():
            with self.lock:
                lst = self.diag.get(node, [])[n0:]
            for _, d in lst:
                if key in d and predicate(d):
                    return d
            return None

        try:
            return self.wait_for(found, f"/diagnostics of {node} with {key}", timeout)
        except AssertionError as e:
            with self.lock:
                last = self.diag.get(node, [])[n0:][-2:]
            raise AssertionError(f"{e}; the last ones: {last}\n{self.logs()}") from None

    def n_diag(self, node: str) -> int:
        with self.lock:
            return len(self.diag.get(node, []))

    # ---------------------------------------------------------------- reset
    def reset(self, settle_s: float = 0.6) -> int:
        """Every changed runtime parameter back to its default, then both nodes' ~/reset (ball at
        X at rest, controller states zeroed, switch re-armed), sent together so that both
        land within a few samples; returns a sample by which both resets are in effect
        (:meth:`fence`), once ``settle_s`` of simulated time has passed after it."""
        from std_srvs.srv import Trigger

        for (node, name), _ in list(self.changed.items()):
            self.set(node, name, self.defaults[node][name])
        with self.lock:
            n0 = len(self.events)
        for attempt in range(5):
            futs = []
            for n in ("/plant_sim", "/controller"):
                cli = self._reset_cli[n]
                assert cli.wait_for_service(timeout_sec=20.0), f"{n}/reset not available"
                done = threading.Event()
                f = cli.call_async(Trigger.Request())
                f.add_done_callback(lambda _f, done=done: done.set())
                futs.append((cli, f, done))
            ok = all(d.wait(2.0 * (attempt + 1)) for _, _, d in futs)
            if ok and all(f.result().success for _, f, _ in futs):
                break
            for cli, f, _ in futs:  # a response lost just after discovery: send again
                if not f.done():
                    cli.remove_pending_request(f)
        else:
            raise AssertionError("the nodes did not answer ~/reset")

        def plant_reset():
            with self.lock:
                ev = [e for e in self.events[n0:] if e.get("kind") == "reset"]
            return ev[-1] if ev else None

        self.wait_for(plant_reset, "the plant's 'reset' event")
        k = self.fence()  # both resets are in effect: the detector is armed by k + 500
        self.wait_k(k + int(settle_s / TS_S))
        return k

    # ---------------------------------------------------------------- windows
    def window(self, k0: int, k1: int, need: int = 200, key: str = "x") -> dict:
        """The tap's arrays over samples [k0, k1), once they are all in. On a loaded machine
        the tap may lose samples (best effort): the window is then extended, up to four times
        its length, until it holds ``need`` samples of ``key``."""
        n = k1 - k0
        while True:
            self.wait_k(k1 + 20)
            got = int(np.isfinite(getattr(self.tap, key)[k0:k1]).sum())
            if got >= need or k1 - k0 >= 4 * n:
                break
            k1 += n
        assert got >= need, f"only {got} samples of {key} in [{k0}, {k1})"
        return {a: getattr(self.tap, a)[k0:k1].copy() for a in ("x", "v", "i", "y", "u", "sw")}

    def active_since(self, k0: int) -> list[tuple[int, str]]:
        with self.lock:
            return [(k, n) for k, n in self.active if k >= k0]

    def last_active(self) -> str | None:
        with self.lock:
            return self.active[-1][1] if self.active else None


def nanmean(a):
    a = a[np.isfinite(a)]
    assert len(a) > 0, "no samples"
    return float(a.mean())


def eff_current(w) -> float:
    """The current whose force k (i/(x+x0))^2 is the window's mean magnetic force per unit k:
    (X + x0) sqrt(mean((i/(x+x0))^2)), from the applied current and the true gap of the same
    sample. With the ball held (mean acceleration ~ 0) the force law predicts it exactly:
    eq_current(m, F, c); the plain mean current is lower by the current noise's share."""
    ok = np.isfinite(w["x"]) & np.isfinite(w["i"])
    return (X + X0_M) * math.sqrt(float(np.mean((w["i"][ok] / (w["x"][ok] + X0_M)) ** 2)))


def command_lag(rig: Rig, k0: int, k1: int, need: int = 100) -> Counter:
    """For each sample j of [k0, k1): n such that the current applied at t_j (true_state) is
    exactly the command of sample j - n (coil_current). Exact float equality: the plant applies
    the command's value (a unipolar driver clips to [0, 2] A, which a held ball never reaches);
    the sensor noise makes consecutive commands distinct. Extended (up to 4x) until ``need``
    samples have both."""
    i, u = rig.tap.i, rig.tap.u
    lags = Counter()
    n, j0 = k1 - k0, k0
    while True:
        rig.wait_k(k1 + 20)
        for j in range(j0, k1):
            if not math.isfinite(i[j]):
                continue
            for lag in range(0, 8):
                if u[j - lag] == i[j]:
                    lags[lag] += 1
                    break
        if sum(lags.values()) >= need or k1 - k0 >= 4 * n:
            return lags
        j0, k1 = k1, k1 + n


def predicted_lag(latency_s: float, delay_s: float) -> int:
    """The documented timing model (gimc_ros/sim/simulator.py, the plant's specs): the command
    of sample k takes effect latency + delay after t_k (rounded to the 0.1 ms step) and is held;
    so at t_j the coil carries the command of sample j - n, n = the first whole number of
    samples past the command's effect time (values off the 0.1 ms grid's sample boundaries)."""
    total = latency_s + delay_s
    assert abs(total / TS_S - round(total / TS_S)) > 0.05, "on a sample boundary: ambiguous"
    return int(math.floor(total / TS_S)) + 1


def dominant(c: Counter, n_min: int = 100) -> int:
    total = sum(c.values())
    assert total >= n_min, f"only {total} samples with both the applied current and a command: {c}"
    lag, n = c.most_common(1)[0]
    assert n >= 0.95 * total, f"no single lag: {c}"
    return lag


# ------------------------------------------------------------------------------------ fixture
@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    LOCK_DIR.mkdir(exist_ok=True)
    lock = open(LOCK_DIR / f"{DOMAIN}.lock", "w")
    end = time.monotonic() + 300
    while True:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            assert time.monotonic() < end, f"ROS_DOMAIN_ID {DOMAIN} stayed locked for 300 s"
            time.sleep(0.5)
    r = Rig(tmp_path_factory.mktemp("param_effects"))
    try:
        r.start()
        r.wait_k(1000)  # levitating, the detector armed
        yield r
    finally:
        r.close()
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()


# ------------------------------------------------------------------------------------ registry
def runtime_params() -> set[tuple[str, str]]:
    from gimc_ros.control.design import load_threshold
    from gimc_ros.ros.specs import controller_specs, plant_specs

    return ({("/plant_sim", s.name) for s in plant_specs() if not s.read_only}
            | {("/controller", s.name) for s in controller_specs(load_threshold()) if not s.read_only})


def test_every_runtime_parameter_has_an_effect_check():
    """Static: a runtime (not read-only) parameter added to either node's specs without an
    effect check in this file fails here; so does a check for a parameter that is no longer
    runtime."""
    have = set(EFFECT_CHECKS)
    want = runtime_params()
    assert want - have == set(), f"runtime parameters without an effect check: {sorted(want - have)}"
    assert have - want == set(), f"effect checks for parameters that are not runtime: {sorted(have - want)}"


# ------------------------------------------------------------------------------------ nominal
BASE = {}  #: the nominal loop's figures, for the checks that compare with it


def test_nominal_baseline(rig):
    """The reference every check is compared with: at the defaults the ball is held at X, the
    magnetic force balances m g (the force law at Table I), the sensor noise is the default 2 um,
    the command of sample k is on the coil at t_{k+1} (0.2 ms latency), K0 is the controller."""
    k0 = rig.reset(settle_s=0.3)
    w = rig.window(k0 + 300, k0 + 1000)
    BASE["mean_i"] = nanmean(w["i"])
    assert abs(nanmean(w["x"]) - X) < 20e-6
    assert eff_current(w) == pytest.approx(I_NOM, rel=0.01)
    assert np.nanstd(w["y"] - w["x"]) == pytest.approx(2e-6, rel=0.2)
    assert dominant(command_lag(rig, k0 + 300, k0 + 1000)) == predicted_lag(0.0002, 0.0)
    assert not switch_values(w).any()
    rig.wait_for(lambda: rig.last_active() == "K0", "active_controller K0")


# ------------------------------------------------------------------------------------ plant: sensor
@effect(("/plant_sim", "sensor_bias_m"))
def test_sensor_bias_moves_the_true_gap_by_minus_the_bias(rig):
    """measured = x + b: the loop holds the measured gap at X, so the true gap goes to X - b.
    b = -0.4 mm (the ball moves down, away from the magnet). Catches: a bias not added to the
    measurement (the true gap would stay at X), a bias of the wrong sign (X - 0.4 mm)."""
    rig.reset()
    b = -0.4e-3
    k = rig.set_plant("sensor_bias_m", b)
    w = rig.window(k + 600, k + 1300)
    assert nanmean(w["x"]) - X == pytest.approx(-b, rel=0.1)
    assert nanmean(w["y"]) == pytest.approx(X, abs=20e-6)  # what the loop regulates


@effect(("/plant_sim", "sensor_gain"))
def test_sensor_gain_moves_the_true_gap_to_x_over_gain(rig):
    """measured = g x: the loop holds g x at X, so x = X / g = 5.556 mm for g = 0.9 (down).
    Catches: a gain not applied (x stays at 5 mm), applied as a division (x = 0.9 X)."""
    rig.reset()
    g = 0.9
    k = rig.set_plant("sensor_gain", g)
    w = rig.window(k + 600, k + 1300)
    assert nanmean(w["x"]) - X == pytest.approx(X / g - X, rel=0.1)
    assert nanmean(w["y"]) == pytest.approx(X, abs=20e-6)


@effect(("/plant_sim", "noise_std_m"))
def test_noise_std_is_the_spread_of_measured_minus_true_gap(rig):
    """The measured gap of sample k minus the true gap of the same sample is the sensor noise:
    its standard deviation is the set value (20 um; 2 um at the default, test_nominal_baseline),
    its mean zero. Catches: noise_std_m ignored (2 um), scaled wrongly, or biased."""
    rig.reset()
    s = 20e-6
    k = rig.set_plant("noise_std_m", s)
    w = rig.window(k, k + 700)
    d = w["y"] - w["x"]
    d = d[np.isfinite(d)]
    assert len(d) >= 100
    assert float(np.std(d)) == pytest.approx(s, rel=0.2)
    assert abs(float(np.mean(d))) < 0.2 * s


# ------------------------------------------------------------------------------------ plant: force law
def _current_after(rig, name, value):
    rig.reset()
    k = rig.set_plant(name, value)
    # after the fault: K0's transient, the switch to K (the detector armed) and K's transient
    w = rig.window(k + 600, k + 1300)
    # the loop integrates: the ball is back at X, so the force law alone sets the current
    assert nanmean(w["x"]) == pytest.approx(X, abs=20e-6)
    return w


def _assert_current(w, predicted):
    """The magnetic force balances the new load: the effective current within 10 % of the
    predicted change from the nominal one, the plain mean current within 20 % of it."""
    change = predicted - I_NOM
    assert eff_current(w) - I_NOM == pytest.approx(change, rel=0.1), (eff_current(w), predicted)
    assert nanmean(w["i"]) - BASE.get("mean_i", I_NOM) == pytest.approx(change, rel=0.2)


@effect(("/plant_sim", "force_disturbance_N"))
def test_force_disturbance_raises_the_current_as_the_force_law_says(rig):
    """F = +1 N pushes the ball down: held at X, k (i/(X+x0))^2 = m g + F, i = 0.6055 A
    (+0.0715 A). Catches: F ignored (0.534 A), F of the wrong sign (0.4515 A)."""
    w = _current_after(rig, "force_disturbance_N", 1.0)
    _assert_current(w, eq_current(force=1.0))


@effect(("/plant_sim", "mass_kg"))
def test_mass_scales_the_current_like_its_square_root(rig):
    """m = 0.45 kg, the ball held at X: k (i/(X+x0))^2 = m g, i = I sqrt(m / m0) = 0.5997 A
    (+0.0656 A). Catches: the mass ignored (0.534 A), or a force law other than (8)-(9)
    (e.g. i linear in m: 0.673 A)."""
    w = _current_after(rig, "mass_kg", 0.45)
    _assert_current(w, eq_current(mass=0.45))


@effect(("/plant_sim", "coil_gain"))
def test_coil_gain_scales_the_current_like_one_over_its_square_root(rig):
    """c = 0.8 (a coil 20 % weaker): c k (i/(X+x0))^2 = m g, i = I / sqrt(c) = 0.5971 A
    (+0.063 A). Catches: the coil gain ignored, or applied to the current (i = I / c: 0.668 A)."""
    w = _current_after(rig, "coil_gain", 0.8)
    _assert_current(w, eq_current(coil=0.8))


# ------------------------------------------------------------------------------------ plant: timing
@effect(("/plant_sim", "delay_s"))
def test_delay_puts_an_older_command_on_the_coil(rig):
    """delay_s = 1 ms on top of the 0.2 ms lockstep latency: the command of sample k takes effect
    1.2 ms after t_k, so at t_j the coil carries the command of sample j - 2 (nominal: j - 1).
    Catches: the delay ignored (lag 1), applied twice or in samples instead of seconds (lag >= 3)."""
    rig.reset()
    k = rig.set_plant("delay_s", 0.001)
    assert dominant(command_lag(rig, k + 20, k + 520)) == predicted_lag(0.0002, 0.001) == 2


@effect(("/plant_sim", "lockstep_latency_s"))
def test_lockstep_latency_puts_an_older_command_on_the_coil(rig):
    """lockstep_latency_s = 1.1 ms (no delay): the command of sample k takes effect 1.1 ms after
    t_k: at t_j the coil carries the command of sample j - 2. Catches: the runtime value ignored
    (the start-up 0.2 ms kept: lag 1)."""
    rig.reset()
    rig.set("/plant_sim", "lockstep_latency_s", 0.0011)
    k = rig.fence()
    assert dominant(command_lag(rig, k + 20, k + 520)) == predicted_lag(0.0011, 0.0) == 2


# ------------------------------------------------------------------------------------ controller
@effect(("/controller", "reference_m"))
def test_reference_moves_the_true_gap_to_x_plus_reference(rig):
    """reference_m = +0.5 mm: the set-point is X + 0.5 mm (positive = bigger gap, down), so the
    true gap goes to 5.5 mm and the measured one with it. Catches: the reference ignored, of the
    wrong sign (4.5 mm), or in other units."""
    rig.reset()
    k = rig.set_ctl("reference_m", 0.5e-3)
    w = rig.window(k + 500, k + 1200)
    assert nanmean(w["x"]) - X == pytest.approx(0.5e-3, rel=0.1)
    assert nanmean(w["y"]) - X == pytest.approx(0.5e-3, rel=0.1)


def switch_values(w, n_min: int = 50):
    """switch_state over a window (True = q applied), the samples received."""
    s = w["sw"][np.isfinite(w["sw"])]
    assert len(s) >= n_min, f"only {len(s)} switch_state samples"
    return s > 0


def assert_switch(rig, k0: int, k1: int, on: bool, why: str = "") -> None:
    """switch_state ``on`` at every sample received in [k0, k1); else the samples that are not,
    and both nodes' logs (a red in a full run, 2026-12-23, left no more than the assertion)."""
    w = rig.window(k0, k1, key="sw", need=50)
    got = np.isfinite(w["sw"])
    wrong = np.flatnonzero(got)[switch_values(w) != on] + k0
    assert len(wrong) == 0, (f"switch_state {'off' if on else 'on'} at {len(wrong)} of {got.sum()} samples of "
                             f"[{k0}, {k0 + len(got)}), from {wrong[:8]} {why}\n{rig.logs()}")


ARM = 500  #: the detector is armed 0.5 s after a reset (start-up transients are not faults)
MARGIN = 10  #: samples: the residual and switch_state are indexed by the sample of the command


@effect(("/controller", "threshold"))
def test_a_tiny_threshold_switches_the_nominal_loop(rig):
    """J_th = 1e-9 m, far below |r| of the nominal loop (~2e-6, with the 2 um noise; the
    baseline stays on K0 at the calibrated J_th): the detector alarms on every sample, so the switch goes
    on as soon as it is armed (0.5 s after the reset) and stays: switch_state true,
    active_controller K, /diagnostics cause 'residual'. Catches: the threshold ignored (K0 all
    along on the nominal plant)."""
    k0 = rig.reset(settle_s=0.1)
    n0 = rig.n_diag("/controller")
    k = rig.set_ctl("threshold", 1e-9)
    k_on = max(k, k0 + ARM) + MARGIN
    assert_switch(rig, k_on, k_on + 500, on=True, why=f"(reset in effect by sample {k0}, J_th by {k})")
    rig.wait_for(lambda: rig.last_active() == "K", "active_controller K")
    d = rig.diag_after("/controller", n0, "switch_on", lambda d: d["switch_on"] is True and d["threshold"] == 1e-9)
    assert d["last_cause"] == "residual", d


@effect(("/controller", "mode"))
def test_mode_k0_never_switches_and_mode_k_always_applies_q(rig):
    """mode k0: q is never applied, even with the detector alarming on every sample (J_th =
    1e-9, which switches the nominal loop in auto): switch_state stays false, active_controller
    K0. mode k: q always applied, even with no alarm possible (J_th = 1e-2), from the next
    sample on: switch_state true, active_controller K, q gain 1. Catches: mode ignored either
    way (auto would switch in the first case and not in the second)."""
    k0 = rig.reset(settle_s=0.1)
    rig.set("/controller", "mode", "k0")
    k = rig.set_ctl("threshold", 1e-9)
    k1 = max(k, k0 + ARM)
    assert_switch(rig, k1, k1 + 900, on=False)
    n0 = rig.n_diag("/controller")
    d = rig.diag_after("/controller", n0, "q_gain", lambda d: d["mode"] == "k0" and d["threshold"] == 1e-9)
    assert d["q_gain"] == 0.0 and d["switch_on"] is False and d["active_controller"] == "K0", d
    rig.set("/controller", "threshold", 1e-2)
    n0 = rig.n_diag("/controller")
    k = rig.set_ctl("mode", "k")
    assert_switch(rig, k + MARGIN, k + 700, on=True)
    rig.wait_for(lambda: rig.last_active() == "K", "active_controller K")
    d = rig.diag_after("/controller", n0, "q_gain", lambda d: d["mode"] == "k")
    assert d["q_gain"] == 1.0 and d["switch_on"] is True and d["active_controller"] == "K", d


@effect(("/controller", "rule"))
def test_rules_latched_evidence_and_memoryless(rig):
    """The switch rule on the nominal loop, with an alarm on every sample (J_th = 1e-9) that is
    then taken away (J_th back to the calibrated value, which the nominal |r| never reaches),
    as docs/detection.md and the parameter's description say:
    latched: on at the first alarm and still on 1.2 s after the alarm has gone (until a reset);
    evidence (the default): back to K0 once the residual has been quiet (< J_th / 2) for
    quiet_s = 0.5 s after the alarm went: the switch-off 0.5 s (0.45-0.55 s) after the change;
    memoryless (the paper): on exactly while |r| > J_th: off at the first sample without the
    alarm.
    Catches: any of the three ignored (latched behaving as evidence switches off after 0.5 s;
    evidence as memoryless at once, as latched never; memoryless as either late or never)."""
    from gimc_ros.control.design import load_threshold

    jth = load_threshold()

    def off_after_alarm_goes():
        """J_th back to the calibrated value; the sample at which the switch went off (from
        /diagnostics: the stamp of the measurement that switched), and samples before and
        after which the change was made."""
        n0 = rig.n_diag("/controller")
        kb = rig.fence()
        ka = rig.set_ctl("threshold", jth)
        d = rig.diag_after("/controller", n0, "last_switch_stamp_ns", lambda d: d["switch_on"] is False
                           and d["threshold"] == pytest.approx(jth, rel=1e-4)
                           and d["last_switch_stamp_ns"] >= rig.stamp_ns(kb))
        return rig.sample_of(d["last_switch_stamp_ns"]), kb, ka, d

    k0 = rig.reset(settle_s=0.1)
    # latched
    rig.set("/controller", "rule", "latched")
    k = rig.set_ctl("threshold", 1e-9)
    rig.wait_k(max(k, k0 + ARM) + 700)  # on for longer than evidence needs to have seen the alarm
    rig.wait_for(lambda: rig.last_active() == "K", "latched: active_controller K")
    k = rig.set_ctl("threshold", jth)
    assert_switch(rig, k, k + 1200, on=True, why="latched switched off without a reset")
    assert rig.last_active() == "K"
    # evidence (re-armed by the change: off), on at the alarm, the residual seen above J_th / 2
    # for settle_s = 0.5 s
    rig.set("/controller", "rule", "evidence")
    k = rig.set_ctl("threshold", 1e-9)
    rig.wait_k(k + 700)
    rig.wait_for(lambda: rig.last_active() == "K", "evidence: active_controller K")
    k_off, kb, ka, d = off_after_alarm_goes()
    assert d["last_cause"] == "evidence_quiet", d
    assert kb + 450 <= k_off <= ka + 550, (kb, ka, k_off)
    # memoryless
    rig.set("/controller", "rule", "memoryless")
    k = rig.set_ctl("threshold", 1e-9)
    rig.wait_k(k + 100)
    rig.wait_for(lambda: rig.last_active() == "K", "memoryless: active_controller K")
    k_off, kb, ka, d = off_after_alarm_goes()
    assert d["last_cause"] == "below_threshold", d
    assert kb <= k_off <= ka + 1, (kb, ka, k_off)
    rig.wait_for(lambda: rig.last_active() == "K0", "memoryless: active_controller K0")


@effect(("/controller", "detector"))
def test_detector_residual_ignores_the_energy_and_combined_uses_it(rig):
    """With J_th at its maximum (1e-2 m: |r| alone can never switch) and 20 um of sensor noise
    (ten times the default), the energy statistic, the EWMA of (f - r)^2, is far above E_th:
    'residual' (|r| > J_th only) keeps K0 although /diagnostics shows energy > E_th;
    'combined' (|r| > J_th or energy > E_th) switches at once, cause 'energy'. Catches: the
    detector ignored either way."""
    k0 = rig.reset(settle_s=0.1)
    e_th = rig.s.get_params("/controller", ["energy_threshold"])["energy_threshold"]  # calibrated
    rig.set("/controller", "threshold", 1e-2)
    rig.set("/controller", "detector", "residual")
    n0 = rig.n_diag("/controller")
    k = max(rig.set_plant("noise_std_m", 20e-6), k0 + ARM)
    assert_switch(rig, k, k + 700, on=False)
    d = rig.diag_after("/controller", n0, "energy", lambda d: d["detector"] == "residual"
                       and d["energy"] > e_th, timeout=30)
    assert d["switch_on"] is False
    n0 = rig.n_diag("/controller")
    k = rig.set_ctl("detector", "combined")
    assert_switch(rig, k + MARGIN, k + 500, on=True)
    d = rig.diag_after("/controller", n0, "switch_on", lambda d: d["switch_on"] is True and d["detector"] == "combined")
    assert d["last_cause"] == "energy"


@effect(("/controller", "ramp_s"))
def test_ramp_s_spreads_the_switch_over_its_time(rig):
    """ramp_s = 3 s: after the switch goes on (J_th = 1e-9), q's gain moves from 0 to 1 at
    dt / ramp_s per sample: every /diagnostics during the ramp has 0 < q_gain < 1, and between
    two of them q_gain grew by (measurements between them) x 1 ms / 3 s (+-5 %); then
    active_controller K. With ramp_s = 0
    (test_a_tiny_threshold_switches_the_nominal_loop) q_gain goes from 0 to 1 at once.
    Catches: ramp_s ignored (no diagnostics inside a ramp), taken in other units."""
    k0 = rig.reset(settle_s=0.1)
    rig.set("/controller", "ramp_s", 3.0)
    n0 = rig.n_diag("/controller")
    k = rig.set_ctl("threshold", 1e-9)
    rig.wait_k(max(k, k0 + ARM) + 3100)
    rig.diag_after("/controller", n0, "q_gain", lambda d: d["threshold"] == 1e-9 and d["q_gain"] == 1.0)
    with rig.lock:
        ramp = [d for _, d in rig.diag["/controller"][n0:] if d.get("threshold") == 1e-9 and 0.0 < d["q_gain"] < 1.0]
    assert len(ramp) >= 2, f"{len(ramp)} diagnostics inside the ramp"
    a, b = ramp[0], ramp[-1]
    assert b["received"] - a["received"] >= 1000, (a, b)
    slope = (b["q_gain"] - a["q_gain"]) / (b["received"] - a["received"])  # per measurement
    assert TS_S / slope == pytest.approx(3.0, rel=0.05), [(d["received"], d["q_gain"]) for d in ramp]
    assert all(d2["q_gain"] >= d1["q_gain"] for d1, d2 in zip(ramp, ramp[1:]))
    # (active_controller, depth 1, says 'K0->K' during the ramp, but a reader may get only the
    # latest state: not asserted)
    rig.wait_for(lambda: rig.last_active() == "K", "active_controller K after the ramp")


@effect(("/controller", "switch_init"))
def test_switch_init_what_the_switch_on_does_to_the_command(rig):
    """A noise-free plant with F = +0.5 N held by K0 (the coil carries I_F = 0.5709 A by the
    force law, K0's integral part holding I_F - I), then the switch goes on (mode auto, J_th =
    1e-9) with each switch_init; the command of the switching sample against the one before:
    'bumpless' (f = q = 0, K0's states kept): continuous (within 1 mA);
    'k_reset' (K from zero state): the integral part is gone, the command is the bias current
    I = 0.5341 A at the operating point (a jump of I - I_F = -0.037 A, +-15 %);
    'running' and 'q_reset' (Q has run, or q starts from D_Q f, on the disturbed plant's
    residual): a kick far beyond the integral part (> 3 |I_F - I|).
    Catches: switch_init ignored (all four would behave as 'bumpless')."""
    rig.reset(settle_s=0.1)
    i_f = eq_current(force=0.5)
    rig.set_plant("noise_std_m", 0.0)
    rig.set_plant("force_disturbance_N", 0.5)
    rig.set("/controller", "mode", "k0")
    k = rig.set_ctl("threshold", 1e-9)
    jumps = {}
    for init in ("bumpless", "k_reset", "running", "q_reset"):
        for _ in range(8):  # again if the tap lost the command of the switching sample
            rig.wait_k(k + 900)  # K0 holds the disturbed ball at rest
            rig.set("/controller", "switch_init", init)
            n0 = rig.n_diag("/controller")
            rig.set("/controller", "mode", "auto")
            d = rig.diag_after("/controller", n0, "last_switch_stamp_ns", lambda d, k=k: d["switch_on"] is True
                               and d["mode"] == "auto" and d["last_switch_stamp_ns"] > rig.stamp_ns(k))
            ks = rig.sample_of(d["last_switch_stamp_ns"])
            rig.wait_k(ks + 30)
            k = rig.set_ctl("mode", "k0")
            # the command of sample j: coil_current, or the coil's current at t_{j+1}
            # (test_nominal_baseline); noise-free and at rest, the commands before the switch
            # are all the same
            t = rig.tap
            first = t.u[ks] if math.isfinite(t.u[ks]) else t.i[ks + 1]
            before = np.concatenate([t.u[ks - 30:ks], t.i[ks - 29:ks + 1]])
            before = before[np.isfinite(before)]
            if math.isfinite(first) and len(before):
                break
        else:
            raise AssertionError(f"{init}: the command of the switching sample never received")
        assert np.ptp(before) < 1e-4 and before[-1] == pytest.approx(i_f, rel=2e-3), \
            f"{init}: K0 did not hold the disturbed ball at rest: {before}"
        jumps[init] = (float(before[-1]), float(first))
    print("switch-on command (before, at the switch):", jumps)
    b, f = jumps["bumpless"]
    assert abs(f - b) < 1e-3, jumps
    b, f = jumps["k_reset"]
    assert f == pytest.approx(I_NOM, abs=0.15 * (i_f - I_NOM)), jumps
    for init in ("running", "q_reset"):
        b, f = jumps[init]
        assert abs(f - b) > 3 * (i_f - I_NOM), (init, jumps)
