"""Messages from the hot path to the executor thread: logs and events, never per sample.

The hot side only appends to a deque (atomic, never blocks, no I/O); a timer of the node drains
it, logs the lines and publishes the events. Used for rare transitions (a switch, a stale gap, a
parameter applied at a sample boundary, a contact event), so the 1 kHz path logs nothing.
"""
from __future__ import annotations

import collections


class Outbox:
    def __init__(self, maxlen: int = 1000):
        self._q = collections.deque(maxlen=maxlen)

    def post(self, level: str, text: str | None = None, event: dict | None = None) -> None:
        """Hot side: queue a log line (``level`` 'info'/'warning'/'error') and/or an event."""
        self._q.append((level, text, event))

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


def _log(logger, level: str, text: str) -> None:
    # one call site per severity: rclpy refuses a call site whose severity changes between calls
    if level == "error":
        logger.error(text)
    elif level == "warning":
        logger.warning(text)
    else:
        logger.info(text)
