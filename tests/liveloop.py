"""What the live-loop tests of the real processes share: the lockstep and real-time node
arguments, starting the pair, waiting for a condition, the ball levitated (asserted, or waited
for as the kill and stall tests' precondition), the plant's fault time, contacts and active
controllers seen by the probe, the nodes' diagnostics."""
from __future__ import annotations

import time

import numpy as np

X = 5e-3
#: lockstep runs as fast as the round trip: the plant also waits for the probe (a second gap
#: subscriber), so the probe is matched before sample 0 and sees the whole run
LOCKSTEP = ("-p", "timing:=lockstep", "-p", "true_state_every:=5", "-p", "wait_for_subscribers:=2")


def start_pair(nodes, plant_args=LOCKSTEP, ctl_args=(), executor="single"):
    nodes.start("plant", *plant_args, executor=executor)
    nodes.start("controller", *ctl_args, executor=executor)


def assert_levitated(probe, t_from=0.0, min_samples=100):
    g = probe.gaps(t_from)
    assert len(g) > min_samples, f"only {len(g)} true_state samples"
    dev = np.max(np.abs(g[:, 1] - X))
    assert dev < 0.5e-3, f"gap left 5 mm +- 0.5 mm: max deviation {dev * 1e3:.3f} mm"
    assert not probe.contacts(), f"contact events: {probe.contacts()}"
    return dev


def last_diag(probe, node, key=None, timeout=5.0, nodes=None):
    """``node``'s latest /diagnostics (stamp, values), waited for up to ``timeout`` s (with ``key``
    among its values); with ``nodes``, fails at once when a node process has exited."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with probe.lock:
            lst = list(probe.diag.get(node, []))
        if lst and (key is None or key in lst[-1][1]):
            return lst[-1]
        if nodes is not None:
            nodes.alive()
        time.sleep(0.05)
    raise AssertionError(f"no /diagnostics from {node} within {timeout} s (have {list(probe.diag)})")


def diags_since(probe, node, t_wall):
    """``node``'s /diagnostics values so far stamped at or after wall time ``t_wall``, oldest first."""
    with probe.lock:
        return [v for s, v in probe.diag.get(node, []) if s >= t_wall]


def fault_time(probe, name, timeout=20.0):
    """Simulation time at which the plant applied the change (its 'param' event). In lockstep
    the simulation runs faster than the wall clock, so this is later than the request by a
    load-dependent amount: everything after it is measured from this time."""
    end = time.monotonic() + timeout
    while True:
        with probe.lock:
            ev = [e for e in probe.events if e.get("kind") == "param" and e.get("name") == name]
        if ev:
            return ev[-1]["t_s"]
        assert time.monotonic() < end, f"no 'param' event for {name}: {probe.events}"
        time.sleep(0.02)


REALTIME = ("-p", "timing:=realtime", "-p", "true_state_every:=5")


def wait_for(pred, timeout, what, nodes=None):
    """``pred()``'s first true value within ``timeout`` s; with ``nodes``, also fails at once
    when one of the node processes has exited (its log in the message)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        if nodes is not None:
            nodes.alive()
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
