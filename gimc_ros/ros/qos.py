"""QoS profiles of the service (one per kind of :data:`gimc_ros.ros.topics.TOPICS`) and typed lookup."""
from __future__ import annotations

import importlib

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .topics import lookup

SENSOR_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                        depth=1, durability=DurabilityPolicy.VOLATILE)
#: the two readers that close the loop (controller's ``gap``, plant's ``coil_current``): best
#: effort like the writers, but a burst after a hiccup of the reading process is taken in order
#: instead of overwritten (measured: depth 1 lost 0.3-3 % of the samples on a loaded machine).
LOOP_READER_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                             depth=10, durability=DurabilityPolicy.VOLATILE)
STATE_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                       depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
EVENTS_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                        depth=50, durability=DurabilityPolicy.TRANSIENT_LOCAL)
DIAG_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=10)

PROFILES = {"sensor": SENSOR_QOS, "state": STATE_QOS, "events": EVENTS_QOS, "diag": DIAG_QOS}


def qos_for(kind: str) -> QoSProfile:
    """The profile of a QoS kind of the topic table."""
    return PROFILES[kind]


def msg_class(msgtype: str):
    """'sensor_msgs/msg/Range' -> the rclpy message class."""
    pkg, sub, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{sub}"), name)


def topic_type(topic: str):
    """(table key, message class, QoS kind) of one of the service's topics."""
    t = lookup(topic)
    return t.name, msg_class(t.msgtype), t.qos
