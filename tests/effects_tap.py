"""The parameter-effect tests' fixed facts and their tap (tests/test_param_effects.py,
tests/test_switch_params.py): Table I's constants and the force law (8)-(9) written out from the
paper (not imported from the code under test), the effect-check registry, and ``Tap``, one thread
reading the 1 kHz topics into arrays indexed by sample k."""
from __future__ import annotations

import functools
import math
import threading
from pathlib import Path

import numpy as np
from conftest import PARAM_EFFECTS_DOMAIN

ROOT = Path(__file__).resolve().parents[1]
#: the parameter-effect modules' fixed ROS_DOMAIN_ID (conftest's allocator never hands it out);
#: their rig locks it in conftest's lock directory, so two runs wait for each other (the
#: modules' rigs run one after the other)
DOMAIN = PARAM_EFFECTS_DOMAIN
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
        """Stop the thread and destroy the raw subscriptions and the wait set: they hold the node
        and the context, so the DDS participant would outlive ``RosSession.close`` without it."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        for _, s, _ in self._subs:
            s.destroy_when_not_in_use()
        self._ws.destroy_when_not_in_use()


# ------------------------------------------------------------------------------------ the rig
