"""The native hot path's step (gimc_ros/ros/hotloop.c) against GimcStepper, sample by sample.

Both steppers see the same measurements of one closed loop (the simulator driven by the Python
command, with faults, set-point moves, evidence holds, bad measurements and configuration
changes at run time); every output must be bit-identical. The node-level behaviour of the
native loop is what every node test exercises (hot_path: native is the default)."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from gimc_ros.control.design import GimcDesign, load_threshold
from gimc_ros.control.detector import CAUSES, SWITCH_RULES
from gimc_ros.control.plant import NOMINAL
from gimc_ros.control.stepper import DETECTORS, SWITCH_INITS, GimcStepper
from gimc_ros.ros import native
from gimc_ros.sim.simulator import MaglevSimulator, SimConfig


@pytest.fixture(scope="module")
def design():
    return GimcDesign.build()


@pytest.fixture(scope="module")
def lib():
    return native.load()


def _run(design, lib, n=3500, seed=3, changes=(), **kw):
    """The closed loop on the Python command; returns the number of samples compared."""
    py = GimcStepper(design, load_threshold(), arm_after_s=0.2, **kw)
    c = native.NativeStepper(py, lib)
    sim = MaglevSimulator(SimConfig(params=NOMINAL, seed=seed))
    rng = np.random.default_rng(seed)
    holds = set(rng.integers(300, n, 6).tolist())
    bad = set(rng.integers(300, n, 4).tolist())
    for k in range(n):
        if k == 600:
            sim.delay_s = 1.5e-3  # a fault: the detector switches
        if k == 1300:
            sim.delay_s = 0.0  # and it clears: the rules switch back (or not)
        if k == 2300:
            sim.mass_kg = 0.3  # a fault visible under K, then cleared
        if k == 2800:
            sim.mass_kg = NOMINAL.mass_kg
        for at, fn in changes:
            if at == k:
                fn(py)
                c.apply(native.config_ops(py) + [("switch_reset", 0, 0)] * fn.reset)
        ref = 1e-3 if 400 <= k < 800 else (-5e-4 if 1800 <= k < 2100 else 0.0)
        y = sim.measure()
        if k in bad:
            y = math.nan if k % 2 else 0.05
        if k in holds:
            py.hold_evidence(k % 40)
            c.hold_evidence(k % 40)
        a = py.step(y, ref)
        b = c.step(y, ref)
        got = (b[0], b[1], b[2], b[3], b[4], bool(b[5]), bool(b[6]), bool(b[7]), bool(b[8]), b[9], CAUSES[int(b[10])])
        want = (a.current_A, a.residual_f, a.residual_r, a.energy, a.slow, a.gated, a.held, a.switch_on, a.valid,
                py.q_gain, py.last_cause)
        assert got == want, (k, kw, got, want)
        sim.command(a.current_A, 2e-4)
        sim.advance()
    assert (c.stats()["bad_measurements"], c.stats()["evidence_holds"]) == (py.bad_measurements, py.evidence_holds)
    if py.mode == "auto":  # the switch logic ran: on, and for the rules that leave K by then, back
        assert py.switch.switches >= (2 if py.switch.rule == "memoryless" else 1)
    c.close()
    return n


@pytest.mark.parametrize("rule,switch_init,detector",
                         list(itertools.product(SWITCH_RULES, SWITCH_INITS, DETECTORS)))
def test_native_step_is_bit_identical_auto(design, lib, rule, switch_init, detector):
    assert _run(design, lib, rule=rule, switch_init=switch_init, detector=detector) == 3500


@pytest.mark.parametrize("mode,ramp_s", [("k0", 0.0), ("k", 0.0), ("auto", 0.05), ("k", 0.2)])
def test_native_step_is_bit_identical_modes_and_ramps(design, lib, mode, ramp_s):
    _run(design, lib, mode=mode, ramp_s=ramp_s)


def _change(fn, reset=False):
    fn.reset = reset
    return fn


def test_native_step_follows_configuration_changes(design, lib):
    """Run-time changes as the node posts them: threshold, rule, detector, mode, init, ramp."""
    changes = [(700, _change(lambda s: setattr(s, "threshold", 3e-5))),
               (900, _change(lambda s: s.set_rule("hysteresis"), reset=True)),
               (1200, _change(lambda s: s.set_detector("residual"), reset=True)),
               (1400, _change(lambda s: s.set_mode("k"))),
               (1700, _change(lambda s: s.set_mode("auto"))),
               (1750, _change(lambda s: setattr(s, "switch_init", "k_reset"))),
               (1800, _change(lambda s: setattr(s, "ramp_s", 0.03))),
               (2000, _change(lambda s: s.set_detector("combined"), reset=True))]
    _run(design, lib, changes=changes)


def test_native_reset_matches(design, lib):
    py = GimcStepper(design, load_threshold())
    c = native.NativeStepper(py, lib)
    for k in range(300):
        py.step(5e-3 + 1e-4 * (k % 3))
        c.step(5e-3 + 1e-4 * (k % 3))
    py.reset()
    c.reset()
    a, b = py.step(5.01e-3), c.step(5.01e-3)
    assert (a.current_A, a.residual_f) == (b[0], b[1])
    c.close()


# ------------------------------------------------------------------ the plant's C command parser
def _joint_states():
    from sensor_msgs.msg import JointState

    def js(sec=0, frame="", name=(), pos=(), vel=(), eff=()):
        m = JointState(name=list(name), position=list(pos), velocity=list(vel), effort=list(eff))
        m.header.stamp.sec, m.header.frame_id = sec, frame
        return m
    return [js(3, eff=[0.75], name=["coil"]), js(9, "base", ["a", "coil2"], [1.0, 2.0], [], [3.0, 4.0]),
            js(1, "x" * 13, ["coil"], [], [0.5], [-1.25]), js(2, name=["coil"]), js(4, "abc", [], [], [], [2.5]),
            js(5, "", ["a", "bb", "ccc"], [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0])]


def test_plant_command_parser_matches_unpack_command():
    """plantio.c reads effort[0] of any JointState layout as cdr.unpack_command does (the fast
    60-byte path and the general parser), NaN with no effort, and never reads past a truncation."""
    from rclpy.serialization import serialize_message

    from gimc_ros.ros import cdr, plant_native

    lib = plant_native.load()
    msgs = [bytes(cdr.JointStatePacker("coil").pack(3, 4, 0.75))] + [serialize_message(m) for m in _joint_states()]
    for b in msgs:
        want = cdr.unpack_command(b)[2]
        got = lib.pio_effort0(b, len(b))
        assert got == want or (math.isnan(got) and math.isnan(want)), (b, got, want)
    long = serialize_message(_joint_states()[-1])
    for cut in range(12, len(long) - 1):  # every truncation: NaN or a value that is in the message
        v = lib.pio_effort0(long[:cut], cut)
        assert math.isnan(v) or v in (7.0,), (cut, v)


def test_the_op_queue_size_is_the_c_one_and_holds_a_whole_reference_schedule(design):
    """native.MAX_OPS is hotloop.c's; the group a new plant run's clock posts for a scenario's
    largest reference schedule (refused above MAX_REFERENCE_EVENTS on the native path) fits the
    queue beside a configuration sync and the holds of a whole replayed events history, and C's
    table takes the schedule."""
    import re

    from controller_side import Ops, controller_side

    from gimc_ros.ros.plant_clock import PlantClock
    from gimc_ros.ros.qos import EVENTS_QOS

    src = native.SOURCE.read_text()
    c = {k: int(v) for k, v in re.findall(r"#define (MAX_OPS|MAX_REFS) (\d+)", src)}
    assert c["MAX_OPS"] == native.MAX_OPS and native.MAX_REFERENCE_EVENTS <= c["MAX_REFS"]
    ops = Ops()
    side = controller_side([(0.001 * (i + 1), 0.0) for i in range(native.MAX_REFERENCE_EVENTS)], ops)
    side._on_plant_clock(type("M", (), {"data": PlantClock("realtime", 10**18, 5_000_000).encode()})())
    (group,) = ops.groups
    sync = native.config_ops(GimcStepper(design, load_threshold())) + [("switch_reset", 0, 0)]
    assert len(group) + len(sync) + EVENTS_QOS.depth <= native.MAX_OPS, (len(group), len(sync))
