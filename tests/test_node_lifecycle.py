"""The nodes' life as the ROS tools see it, on real processes: `gimc up` stops both nodes on
SIGTERM whenever it comes; the controller's lifecycle through the standard lifecycle services."""
from __future__ import annotations

import os
import time

import pytest


@pytest.mark.parametrize("after_s", [0.5, 3.0])
def test_cli_up_stops_both_nodes_on_sigterm(ros_domain, after_s):
    """``timeout``/``kill`` of ``gimc up`` stops its nodes, as Ctrl-C does (they run in their own
    process groups, so nothing else would: before the fix a killed ``up`` left both nodes running),
    and cleanly (exit 0) also while they are still starting: a signal during a node's start-up
    used to exit 2 (rclpy shut down under its constructor), seen in a CI run on a loaded machine."""
    import re
    import signal
    import subprocess
    import sys

    from conftest import node_env

    up = subprocess.Popen([sys.executable, "-m", "gimc_ros.cli", "up", "--domain", str(ros_domain)],
                          env=node_env(ros_domain), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          start_new_session=True)
    pids = []
    try:
        line = up.stdout.readline()
        pids = [int(x) for x in re.findall(r"pid (\d+)", line)]
        assert len(pids) == 2, line
        time.sleep(after_s)
        assert all(_alive(p) for p in pids), "a node ended by itself"
        up.send_signal(signal.SIGTERM)
        assert up.wait(30) == 0, up.stdout.read()
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in pids), f"nodes {pids} still running after gimc up got SIGTERM"
    finally:
        for pid in [up.pid] * (up.poll() is None) + [p for p in pids if _alive(p)]:
            os.killpg(pid, signal.SIGKILL)


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("hot_path", ["native", "python"])
def test_controller_lifecycle_through_the_standard_services(nodes, probe, hot_path):
    """autostart:=false: unconfigured and silent; configure -> inactive (still silent: the plant waits
    in its warm-up, sample 0 not yet taken); activate
    -> commands flow and the plant's ball is held; deactivate -> a coil-off command, 'SAFE', no
    more commands after it; a transition that is not allowed from a state is refused. Both hot
    paths: in C the loop posts its own coil-off; in Python the executor publishes it once the loop
    thread's sample in flight has sent its command (else a ~0.5 A command could follow the coil-off
    and the plant would hold it)."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    def state():
        return probe.s.call(GetState, "/controller/get_state", GetState.Request(), 20).current_state.label

    def change(tid):
        return probe.s.call(ChangeState, "/controller/change_state",
                            ChangeState.Request(transition=Transition(id=tid)), 20).success

    cmds = []
    probe.s.subscribe("coil_current", lambda m: cmds.append((time.monotonic(), m.effort[0])))
    nodes.start("controller", "-p", "autostart:=false", "-p", f"hot_path:={hot_path}")
    nodes.start("plant", "-p", "timing:=realtime", "-p", "true_state_every:=5")
    assert state() == "unconfigured"
    assert not change(Transition.TRANSITION_ACTIVATE)  # not from unconfigured
    assert change(Transition.TRANSITION_CONFIGURE) and state() == "inactive"
    time.sleep(1.5)  # an inactive controller answers nothing: the plant stays in its warm-up
    assert not cmds, f"{len(cmds)} commands while not active"
    assert not probe.t_sim > 0.0, f"the plant ran to t = {probe.t_sim} s without an answering controller"
    assert change(Transition.TRANSITION_ACTIVATE) and state() == "active"
    probe.wait_sim(0.5, timeout=60, procs=nodes)  # now sample 0 and on
    assert probe.s.wait_for(lambda: len(cmds) > 500, 20.0), f"only {len(cmds)} commands when active"
    n_active = len(cmds)
    assert change(Transition.TRANSITION_DEACTIVATE) and state() == "inactive"
    # told by order, not by the time of reception (the probe can lag the nodes beside a CPU hog):
    # the coil-off command, and nothing but coil-off after it (the levitating loop's are ~0.5 A)
    def tail_now():
        return [c for _, c in cmds[n_active - 5:]]

    assert probe.s.wait_for(lambda: 0.0 in tail_now(), 10.0), f"no coil-off command at deactivate: {tail_now()[-5:]}"
    time.sleep(0.5)  # for any command that would follow it
    tail = tail_now()
    off = tail.index(0.0)
    assert set(tail[off:]) == {0.0}, f"commands after the coil-off: {tail[off:off + 10]}"
    assert probe.s.wait_for(lambda: probe.active and probe.active[-1][1] == "SAFE", 10.0), probe.active
    assert change(Transition.TRANSITION_CLEANUP) and state() == "unconfigured"
    nodes.alive()
