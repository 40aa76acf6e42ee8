"""The service's topics: the one table (plain data, no ROS import).

The README's and docs' topic tables, ``gimc echo``, the recorder and the nodes' QoS choices all
come from :data:`TOPICS`; ``tests/test_layout.py`` checks the generated docs against it.

QoS kinds (profiles in :mod:`gimc_ros.ros.qos`):

* ``sensor`` -- the 1 kHz streams: best effort, keep last, depth 1, volatile. A late sample must
  never be retransmitted (it would arrive behind the next one and delay it). The two readers that
  close the loop keep 10 (``LOOP_READER_QOS``): a burst after a hiccup is taken in order.
* ``state`` -- a current state (``active_controller``, ``plant_clock``): reliable, transient
  local, depth 1, so a late subscriber gets the latest value only.
* ``events`` -- a history (``events``): reliable, transient local, depth 50. Nothing a late
  joiner needs lives only here: a busy plant's ``late_command`` announcements push the oldest
  out within a second (``plant_clock`` carries what the ``start`` event says).
* ``diag`` -- ``/diagnostics``: the ROS default (reliable, volatile, depth 10).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Topic:
    name: str  #: relative unless it starts with '/'
    msgtype: str  #: ROS 2 type, e.g. ``sensor_msgs/msg/Range``
    qos: str  #: one of ``sensor``, ``state``, ``events``, ``diag``
    publisher: str  #: node that publishes it
    rate: str  #: how often
    content: str  #: what it carries


TOPICS = {t.name: t for t in (
    Topic("gap", "sensor_msgs/msg/Range", "sensor", "plant_sim", "1 kHz",
          "measured gap `range` (m), `header.stamp` = the sample instant t_k"),
    Topic("coil_current", "sensor_msgs/msg/JointState", "sensor", "controller", "1 kHz",
          "`effort[0]` = coil current command (A), `name` ['coil'], stamp echoes the gap sample"),
    Topic("residual", "std_msgs/msg/Float64", "sensor", "controller", "1 kHz", "r = H f (m), (6)"),
    Topic("residual_f", "std_msgs/msg/Float64", "sensor", "controller", "1 kHz", "f = N~ u - M~ y (m), (4)"),
    Topic("switch_state", "std_msgs/msg/Bool", "sensor", "controller", "1 kHz", "switch on (q = Q f applied)"),
    Topic("true_state", "sensor_msgs/msg/JointState", "sensor", "plant_sim", "every `true_state_every`",
          "true gap `position[0]` (m), rate `velocity[0]` (m/s), applied current `effort[0]` (A)"),
    Topic("plant_clock", "std_msgs/msg/String", "state", "plant_sim", "at start and after each stall skip",
          "JSON: how the plant keeps time: `timing` (realtime, lockstep), `stamp0_ns` (sample 0's "
          "stamp), `skipped_ns` (stall skips so far: stamps run ahead of samples by this)"),
    Topic("events", "std_msgs/msg/String", "events", "plant_sim", "on event",
          "JSON: start, param, reset, stall, late_command, touch, drop, release"),
    Topic("active_controller", "std_msgs/msg/String", "state", "controller", "on change",
          "'K0', 'K', 'K0->K' / 'K->K0' while ramping, 'SAFE' (lost peer: coil off)"),
    Topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", "diag", "both", "1 Hz and on change",
          "rates, latencies, counts, stale / lost-peer state"),
)}


def lookup(topic: str) -> Topic:
    """The table's entry for ``topic`` ('gap', '/gap' or '/diagnostics'); KeyError names the known ones."""
    for key in (topic, topic.lstrip("/"), "/" + topic.lstrip("/")):
        if key in TOPICS:
            return TOPICS[key]
    raise KeyError(f"unknown topic {topic!r}; known: {', '.join(TOPICS)}")


def markdown_table() -> str:
    """The topic table as Markdown (docs/ros-interface.md is generated from it)."""
    rows = ["| topic | type | QoS | from | rate | content |", "|---|---|---|---|---|---|"]
    for t in TOPICS.values():
        rows.append(f"| `{t.name}` | `{t.msgtype}` | {t.qos} | {t.publisher} | {t.rate} | {t.content} |")
    return "\n".join(rows)
