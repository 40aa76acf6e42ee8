"""Two hosts: plant and controller on two network namespaces joined by a veth pair.

The test makes its own hosts: namespaces ``gimcA<pid>`` / ``gimcB<pid>``, a veth pair between
them, addresses 198.18.77.1/30 and .2/30 (the benchmarking range, checked unused by any
interface of this machine first). The namespaces have no other interface and no route, so DDS
traffic can only cross the veth or stay on each namespace's own loopback. Discovery between
them: LOCALHOST range plus ROS_STATIC_PEERS = the other host. Cutting the link shows the
controller's lost-peer handling and the plant losing its commands.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import shm_port_report

ROOT = Path(__file__).resolve().parents[1]
NET = "198.18.77."


def _ip(*args, ns=None, check=True):
    cmd = (["ip", "netns", "exec", ns] if ns else []) + ["ip", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=10, check=check)


@pytest.fixture
def two_hosts():
    if shutil.which("ip") is None:
        pytest.skip("iproute2 'ip' not found: cannot make network namespaces")
    used = subprocess.run(["ip", "-4", "addr"], capture_output=True, text=True, timeout=10).stdout
    assert NET not in used, f"{NET}0/30 is in use on this machine; pick another test range"
    a, b = f"gimcA{os.getpid()}", f"gimcB{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", a], capture_output=True, text=True, timeout=10)
    if r.returncode != 0:
        pytest.skip(f"this machine forbids network namespaces: {r.stderr.strip()}")
    try:
        _ip("netns", "add", b)
        _ip("link", "add", "va", "type", "veth", "peer", "name", "vb", "netns", b, ns=a)
        _ip("addr", "add", NET + "1/30", "dev", "va", ns=a)
        _ip("addr", "add", NET + "2/30", "dev", "vb", ns=b)
        for ns, dev in ((a, "va"), (b, "vb")):
            _ip("link", "set", "lo", "up", ns=ns)
            _ip("link", "set", dev, "up", ns=ns)
        yield {"A": (a, NET + "1", NET + "2"), "B": (b, NET + "2", NET + "1")}
    finally:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "pids", ns], capture_output=True, timeout=10)
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True,
                                  timeout=10).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except ProcessLookupError:
                    pass
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


def _start(host, module, args, log, domain):
    ns, _, peer = host
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_STATIC_PEERS=peer,
               ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
    cmd = ["ip", "netns", "exec", ns, sys.executable, "-m", module, *args]
    return subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def _no_discovery(hosts, tmp_path, domain) -> str:
    """The message when the two never match: both logs, both hosts' links and the domain's
    shared-memory port files (once in ~60 full-suite runs the plant saw 0 gap subscribers for
    55 s; cause not established)."""
    logs = "\n".join(f"--- {n}.log:\n" + (tmp_path / f"{n}.log").read_text()[-1500:] for n in ("plant", "controller"))
    try:
        links = "\n".join(_ip("-br", "addr", ns=h[0], check=False).stdout for h in hosts.values())
    except subprocess.SubprocessError as e:  # never hide the failure behind its report
        links = repr(e)
    return f"no discovery across the veth link in 60 s (domain {domain})\n{logs}\n--- links:\n{links}" \
           f"--- shm ports: {shm_port_report(domain)}"


def test_loop_across_two_hosts_and_link_cut(two_hosts, tmp_path, ros_domain):
    ctl = _start(two_hosts["B"], "controller_node", ["--stats-out", str(tmp_path / "ctl.json")],
                 tmp_path / "controller.log", ros_domain)
    plant = _start(two_hosts["A"], "plant_sim_node",
                   ["--stats-out", str(tmp_path / "plant.json"), "--duration", "8"],
                   tmp_path / "plant.log", ros_domain)
    try:
        # wait for sample 0 (the plant holds it until the controller is matched across the link)
        end = time.monotonic() + 60
        while "sample 0" not in (tmp_path / "plant.log").read_text():
            assert plant.poll() is None, (tmp_path / "plant.log").read_text()
            assert time.monotonic() < end, _no_discovery(two_hosts, tmp_path, ros_domain)
            time.sleep(0.05)
        time.sleep(3.0)
        _ip("link", "set", "va", "down", ns=two_hosts["A"][0])  # cut the link
        t_cut, t_cut_wall_ns = time.monotonic(), time.time_ns()
        end = time.monotonic() + 10
        while "lost peer" not in (tmp_path / "controller.log").read_text():
            assert time.monotonic() < end, (tmp_path / "controller.log").read_text()[-2000:]
            time.sleep(0.01)
        detect_s = time.monotonic() - t_cut
        plant.wait(30)
    finally:
        for p in (plant, ctl):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        ctl.wait(15)
    p = json.loads((tmp_path / "plant.json").read_text())
    lat = np.array(p["latency_ns"], dtype=float)
    # the cut's sample from the plant's own schedule (its wall-clock slots, stall skips included),
    # not from the 3 s slept: in one full-suite run the cut fell before sample 2500, inside the
    # fixed window this test once used
    k_cut = int(np.searchsorted(p["slot"], (t_cut_wall_ns - p["stamp0_ns"]) // p["period_ns"]))
    before, after = lat[500:k_cut - 300], lat[k_cut + 300:]
    assert len(before) >= 1000 and len(after) >= 1000, (k_cut, len(lat))
    assert np.mean(np.isfinite(before)) > 0.99, f"answered {np.mean(np.isfinite(before)):.3f} before the cut"
    assert np.nanpercentile(before, 50) < 1.5e6  # commands come back across the link within the sample
    assert np.mean(np.isfinite(after)) < 0.01  # after the cut: nothing answers
    assert p["contact"] in ("touch", "drop")  # without commands the ball leaves X
    assert detect_s < 2.0
    print(f"across the veth: latency p50 {np.nanpercentile(before, 50) / 1e3:.0f} us; "
          f"lost peer logged {detect_s * 1e3:.0f} ms after the cut (log polling included)")
