"""/diagnostics for both nodes, and the ring buffers their hot paths write statistics into.

The hot side writes :class:`Ring` with one list store per sample (no lock, no allocation); the
diagnostics timer (executor thread) copies it with one C-level ``list()`` call, which holds the
GIL for the copy, so the snapshot is consistent and the loop never waits on a lock.
"""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

LEVELS = {"OK": DiagnosticStatus.OK, "WARN": DiagnosticStatus.WARN, "ERROR": DiagnosticStatus.ERROR,
          "STALE": DiagnosticStatus.STALE}


class Ring:
    """The last ``size`` integer samples (ns)."""

    def __init__(self, size: int):
        self.size = size
        self._a = [0] * size
        self.n = 0  #: samples ever written
        self._seen = 0

    def put(self, value: int) -> None:
        """Hot side, once per sample: one list store."""
        self._a[self.n % self.size] = value
        self.n += 1

    def latest(self, count: int | None = None) -> list:
        """Executor side: a copy of the last ``count`` (default all kept) samples, newest last."""
        a, n = list(self._a), self.n  # one atomic copy
        m = min(n, self.size, self.size if count is None else count)
        i = n % self.size
        return [a[(i - m + j) % self.size] for j in range(m)]

    def since_last(self) -> list:
        """Executor side: the samples written since the previous call (at most ``size``)."""
        n = self.n
        new = min(n - self._seen, self.size)
        self._seen = n
        return self.latest(new) if new > 0 else []


def rate_hz(count: int, dt_ns: int) -> float:
    return count * 1e9 / dt_ns if dt_ns > 0 else 0.0


def _value(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def diagnostic_array(node, what: str, hardware_id: str, level: str, message: str, values: dict) -> DiagnosticArray:
    """One DiagnosticStatus named '<node's full name>: <what>' with ``values`` as key/values."""
    st = DiagnosticStatus()
    st.name = f"{node.get_fully_qualified_name()}: {what}"
    st.hardware_id = hardware_id
    st.level = LEVELS[level]
    st.message = message
    st.values = [KeyValue(key=k, value=_value(v)) for k, v in values.items()]
    arr = DiagnosticArray()
    arr.header.stamp = node.get_clock().now().to_msg()
    arr.status = [st]
    return arr
