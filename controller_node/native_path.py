"""``hot_path: native``: the measurement -> command loop in C (:class:`gimc_ros.ros.native.NativeLoop`)
on the node's own endpoints; this mixin is its Python side: the loop thread runs it without
the GIL, executor-side changes go to it as ops, its transitions come back as events (a thread
of their own: logged through the outbox, ``active_controller`` published), and its counters
are pulled into the node's fields for /diagnostics and ``--stats-out``."""
from __future__ import annotations

import threading

from gimc_ros.control.detector import CAUSES
from gimc_ros.control.plant import NOMINAL

NS = 1_000_000_000


class ControllerNativePath:
    """Mixed into :class:`controller_node.node.ControllerNode`."""

    native = None  #: the NativeLoop, when hot_path is native and it loaded

    def _init_native(self, probe_capacity: int) -> None:
        """At construction: the native loop, or a WARN and the Python loop (the reason logged)."""
        if self.v["hot_path"] != "native":
            return
        try:
            from gimc_ros.ros.native import NativeLoop, NativeRing

            loop = NativeLoop(self.context.handle, self.sub_gap.handle, self.pub_cmd.pub.handle, self.pub_r.pub.handle,
                              self.pub_f.pub.handle, self.pub_sw.pub.handle, self._cmd_buf, self._r_buf, self._sw_buf,
                              self.stale_ns, self.lost_timeout_ns, float(NOMINAL.current_min_A))
        except Exception as e:  # noqa: BLE001 - NativeUnavailable, or an rcl error: say why, run Python
            self.get_logger().warning(f"hot_path native unavailable, the Python loop runs instead: {e}")
            return
        if self.probe:
            loop.set_probes(self.probe, probe_capacity)
        if self.trace is not None:
            loop.set_trace(self.trace)
        self._lat, self._step, self._cb = (NativeRing(loop, i) for i in range(3))
        self.native = loop
        self.get_logger().info("hot path: native (C, without the GIL)")

    def _native_post(self, *ops) -> None:
        """Executor side: ops for the loop (applied together before its next sample)."""
        self.native.post(list(ops))

    def _run_native(self) -> None:
        """The loop thread (already tuned): the C loop until stop; its events in another thread."""
        t = threading.Thread(target=self._native_events, name="controller_events", daemon=True)
        t.start()
        rc = self.native.run()
        if rc != 0:
            self.get_logger().error(f"native loop ended with {rc}")
        t.join(timeout=2.0)

    def _native_events(self) -> None:
        """A thread of its own: the loop's transitions, as the Python loop posts them."""
        from gimc_ros.ros.native import ACTIVE

        nxt = self.native.next_event
        while not self._stop.is_set():
            ev = nxt(200)
            if ev is None:
                continue
            kind, code, stamp, d = ev
            if kind == "stale":
                self._post_stale(d[0] * 1e6)
            elif kind == "lost":
                self._post_lost(d[0] * 1e6)
            elif kind == "back":
                self._post_back(bool(code))
            elif kind == "reset":
                self._post_reset()
            elif kind == "reference":
                self.reference_m = d[0]
                self._post_reference(d[0], stamp)
            elif kind == "switch":
                self._switch_on = bool(code)
                self._post_switch(bool(code), d[0], CAUSES[int(d[5])], d[1], d[2], d[3], d[4])
            elif kind == "active":
                self._publish_active(ACTIVE[code])

    def _pull_native(self) -> None:
        """Executor side: the loop's counters into the node's and the stepper's fields."""
        s = self.native.stats()
        if not s:  # closed (shutting down): the last pull stands
            return
        for name in ("received", "missed", "out_of_order", "stale_events", "lost_events", "late_samples",
                     "own_stalls", "switches", "last_switch_stamp_ns"):
            setattr(self, name, int(s[name]))
        self.stale, self.lost, self._switch_on = bool(s["stale"]), bool(s["lost"]), bool(s["switch_on"])
        self._stamp_base = int(s["stamp_base"])
        st = self.stepper
        if st is not None:
            st.k, st.q_gain, st.energy, st.slow = int(s["k"]), s["q_gain"], s["energy"], s["slow"]
            st.result.energy = s["energy"]
            for name in ("bad_measurements", "saturated", "evidence_holds", "held_samples"):
                setattr(st, name, int(s[name]))
            sw = st.switch
            sw.last_cause, sw.last_abs_r, sw.last_energy, sw.last_t_s = (CAUSES[int(s["last_cause"])], s["last_abs_r"],
                                                                        s["last_energy"], s["last_t_s"])
        if self.probe:
            for p in self.probe.values():
                p.n = min(self.received, len(p.a))
        if self.trace is not None:
            self.trace.n = int(s["trace_rows"])

    def _native_schedule_ops(self) -> list:
        """Executor side, on a new plant run's clock: the ops that give the loop the reference
        schedule (C's ref_begin zeroes its stamp shift)."""
        return [("ref_begin", 0, 0)] + [("ref_add", v, s) for s, v in self._ref_stamps] + [("ref_end", 0, 0)]
