"""What the live-loop tests of the real processes share: waiting for a condition, the ball
levitated (the kill and stall tests' precondition), contacts and active controllers seen by the
probe, both nodes' diagnostics for a failure's message."""
from __future__ import annotations

import time

import numpy as np
from test_nodes_e2e import X

REALTIME = ("-p", "timing:=realtime", "-p", "true_state_every:=5")


def wait_for(pred, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.005)
    raise AssertionError(f"timed out after {timeout} s waiting for {what() if callable(what) else what}")


def wait_levitated(probe, nodes, window_s=0.5, timeout=20.0):
    """Precondition of the kill and stall tests: the loop runs normally, i.e. the last ``window_s`` of the
    ball's gap within 0.5 mm of X and no contact in it. Waited for, not asserted at a fixed time: a stall of this
    shared VM right after start can throw the ball off by ~0.5 mm (seen in CI), and what these
    tests measure starts only after the loop is running. Returns the simulation time of the check:
    a test's later contact assertions count from it (``contacts_since``), not from the start."""
    end = time.monotonic() + timeout
    while True:
        nodes.alive()
        t = probe.t_sim
        g = probe.gaps(t - window_s)
        recent = contacts_since(probe, t - window_s)  # a touch before the window
        # (a host stall right after the start, seen beside a CPU hog) does not make it wait forever
        if t > 0.5 + window_s and len(g) > 40 and np.max(np.abs(g[:, 1] - X)) < 0.5e-3 and not recent:
            return t
        assert time.monotonic() < end, f"ball not levitated for {window_s} s within {timeout} s"
        time.sleep(0.05)


def contacts_since(probe, t_s):
    """The plant's touch/drop events received at or after ``t_s`` on ``probe.t_sim``'s clock."""
    return [e for e in probe.contacts() if e["t_rx"] >= t_s]


def both_diags(probe) -> str:
    """The latest /diagnostics of both nodes, for a failure's message."""
    with probe.lock:
        return "; ".join(f"{n}: {v[-1][1]}" for n, v in probe.diag.items() if n in ("/plant_sim", "/controller") and v)


def active_names(probe):
    with probe.lock:
        return [n for _, n in probe.active]
