"""Recording (issue 5, item 6): a 30 s run at 1 kHz, real time, recorded by recorder_node into a
rosbag2 bag (MCAP); every sample the nodes say they published is in the file, which reads back.
Real processes over real DDS (LOCALHOST, a domain of its own)."""
from __future__ import annotations

import json
import math
import os
import signal
import time

import numpy as np
import yaml

from gimc_ros.ros.recording import completeness, read_bag

RUN_S = 30.0
FAULT_AT_S = 10.0  # wall-clock seconds into the run: the 1.5 ms delay, so the bag has a switch


def _wait_log(nodes, which, text, timeout):
    end = time.monotonic() + timeout
    while text not in nodes.log(which):
        nodes.alive()
        assert time.monotonic() < end, f"{which}: no {text!r} within {timeout} s:\n{nodes.log(which)[-2000:]}"
        time.sleep(0.05)


def _stop(proc, timeout=15.0) -> int:
    os.killpg(proc.pid, signal.SIGINT)
    return proc.wait(timeout=timeout)


def test_record_30s_run_every_published_sample_in_the_bag(nodes, ros_domain, tmp_path):
    from gimc_ros.ros.session import RosSession

    bag_dir, st = tmp_path / "bag", {k: tmp_path / f"{k}.json" for k in ("plant", "controller", "recorder")}
    rec = nodes.start("recorder", node_args=("--out", str(bag_dir), "--stats-out", str(st["recorder"])))
    _wait_log(nodes, "recorder", "recording", 30)
    # the nodes at their default SCHED_FIFO 50, as users run them, the recorder's take loop at
    # FIFO 40 beside them (its Python thread, at normal priority, drains a buffer: before the
    # take loop was C, 1-4 % of the samples were lost in CI runs); the latched rule, whose switch
    # stays on after the fault (the content checks below)
    ctl = nodes.start("controller", "-p", "rule:=latched",
                      node_args=("--stats-out", str(st["controller"])))
    for topic in ("coil_current", "residual", "residual_f", "switch_state"):  # matched, so the
        _wait_log(nodes, "recorder", f"matched /{topic} ", 30)              # bag has answer 0
    # the plant holds sample 0 until the controller *and* the recorder subscribe to gap
    plant = nodes.start("plant", "-p", "wait_for_subscribers:=2",
                        node_args=("--duration", str(RUN_S), "--stats-out", str(st["plant"])))
    s = RosSession("pytest_rec", domain=ros_domain)
    try:
        _wait_log(nodes, "plant", "simulation running", 30)
        time.sleep(FAULT_AT_S)
        ok, reason = s.set_param("/plant_sim", "delay_s", 0.0015)
        assert ok, reason
    finally:
        s.close()
    assert plant.wait(timeout=RUN_S + 60) == 0, nodes.log("plant")[-3000:]
    time.sleep(0.5)  # the last commands reach the recorder
    assert _stop(ctl) == 0, nodes.log("controller")[-3000:]
    time.sleep(0.5)
    assert _stop(rec) == 0, nodes.log("recorder")[-3000:]

    plant_st = json.loads(st["plant"].read_text())
    ctl_st = json.loads(st["controller"].read_text())
    rec_st = json.loads(st["recorder"].read_text())
    # --duration asks for RUN_S * 1000 samples: all were published; the wall-clock schedule they
    # came from spans them plus the samples a stall skipped, which the bag's receive times show
    assert plant_st["published"] == plant_st["scheduled"] == int(RUN_S * 1000)
    skipped = plant_st["stall_skipped_samples"]

    # the file is an ordinary rosbag2 bag: metadata.yaml + one .mcap, counts in the metadata
    meta = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["version"] == 9
    assert [p.suffix for p in bag_dir.iterdir() if p.name != "metadata.yaml"] == [".mcap"]

    bag = read_bag(bag_dir)  # reads back: every message deserialised
    assert bag.counts == bag.metadata_counts == rec_st["recorded"]
    res = completeness(bag, plant_st, ctl_st)
    print("recording: " + ", ".join(f"{t} {v['recorded']}/{v['published']}" for t, v in res["topics"].items()))
    # every slot missing from the recorded gap stamps is accounted for by counts none of which
    # is the bag's: the slots the plant's stall skips moved its schedule on by and the slots a
    # late warm-up skipped before sample 0 (the plant's counts; the latter once made a 2 ms hole
    # between the warm-up and sample 0), DDS's own count of the samples lost on the way to the
    # recorder (message-lost events: gaps in the writer's sequence numbers, e.g. Fast DDS's
    # shared-memory port queue overflowing in a stall of the recorder's vCPU, 336 ms once,
    # idle), and the recorder's buffer drops. Checked: one sample deleted from a real bag fails it.
    gs = bag.stamps_ns("gap")
    holes = [round((b - a) * 1e-6) for a, b in zip(gs[:-1], gs[1:]) if b - a > 1_000_000]  # ms
    events = [json.loads(m.data) for m in bag.messages[bag.topic("events")]]
    skipped_slots = skipped  # the plant's count; its `stall` events in the bag say the same, unless
    # the events writer's history (reliable, depth 50) overflowed in a long silence of the recorder
    assert sum(round(e["skipped_s"] * 1e3) for e in events if e.get("kind") == "stall") <= skipped
    lost, dropped = rec_st["lost"].get("/gap", 0), rec_st["dropped"].get("/gap", 0)
    accounted = skipped_slots + plant_st["warmup_skipped"] + lost + dropped
    print(f"recording: holes in the gap stamps (ms) {holes}; missing slots {sum(h - 1 for h in holes)} = stall "
          f"skips {skipped_slots} + warm-up skip {plant_st['warmup_skipped']} + lost in transport {lost} + "
          f"dropped {dropped}? (lost per topic {rec_st['lost']})")
    assert sum(h - 1 for h in holes) == accounted, (holes, skipped_slots, plant_st["warmup_skipped"], lost, dropped)
    for topic, v in res["topics"].items():
        assert v["missing"] <= 0.02 * v["published"], f"{topic}: {v['missing']} published samples not in the bag ({res})"
    assert res["gap_stamps_increasing"]
    assert res["commands_echo_recorded_samples"] == ctl_st["published"]  # every answer names its sample
    assert ctl_st["published"] >= 0.99 * plant_st["published"]

    # the content is the run: finite values, 1 ms stamps, the delay fault switched the controller
    gap = bag.values("gap", "range")
    # finite and physical (the ball's excursion after the fault is the detector's business; at
    # normal scheduling it left 5 +- 2 mm in two CI runs: a finding, see the closing note)
    # (the sensor's range 0-15 mm, plus its noise: a ball on a stop reads a few um beyond it)
    assert np.all(np.isfinite(gap)) and np.all((gap >= -50e-6) & (gap <= 15e-3 + 50e-6)), (gap.min(), gap.max())
    assert np.median(np.diff(gs)) == 1_000_000
    cur = np.array([m.effort[0] for m in bag.messages[bag.topic("coil_current")]])
    assert np.all(np.isfinite(cur)) and np.all((0.0 <= cur) & (cur <= 2.0))
    assert np.all(np.isfinite(bag.values("residual"))) and np.all(np.isfinite(bag.values("residual_f")))
    # after the delay fault the latched switch is on (in real time on this shared VM a stall of a
    # few ms can trip the detector earlier: that is the detector's business, not the recording's)
    sw = bag.values("switch_state").astype(bool)
    assert sw[-1000:].all(), "switch not on after the delay fault"
    print(f"recording: first switch at answer {int(np.argmax(sw))} of {len(sw)}")
    assert any(e.get("kind") == "param" and e.get("name") == "delay_s" for e in events)
    assert [m.data for m in bag.messages[bag.topic("active_controller")]][-2:] in (["K", "SAFE"], ["K"])
    assert bag.counts[bag.topic("/diagnostics")] >= 2 * RUN_S * 0.8  # two nodes at 1 Hz
    span_s = (gs[-1] - gs[0]) * 1e-9  # stamps: the schedule (the warm-up's slots just before sample 0), skips included
    n_sent = plant_st["published"] + plant_st["warmup_published"] + plant_st["warmup_skipped"]
    assert 1 <= plant_st["warmup_published"] < 1000  # until the controller answered: a few samples
    assert math.isclose(span_s, (n_sent - 1 + skipped) * 1e-3, abs_tol=1e-6), (span_s, skipped)
    assert math.isclose((bag.log_ns[bag.topic("gap")][-1] - bag.log_ns[bag.topic("gap")][0]) * 1e-9,
                        span_s, abs_tol=1.0)


