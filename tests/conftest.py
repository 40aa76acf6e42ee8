"""Fixtures for the end-to-end tests: real node processes over real DDS.

Every test gets its own ROS_DOMAIN_ID (100-230 less 174, the parameter rig's), reserved with an
flock in /tmp so concurrent pytest runs on the same machine never share one, never reused within a
session; every process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, in its own process
group, and is killed (SIGINT, then SIGKILL of the group) at teardown. Every wait has a timeout.
"""
from __future__ import annotations

import fcntl
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

# the shared helpers' asserts report their operands as the test modules' do
pytest.register_assert_rewrite("liveloop", "effects_rig", "effects_tap")

ROOT = Path(__file__).resolve().parents[1]
LOCK_DIR = Path("/tmp/gimc_ros_domain_locks")
PARAM_EFFECTS_DOMAIN = 174  #: tests/effects_rig.py's own, fixed (its lock is the same kind)
DOMAINS = [d for d in range(100, 231) if d != PARAM_EFFECTS_DOMAIN]
_used: set[int] = set()


@pytest.fixture
def ros_domain():
    yield from _reserve_domain()


@pytest.fixture(scope="module")
def module_ros_domain():
    """One domain for a module's shared node session (module-scoped fixtures)."""
    yield from _reserve_domain()


SHM_DIR = Path("/dev/shm")
SHM_PORT = re.compile(r"(?:sem\.)?fastrtps_port(\d+)(?:_el|_mutex)?")


def shm_port_files(domain: int) -> list[Path]:
    """The Fast DDS shared-memory port files of ``domain`` in /dev/shm (its ports are 7400 + 250 *
    domain + 0..249): each port's segment, its ``_el`` lock and its ``sem.*_mutex``."""
    lo = 7400 + 250 * domain
    return sorted(f for f in SHM_DIR.glob("*fastrtps_port*")
                  if (m := SHM_PORT.fullmatch(f.name)) and lo <= int(m.group(1)) < lo + 250)


def clear_stale_shm_ports(domain: int) -> list[str]:
    """Remove the shared-memory port files of ``domain`` that dead processes left (the tests'
    SIGKILLs; Fast DDS removes a port only on a clean exit). The domain is reserved for this test
    (flock) and none of its processes has started, so no process of this suite owns them (a
    process outside it on the domain, e.g. ``gimc demo``'s, would lose its ports). A day of clean-clone
    runs leaves ~380 such files, and a test's node could then open a port that a dead process of
    an earlier run made: suspected in a restarted controller that received no gap in 30 s, twice
    (docs/reliability.md, 2026-12-23 evening). Returns the names removed."""
    removed = []
    for f in shm_port_files(domain):
        try:
            f.unlink()
            removed.append(f.name)
        except OSError:  # gone meanwhile, or another user's
            pass
    return removed


def shm_port_report(domain: int) -> list[str]:
    """The domain's shared-memory port files with their mtimes, for a failure's message."""
    out = []
    for f in shm_port_files(domain):
        try:
            out.append(f"{f.name}@{time.strftime('%H:%M:%S', time.localtime(f.stat().st_mtime))}")
        except OSError:
            pass
    return out


def _reserve_domain():
    LOCK_DIR.mkdir(exist_ok=True)
    n = len(DOMAINS)
    start = (os.getpid() * 7) % n
    for i in range(n):
        d = DOMAINS[(start + i) % n]
        if d in _used:
            continue
        f = open(LOCK_DIR / f"{d}.lock", "w")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            continue
        _used.add(d)
        clear_stale_shm_ports(d)
        try:
            yield d
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()
        return
    raise RuntimeError("no free ROS_DOMAIN_ID in 100-230 (less 174)")


#: what a hot loop may leave allocated and peak at, in bytes: its state at the end holds a few
#: fresh floats and tuples (472-744 B measured), while a leak of one float a sample over the
#: 2000 samples traced would be 16-96 kB
ALLOC_LEFT_MAX, ALLOC_PEAK_MAX = 4096, 8192


def allocations(fn) -> tuple[int, int]:
    """The bytes a second ``fn()`` leaves allocated and its peak, by tracemalloc, with the cyclic
    GC held off meanwhile (a collection in the window runs other tests' finalizers, not
    ``fn``'s); the first call, untraced, warms ``fn``'s code. Tight bounds went red: 716 B left
    in one clean-clone CI run of test_step_hold_and_causes_allocate_nothing against 512."""
    import gc
    import tracemalloc

    fn()
    gc.collect()
    gc.disable()
    try:
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        fn()
        cur, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    finally:
        gc.enable()
    return cur - base, peak - base


