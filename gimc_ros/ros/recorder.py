"""recorder_node: every message of the service's topics into a rosbag2 bag (MCAP, version 9).

For pip installs, where ``ros2 bag record`` is not available; the bag it writes is an ordinary
rosbag2 bag (``metadata.yaml`` + ``.mcap``) that ``ros2 bag info`` and ``ros2 bag play`` read.
Topics and types: :data:`gimc_ros.ros.topics.TOPICS` (relative names, so a namespace
remap records that rig). Messages are taken serialised and written with their receive time;
nothing is deserialised. The takes run in C (``recio.c``, thread ``recorder_take``, at
``--rt-priority``) into a buffer the executor drains into the bag every 50 ms; if the C side
cannot be built, rclpy's raw subscriptions take them in the executor (a WARN says so).

QoS: the 1 kHz streams are published best effort (a retransmission would come too late for the
loop), so the recorder reads them best effort too -- a reliable reader would not match -- but
keeps up to ``--depth`` messages per topic (default 2000, 2 s at 1 kHz): a sample is lost only
if this process falls that far behind. Latched topics (events, active_controller) are read
reliable + transient local, /diagnostics reliable. The test ``tests/test_recording.py``
records a 30 s run at 1 kHz and checks every published sample against the bag.

``--stats-out PATH`` writes the per-topic counts at exit; the same counts are logged.
"""
from __future__ import annotations

import argparse
import copy
import os
import sys
import time

import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import QoSProfile

from .process import EXECUTORS, init_rclpy, make_executor, node_log, raise_dds_threads, spin_until_shutdown, write_stats
from .qos import msg_class, qos_for
from .recording import BagWriter
from .topics import TOPICS

RT_PRIORITY = 40  #: the receive threads' SCHED_FIFO priority, below the nodes' loops (50)


def _qos(kind: str, depth: int) -> QoSProfile:
    """The nodes' own profile for the topic (so they match), with a deeper history."""
    q = copy.copy(qos_for(kind))
    q.depth = depth if kind == "sensor" else 100
    return q


class RecorderNode(Node):
    def __init__(self, out: str, topics: list[str], depth: int = 2000, rt_priority: int = 0, native: bool = True, **kw):
        super().__init__("recorder", **kw)
        self.writer = BagWriter(out)
        self.counts: dict[str, int] = {}
        self._subs, self._conns = {}, []
        specs = []
        for name in topics:
            msgtype, kind = TOPICS[name].msgtype, TOPICS[name].qos
            full = self.resolve_topic_name(name)  # namespace and remaps applied
            self._conns.append((self.writer.add(full, msgtype), full))
            self.counts[full] = 0
            specs.append((name, full, msg_class(msgtype), _qos(kind, depth)))
        self.io = self._native_io(specs, rt_priority) if native else None
        if self.io is None:
            for i, (name, full, cls, qos) in enumerate(specs):
                self._subs[full] = self.create_subscription(cls, name, self._make_cb(i), qos, raw=True)
        else:
            self.create_timer(0.05, self._drain)
        self.lost = self._count_lost({full for name, full, _, _ in specs if TOPICS[name].qos == "sensor"})
        self.receive = "native" if self.io is not None else "python"
        self.get_logger().info(f"recording {', '.join(self.counts)} to {out} (receive: {self.receive})")
        # log each topic once its first publisher is matched (endpoint matching, not the graph):
        # start the nodes whose sample 0 must be in the bag after that
        self._unmatched = set(self._subs)
        self._match_timer = self.create_timer(0.05, self._check_matched)

    def _native_io(self, specs, rt_priority: int):
        """The C take loop over HotReaders (outside the executor), or None and a WARN why not."""
        from .hotpath import HotReader

        readers = []
        try:
            from .recorder_native import RecIO

            readers = [HotReader(self, cls, name, qos) for name, _, cls, qos in specs]
            io = RecIO(self.context.handle, readers, rt_priority, node_log(self))
        except Exception as e:  # noqa: BLE001 - NativeUnavailable or an rcl error: say why, take in Python
            for r in readers:
                r.destroy()
            self.get_logger().warning(f"native receive unavailable, rclpy's subscriptions take instead: {e}")
            return None
        self._subs = {full: r for (_, full, _, _), r in zip(specs, readers)}
        return io

    def _count_lost(self, fulls: set[str]) -> dict[str, int]:
        """DDS's own count of the best-effort samples lost on their way to each reader (the
        message-lost event: a gap in the writer's sequence numbers, e.g. a shared-memory port queue
        that overflowed while this process did not run). Executor side; per topic, 0 until one."""
        lost = dict.fromkeys(sorted(fulls), 0)
        for full in lost:
            def on_lost(info, full=full):
                lost[full] = int(info.total_count)
            cbs = SubscriptionEventCallbacks(message_lost=on_lost, use_default_callbacks=False)
            for h in cbs.create_event_handlers(self.default_callback_group, self._subs[full].handle, full):
                self.add_waitable(h)
        return lost

    def _write(self, i: int, t_ns: int, data: bytes) -> None:
        conn, full = self._conns[i]
        self.writer.write(conn, t_ns, data)
        self.counts[full] += 1

    def _drain(self) -> None:
        self.io.drain(self._write)

    def _check_matched(self) -> None:
        for t in sorted(self._unmatched):
            n = self._subs[t].get_publisher_count()
            if n:
                self._unmatched.discard(t)
                self.get_logger().info(f"matched {t} ({n} publisher{'s' if n > 1 else ''})")
        if not self._unmatched:
            self._match_timer.cancel()

    def _make_cb(self, i: int):
        """The Python receive's callback of topic ``i``: written with the time it is taken."""
        write, now = self._write, time.time_ns
        return lambda data: write(i, now(), data)

    def close(self) -> dict:
        """Stop taking, write what was taken, close the bag; the per-topic counts (and, with the
        native receive, the messages its full buffer dropped)."""
        dropped = {}
        if self.io is not None:
            self.io.stop(self._write)
            dropped = {full: d for (_, full), d in zip(self._conns, self.io.counts()[1]) if d}
            self.io.close()
            for r in self._subs.values():
                r.destroy()
        self.writer.close()
        self.get_logger().info("bag closed: " + ", ".join(f"{t} {n}" for t, n in self.counts.items()))
        if dropped:
            self.get_logger().warning(f"receive buffer full, messages dropped: {dropped}")
        lost = {t: n for t, n in self.lost.items() if n}
        if lost:
            self.get_logger().warning(f"samples lost in transport (DDS message-lost events): {lost}")
        return {"recorded": dict(self.counts), "dropped": dropped, "lost": dict(self.lost), "receive": self.receive}


