"""rosbag2 recording of the service's topics, and its read-back check (no ROS import).

The recorder node (:mod:`gimc_ros.ros.recorder`, ``recorder_node``, ``gimc record``) takes every message of
the nodes' own topics as serialised CDR (in C, ``recio.c``: nothing is deserialised on the way)
and writes it, stamped with its receive time, to a rosbag2 bag (version 9, MCAP storage, with
``metadata.yaml``) through the ``rosbags`` package. ``ros2 bag info`` / ``ros2 bag play`` read
it; so does :func:`read_bag` here.

What the bag holds per sample k (all from the nodes' topics, nothing recomputed):

=================  ===========================  ===================================================
topic              type                         per sample
=================  ===========================  ===================================================
``gap``            sensor_msgs/msg/Range        measured gap (m), ``header.stamp`` = t_k
``coil_current``   sensor_msgs/msg/JointState   command (A) in ``effort[0]``, stamp echoes t_k
``residual``       std_msgs/msg/Float64         r = H f (m)
``residual_f``     std_msgs/msg/Float64         f (m)
``switch_state``   std_msgs/msg/Bool            switch on (q applied)
``true_state``     sensor_msgs/msg/JointState   true gap, velocity, applied current, stamp t_k
=================  ===========================  ===================================================

plus ``plant_clock``, ``events``, ``active_controller`` and ``/diagnostics`` (on change / 1 Hz). The controller
publishes coil_current, residual, residual_f and switch_state together for each measurement,
in that order, so the n-th residual belongs to the n-th answered measurement; the stamps of
``coil_current`` say which sample that was.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


class BagWriter:
    """A rosbag2 (v9, MCAP) writer for serialised messages. ``add(topic, msgtype)`` returns a
    connection; ``write(conn, t_ns, data)`` appends one message (about 3.4 us each, measured)."""

    def __init__(self, path: Path):
        from rosbags.rosbag2 import StoragePlugin, Writer

        path = Path(path)
        if path.exists():
            raise FileExistsError(f"{path} exists: a bag is never overwritten, choose a new --out")
        self._ts = typestore()
        self._w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._w.open()
        self.path = path

    def add(self, topic: str, msgtype: str):
        return self._w.add_connection(topic, msgtype, typestore=self._ts)

    def write(self, conn, t_ns: int, data) -> None:
        self._w.write(conn, t_ns, data)

    def close(self) -> None:
        self._w.close()


@dataclass
class Bag:
    """A bag read back: per topic, the receive times (ns) and the deserialised messages."""

    path: Path
    counts: dict = field(default_factory=dict)  #: topic -> messages
    metadata_counts: dict = field(default_factory=dict)  #: topic -> count in metadata.yaml
    types: dict = field(default_factory=dict)  #: topic -> message type
    log_ns: dict = field(default_factory=dict)  #: topic -> np.ndarray of receive times
    messages: dict = field(default_factory=dict)  #: topic -> list of messages

    def topic(self, name: str) -> str:
        """The bag's full topic name for a relative one (``gap`` -> ``/gap`` or ``/rig2/gap``)."""
        if name in self.counts:
            return name
        hits = [t for t in self.counts if t.rsplit("/", 1)[-1] == name.lstrip("/")]
        if len(hits) != 1:
            raise KeyError(f"topic {name!r}: {'not in' if not hits else 'ambiguous in'} {sorted(self.counts)}")
        return hits[0]

    def stamps_ns(self, name: str) -> np.ndarray:
        return np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                         for m in self.messages[self.topic(name)]], dtype=np.int64)

    def values(self, name: str, attr: str = "data") -> np.ndarray:
        return np.array([getattr(m, attr) for m in self.messages[self.topic(name)]], dtype=float)


def read_bag(path: Path) -> Bag:
    """Read every message of a rosbag2 bag (any storage rosbags reads) and deserialise it."""
    from rosbags.rosbag2 import Reader

    ts = typestore()
    bag = Bag(Path(path))
    with Reader(path) as r:
        for c in r.connections:
            bag.types[c.topic] = c.msgtype
            bag.metadata_counts[c.topic] = bag.metadata_counts.get(c.topic, 0) + c.msgcount
            bag.counts.setdefault(c.topic, 0)
            bag.messages.setdefault(c.topic, [])
        log = {t: [] for t in bag.types}
        for c, t_ns, raw in r.messages():
            bag.messages[c.topic].append(ts.deserialize_cdr(raw, c.msgtype))
            log[c.topic].append(t_ns)
            bag.counts[c.topic] += 1
    bag.log_ns = {t: np.array(v, dtype=np.int64) for t, v in log.items()}
    return bag


def completeness(bag: Bag, plant: dict, controller: dict) -> dict:
    """Compare a bag with what the nodes say they published (their ``--stats-out`` counts).

    ``plant['published']`` gap samples (+ ``warmup_published``, the real-time warm-up's before
    sample 0); ``controller['published']`` answered measurements
    (coil_current + residual + residual_f + switch_state each), ``controller['safe_commands']``
    extra coil_current messages of the lost-peer watchdog. Returns per topic published /
    recorded / missing, and the stamp checks: recorded gap stamps distinct and increasing, and
    every recorded command's stamp one of the recorded measurements'."""
    n_gap = int(plant["published"]) + int(plant.get("warmup_published", 0))
    n_ans = int(controller["published"])
    expect = {"gap": n_gap, "coil_current": n_ans + int(controller.get("safe_commands", 0)),
              "residual": n_ans, "residual_f": n_ans, "switch_state": n_ans}
    if "published_true_state" in plant:
        expect["true_state"] = int(plant["published_true_state"])
    out = {"topics": {}}
    for name, n in expect.items():
        try:
            got = bag.counts[bag.topic(name)]
        except KeyError:  # not recorded at all
            got = 0
        out["topics"][name] = {"published": n, "recorded": got, "missing": n - got}
    have = {t.rsplit("/", 1)[-1] for t in bag.counts}
    gs = bag.stamps_ns("gap") if "gap" in have else np.zeros(0, dtype=np.int64)
    cs = bag.stamps_ns("coil_current") if "coil_current" in have else np.zeros(0, dtype=np.int64)
    out["gap_stamps_increasing"] = bool(len(gs) < 2 or np.all(np.diff(gs) > 0))
    out["commands_echo_recorded_samples"] = int(np.isin(cs, gs).sum())
    out["commands"] = int(len(cs))
    out["complete"] = all(v["missing"] == 0 for v in out["topics"].values())
    return out
