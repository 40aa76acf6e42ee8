"""Messages from the hot path to the executor thread: logs and events, never per sample.

The hot side only appends to a deque (atomic, never blocks, no I/O) and triggers a guard condition
(:meth:`Outbox.attach_to`); the executor wakes on it, drains the deque, logs the lines and publishes
the events. Nothing polls: between transitions the executor sleeps and the hot path has the GIL.
Used for rare transitions (a switch, a stale gap, a parameter applied at a sample boundary, a
contact event), so the 1 kHz path logs nothing.
"""
from __future__ import annotations

import collections


class Outbox:
    def __init__(self, maxlen: int = 1000):
        self._q = collections.deque(maxlen=maxlen)
        self._wake = _nothing

    def post(self, level: str, text: str | None = None, event: dict | None = None) -> None:
        """Hot side (rare transitions only): queue a log line (``level`` 'info'/'warning'/'error')
        and/or an event, and wake the executor."""
        self._q.append((level, text, event))
        self._wake()

    def attach_to(self, node, handler, poll_s: float | None = None) -> None:
        """Executor side, once: drain into ``node``'s logger and ``handler(event)`` whenever a
        post wakes ``node``'s executor (a guard condition of ``node``), or every ``poll_s`` for
        an executor without guard conditions (:func:`gimc_ros.ros.process.has_guard_conditions`)."""
        logger = node.get_logger()
        drain = lambda: self.drain(logger, handler)  # noqa: E731
        if poll_s:
            node.create_timer(poll_s, drain)
        else:
            self._wake = node.create_guard_condition(drain).trigger  # thread-safe, never blocks

    def drain(self, logger, publish_event=None) -> int:
        """Executor side: log and publish everything queued; returns how many were handled."""
        n = 0
        q = self._q
        while q:
            level, text, event = q.popleft()
            if text:
                _log(logger, level, text)
            if event is not None and publish_event is not None:
                publish_event(event)
            n += 1
        return n


def _nothing() -> None:
    pass


def _log(logger, level: str, text: str) -> None:
    # one call site per severity: rclpy refuses a call site whose severity changes between calls
    if level == "error":
        logger.error(text)
    elif level == "warning":
        logger.warning(text)
    else:
        logger.info(text)
