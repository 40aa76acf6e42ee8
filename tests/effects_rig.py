"""The parameter-effect tests' rig (tests/test_param_effects.py, tests/test_switch_params.py):
the two node processes on their own locked ROS_DOMAIN_ID, the parameter service, the tap; the
window, lag and switch helpers the checks share; ``rig_for_module``, each module's fixture."""
from __future__ import annotations

import fcntl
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
from conftest import LOCK_DIR, clear_stale_shm_ports, stop_processes
from effects_tap import DOMAIN, ROOT, TS_S, X0_M, Tap, X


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
        self.s = RosSession("pytest_effects", domain=DOMAIN, call_timeout_s=20.0)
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
        ok, reason = self.s.set_param(node, name, value)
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


def rig_for_module(tmp_path_factory):
    """One rig for a test module (a module's ``rig`` fixture yields from this): the domain's
    lock held, both nodes started and levitating with the detector armed."""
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
    clear_stale_shm_ports(DOMAIN)  # as conftest's allocator does for its domains
    r = None
    try:
        r = Rig(tmp_path_factory.mktemp("param_effects"))
        r.start()
        r.wait_k(1000)  # levitating, the detector armed
        yield r
    finally:
        if r is not None:
            r.close()
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()


def runtime_params() -> set[tuple[str, str]]:
    from gimc_ros.control.design import load_threshold
    from gimc_ros.ros.specs import controller_specs, plant_specs

    return ({("/plant_sim", s.name) for s in plant_specs() if not s.read_only}
            | {("/controller", s.name) for s in controller_specs(load_threshold()) if not s.read_only})