def node_env(domain: int) -> dict:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain)
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("ROS_STATIC_PEERS", None)
    env.pop("GIMC_EXECUTOR", None)
    return env


class NodeProcs:
    def __init__(self, domain: int, logdir: Path):
        self.domain = domain
        self.logdir = logdir
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []

    def start(self, which: str, *ros_args: str, executor: str = "single", node_args=()) -> subprocess.Popen:
        module = {"plant": "plant_sim_node",
                  "controller": "controller_node",
                  "recorder": "gimc_ros.ros.recorder"}[which]
        log, i = self.logdir / f"{which}.log", 1
        while log.exists():  # a restarted node: its own log, the first one's kept
            i += 1
            log = self.logdir / f"{which}-{i}.log"
        cmd = [sys.executable, "-m", module, "--executor", executor, *node_args]
        if ros_args:
            cmd += ["--ros-args", *ros_args]
        p = subprocess.Popen(cmd, env=node_env(self.domain), cwd=ROOT, stdout=open(log, "w"),
                             stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append((which, p, log))
        return p

    def forget(self, proc: subprocess.Popen) -> None:
        """A process the test stopped or killed on purpose: its exit is no longer a failure."""
        self.procs = [t for t in self.procs if t[1] is not proc]

    def log(self, which: str) -> str:
        """The log of the latest ``which`` still in :attr:`procs`."""
        for w, _, log in reversed(self.procs):
            if w == which:
                return log.read_text()
        return ""

    def alive(self) -> None:
        for w, p, log in self.procs:
            assert p.poll() is None, f"{w} exited with {p.returncode}:\n{log.read_text()[-3000:]}"

    def stop_all(self) -> list:
        return stop_processes([p for _, p, _ in self.procs])


def stop_processes(procs, timeout_s: float = 5.0) -> list:
    """SIGINT to each process group, SIGKILL after ``timeout_s``; the exit codes."""
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
    codes = []
    for p in procs:
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=5)
        codes.append(p.returncode)
    return codes


@pytest.fixture
def rclpy_default_context(ros_domain, monkeypatch):
    """rclpy's default context on the test's domain, in this process, as the nodes' ``main`` makes
    it (for in-process node tests); the ROS_ variables of :func:`node_env` set; shut down after the
    test, which destroys its own nodes first. Yields the domain."""
    import rclpy

    for k, v in node_env(ros_domain).items():
        if k.startswith("ROS_"):
            monkeypatch.setenv(k, v)
    rclpy.init(args=[], domain_id=ros_domain)
    try:
        yield ros_domain
    finally:
        rclpy.try_shutdown()


@pytest.fixture
def nodes(ros_domain, tmp_path):
    n = NodeProcs(ros_domain, tmp_path)
    yield n
    n.stop_all()