def main(argv=None) -> int:
    from rclpy.utilities import remove_ros_args

    argv = list(sys.argv if argv is None else argv)
    ap = argparse.ArgumentParser(prog="recorder_node", description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="bag directory to create (must not exist)")
    ap.add_argument("--topics", default=",".join(TOPICS),
                    help=f"comma-separated topics (default: all of {', '.join(TOPICS)})")
    ap.add_argument("--depth", type=int, default=2000, help="history kept per 1 kHz topic (default 2000)")
    ap.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    ap.add_argument("--executor", choices=EXECUTORS, default=os.environ.get("GIMC_EXECUTOR", "events"))
    ap.add_argument("--receive", choices=("native", "python"), default="native",
                    help="take the messages in C (default; python if it cannot be built) or in rclpy's executor")
    ap.add_argument("--stats-out", default=None, metavar="PATH", help="per-topic counts as JSON at exit")
    ap.add_argument("--rt-priority", type=int, default=RT_PRIORITY,
                    help=f"SCHED_FIFO priority of the receive threads (default {RT_PRIORITY}, below the nodes' 50; "
                         "0: normal scheduling)")
    ours = ap.parse_args(remove_ros_args(argv)[1:])
    topics = list(dict.fromkeys(t.strip() for t in ours.topics.split(",") if t.strip()))  # no repeats
    bad = [t for t in topics if t not in TOPICS]
    if bad or not topics:
        print(f"recorder_node: unknown topic(s) {bad or topics!r}; allowed: {', '.join(TOPICS)}",
              file=sys.stderr)
        return 2
    if not (1 <= ours.depth <= 1_000_000):
        print(f"recorder_node: --depth {ours.depth} must be in [1, 1000000]", file=sys.stderr)
        return 2
    if ours.duration is not None and not (0 < ours.duration <= 86400):
        print(f"recorder_node: --duration {ours.duration} must be in (0, 86400] s", file=sys.stderr)
        return 2
    stop = init_rclpy(argv)
    try:
        node = RecorderNode(ours.out, topics, ours.depth, ours.rt_priority, ours.receive == "native")
    except Exception as e:  # noqa: BLE001 - an existing --out, an unwritable path, rosbags' WriterError
        print(f"recorder_node: {e}", file=sys.stderr)
        rclpy.shutdown()
        return 2
    # the nodes' loops run at SCHED_FIFO: at normal priority this process's receive threads could
    # wait long enough for DDS to drop best-effort samples (measured: 178 of 30000 in one CI run)
    raise_dds_threads(ours.rt_priority, node_log(node))
    if ours.duration is not None:
        node.create_timer(ours.duration, stop.set)
    result = {}
    spin_until_shutdown(node, make_executor(ours.executor), stop,
                        on_stop=lambda: result.update(node.close()))
    if ours.stats_out:
        write_stats(ours.stats_out, {**result, "bag": ours.out})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