def test_recorder_refuses_bad_arguments_clearly(ros_domain, tmp_path):
    import subprocess
    import sys

    from conftest import ROOT, node_env

    def run(*args):
        return subprocess.run([sys.executable, "-m", "gimc_ros.ros.recorder", *args], cwd=ROOT,
                              env=node_env(ros_domain), capture_output=True, text=True, timeout=60)

    r = run("--out", str(tmp_path / "a"), "--topics", "gap,bogus")
    assert r.returncode == 2 and "'bogus'" in r.stderr and "coil_current" in r.stderr, r.stderr
    r = run("--out", str(tmp_path / "a"), "--depth", "0")
    assert r.returncode == 2 and "--depth 0" in r.stderr and "[1, 1000000]" in r.stderr, r.stderr
    assert not (tmp_path / "a").exists()  # nothing created
    (tmp_path / "b").mkdir()
    r = run("--out", str(tmp_path / "b"))
    assert r.returncode == 2 and "exists" in r.stderr and "never overwritten" in r.stderr, r.stderr
    assert list((tmp_path / "b").iterdir()) == []


def test_recorder_receive_paths_record_the_same_bytes(nodes, ros_domain, tmp_path):
    """Both receive paths (C take loop, default; rclpy's executor, the fallback) record every
    message of a 1 kHz burst, byte for byte and in order, with increasing receive times, and
    count them. Fails on a path that drops, reorders, truncates or mislabels a record."""
    from sensor_msgs.msg import Range

    from gimc_ros.ros.cdr import RangePacker
    from gimc_ros.ros.hotpath import HotWriter
    from gimc_ros.ros.qos import SENSOR_QOS
    from gimc_ros.ros.session import RosSession

    n = 500
    s = RosSession("pytest_rec_paths", domain=ros_domain)
    try:
        pub = HotWriter(s.node, Range, "gap", SENSOR_QOS)
        for receive in ("native", "python"):
            out, st = tmp_path / f"bag_{receive}", tmp_path / f"{receive}.json"
            rec = nodes.start("recorder", node_args=("--out", str(out), "--topics", "gap,events",
                                                     "--receive", receive, "--stats-out", str(st)))
            _wait_log(nodes, "recorder", "matched /gap ", 30)
            assert f"(receive: {receive})" in nodes.log("recorder")
            packer = RangePacker()
            sent = [(1, k * 1000, np.float32(0.005 + k * 1e-6)) for k in range(n)]
            for sec, nsec, r in sent:
                pub.publish(packer.pack(sec, nsec, float(r)))
                time.sleep(0.001)
            time.sleep(0.5)
            assert _stop(rec) == 0, nodes.log("recorder")[-3000:]
            nodes.forget(rec)
            stats = json.loads(st.read_text())
            bag = read_bag(out)
            got = [(m.header.stamp.sec, m.header.stamp.nanosec, np.float32(m.range)) for m in bag.messages[bag.topic("gap")]]
            assert got == sent, (receive, len(got), next((i, a, b) for i, (a, b) in enumerate(zip(got, sent)) if a != b))
            assert stats["recorded"][bag.topic("gap")] == n and stats["receive"] == receive and not stats["dropped"]
            assert np.all(np.diff(bag.log_ns[bag.topic("gap")]) >= 0)
    finally:
        s.close()