class Probe:
    """Test-side observer: true_state (t_sim from the plant's latched plant_clock), events,
    active_controller, /diagnostics; parameter services through RosSession."""

    def __init__(self, session):
        self.s = session
        self.lock = threading.Lock()
        self.stamp0 = None
        self._early = []  # true_state received before plant_clock: (stamp_ns, gap, vel, current)
        self.states = []  # (t_sim, gap, vel, current)
        self.events = []
        self.clocks = []  # plant_clock messages, in order
        self.active = []  # (t_sim at reception, name)
        self.diag = {}  # node -> list of (stamp_s, values)
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState

        # a deep best-effort reader: on a loaded machine this Python executor falls behind the
        # 1 kHz stream, and the topic table's depth 1 then drops most samples (seen: 9 in 0.3 s)
        session.node.create_subscription(JointState, "true_state", self._state,
                                         QoSProfile(depth=2000, reliability=ReliabilityPolicy.BEST_EFFORT))
        session.subscribe("events", self._event)
        session.subscribe("plant_clock", self._clock)
        session.subscribe("active_controller", self._active)
        session.subscribe("/diagnostics", self._diag)
        # a raw gap reader: counts as a gap subscriber for the plant's wait_for_subscribers
        from sensor_msgs.msg import Range

        from gimc_ros.ros.qos import SENSOR_QOS

        session.node.create_subscription(Range, "gap", lambda b: None, SENSOR_QOS, raw=True)

    @property
    def t_sim(self) -> float:
        with self.lock:
            return self.states[-1][0] if self.states else -math.inf

    def _state(self, m):
        st = m.header.stamp
        ns = st.sec * 1_000_000_000 + st.nanosec
        with self.lock:
            if self.stamp0 is None:  # the reliable plant_clock may match later than true_state
                self._early.append((ns, m.position[0], m.velocity[0], m.effort[0]))
                return
            self.states.append(((ns - self.stamp0) * 1e-9, m.position[0], m.velocity[0], m.effort[0]))

    def _clock(self, m):
        from gimc_ros.ros.plant_clock import parse

        clock = parse(m.data)
        with self.lock:
            self.clocks.append(clock)
            if clock.stamp0_ns != self.stamp0:  # the first plant run, or a new one
                self.stamp0 = clock.stamp0_ns
                early = [((ns - self.stamp0) * 1e-9, *rest) for ns, *rest in self._early if ns >= self.stamp0]
                self.states[:0] = early
                self._early = []

    def _event(self, m):
        e = json.loads(m.data)
        with self.lock:
            e["t_rx"] = self.states[-1][0] if self.states else -math.inf  # on t_sim's clock (stamps):
            self.events.append(e)  # an event's own t_s is the simulator's, which a stall skip holds back

    def _active(self, m):
        with self.lock:
            self.active.append((self.states[-1][0] if self.states else -1.0, m.data))

    def _diag(self, m):
        from gimc_ros.ros.session import diag_values

        for st in m.status:
            name = st.name.split(":")[0]
            stamp = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
            with self.lock:
                self.diag.setdefault(name, []).append((stamp, diag_values(st)))

    def wait_sim(self, t: float, timeout: float, procs: NodeProcs | None = None) -> None:
        end = time.monotonic() + timeout
        while self.t_sim < t:
            if procs is not None:
                procs.alive()
            if time.monotonic() >= end:
                raise AssertionError(f"simulation time {self.t_sim:.3f} s < {t} s after {timeout} s; "
                                     + self._why_no_time(procs))
            time.sleep(0.05)

    def _why_no_time(self, procs: NodeProcs | None) -> str:
        """What the probe has seen, and the nodes' last log lines: why t_sim did not advance."""
        with self.lock:
            seen = (f"plant_clock {'received' if self.stamp0 is not None else 'NOT received'}, "
                    f"true_state {len(self.states)} (+{len(self._early)} before plant_clock), "
                    f"events {[e.get('kind') for e in self.events][-10:]}")
        if procs is not None:
            for w, _, log in procs.procs:
                seen += f"\n--- {w} log (tail) ---\n" + log.read_text()[-1500:]
        return seen

    def contacts(self) -> list:
        with self.lock:
            return [e for e in self.events if e.get("kind") in ("touch", "drop")]

    def gaps(self, t_from: float = -math.inf, t_to: float = math.inf):
        import numpy as np

        with self.lock:
            a = np.array([s for s in self.states if t_from <= s[0] <= t_to])
        return a


def assert_domain_silent(session, domain: int, look_s: float = 0.3, linger_s: float = 25.0) -> None:
    """Before a test starts its nodes: no other node in its fresh domain. A stray process (seen: a
    manual plant left on domain 176 spoiled four CI runs with cross-talk) fails here, named, not
    later as a mystery. A node seen is given ``linger_s`` to vanish: a participant killed by an
    earlier run on the same domain stays in the graph until its lease runs out."""
    own, t0 = session.node.get_name(), time.monotonic()
    while True:
        others = sorted(f"{ns.rstrip('/')}/{n}" for n, ns in session.node.get_node_names_and_namespaces() if n != own)
        t = time.monotonic() - t0
        if not others and t >= look_s:
            return
        assert not others or t < linger_s, f"ROS_DOMAIN_ID {domain} is not silent: {others} (a stray process?)"
        time.sleep(0.05)


@pytest.fixture
def probe(ros_domain):
    from gimc_ros.ros.session import RosSession

    s = RosSession("pytest_probe", domain=ros_domain, call_timeout_s=20.0)
    assert_domain_silent(s, ros_domain)
    p = Probe(s)
    yield p
    s.close()
