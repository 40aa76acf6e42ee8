"""The 1 kHz path's own endpoints: owned by one thread, never seen by the executor.

:class:`HotReader` is a subscription created below rclpy's Node API (``_rclpy.Subscription``),
so no executor takes from it: the thread that owns the hot path waits on it (a wait set of its
own; the wait releases the GIL) and takes serialised CDR (``raw``). :class:`HotWriter` publishes
serialised CDR from a preallocated buffer (pybind ``publish_raw`` takes a bytearray: no copy, no
type check). Types on the wire stay the standard ones: every ROS tool reads them.

Everything else of the node (parameters, services, timers, /diagnostics) is spun by an executor
in another thread that sleeps in its own wait almost all the time, so the hot path does not hand
the GIL to it per sample.
"""
from __future__ import annotations

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.type_support import check_is_valid_msg_type


class HotReader:
    """A raw subscription for one thread: ``wait_ns`` then ``take`` (None when empty)."""

    def __init__(self, node: Node, msg_type, topic: str, qos: QoSProfile):
        check_is_valid_msg_type(msg_type)  # imports the type support, as create_subscription does
        with node.handle:
            self._sub = _rclpy.Subscription(node.handle, msg_type, topic, qos.get_c_qos_profile())
        self._ws = _rclpy.WaitSet(1, 0, 0, 0, 0, 0, node.context.handle)
        self._type = msg_type
        self._take = self._sub.take_message
        self.topic_name = self._sub.get_topic_name()

    def wait_ns(self, timeout_ns: int) -> None:
        """Once per sample (or less): block up to ``timeout_ns`` for a message; GIL released. A
        timeout <= 0 polls (rcl would wait forever on a negative one)."""
        ws = self._ws
        ws.clear_entities()
        ws.add_subscription(self._sub)
        ws.wait(timeout_ns if timeout_ns > 0 else 0)

    def take(self):
        """Once per message: the serialised message (bytes), or None if there is none."""
        m = self._take(self._type, True)
        return None if m is None else m[0]

    @property
    def handle(self):
        """The pybind subscription (its ``pointer``: the rcl_subscription_t, for a native loop)."""
        return self._sub

    def get_publisher_count(self) -> int:
        return self._sub.get_publisher_count()

    def destroy(self) -> None:
        self._sub.destroy_when_not_in_use()
        self._ws.destroy_when_not_in_use()


class HotWriter:
    """A publisher of serialised CDR: ``publish(buf)`` with a bytes or bytearray buffer."""

    def __init__(self, node: Node, msg_type, topic: str, qos: QoSProfile):
        self.pub = node.create_publisher(msg_type, topic, qos)
        # rclpy's Publisher.publish accepts only ``bytes``; its pybind publisher takes any buffer
        self.publish = self.pub._Publisher__publisher.publish_raw

    def get_subscription_count(self) -> int:
        return self.pub.get_subscription_count()
