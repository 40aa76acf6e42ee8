"""The controller's /diagnostics and ``--stats-out`` probes (executor side: snapshots only)."""
from __future__ import annotations

import time

from gimc_ros.ros.diagnostics import diagnostic_array, rate_hz
from gimc_ros.sim.realtime import percentiles_us


class ControllerStatus:
    """Mixed into :class:`controller_node.node.ControllerNode`."""

    def stats(self) -> dict:
        """Snapshot for /diagnostics (executor thread; copies, never blocks the loop)."""
        if self.native is not None:
            self._pull_native()
        now, n = time.monotonic_ns(), self.received
        t_prev, n_prev = self._last_diag
        self._last_diag = (now, n)
        lat = percentiles_us(self._lat.since_last())
        stp = percentiles_us(self._step.since_last())
        cb = percentiles_us(self._cb.since_last())
        st = self.stepper
        if st is None:
            return {"rate_hz": 0.0, "received": n, "published": n, "lifecycle": "unconfigured",
                    "active_controller": self._active}
        return {
            "lifecycle": "active" if self._commanding else "inactive",
            "rate_hz": rate_hz(n - n_prev, now - t_prev), "received": n, "published": n,
            "missed_samples": self.missed, "out_of_order": self.out_of_order,
            "bad_measurements": st.bad_measurements, "saturated": st.saturated,
            "latency_p50_us": lat["p50"], "latency_p99_us": lat["p99"], "latency_max_us": lat["max"],
            "step_p50_us": stp["p50"], "step_p99_us": stp["p99"], "step_max_us": stp["max"],
            "to_publish_p50_us": cb["p50"], "to_publish_p99_us": cb["p99"],
            "switch_on": self._switch_on, "switches": self.switches,
            "last_switch_stamp_ns": self.last_switch_stamp_ns, "q_gain": st.q_gain,
            "active_controller": self._active, "mode": st.mode, "rule": st.switch.rule,
            "threshold": st.threshold, "reference_m": self.reference_m,
            "detector": st.detector, "energy": st.result.energy, "energy_threshold": st.energy_threshold,
            "evidence_holds": st.evidence_holds, "late_samples": self.late_samples, "own_stalls": self.own_stalls,
            "held_samples": st.held_samples,
            "plant_timing": {None: "unknown", True: "lockstep", False: "realtime"}[self.plant_lockstep],
            "last_cause": st.last_cause,
            "stale": self.stale, "stale_events": self.stale_events,
            "lost_peer": self.lost, "lost_peer_events": self.lost_events,
            "hot_path": "native" if self.native is not None else "python",
        }

    def probes(self) -> dict:
        """The whole run's probes, for ``--stats-out`` (gimc bench)."""
        if self.native is not None:
            self._pull_native()
        out = {"answered": self.received, "missed_samples": self.missed, "published": self.received,
               "safe_commands": self.lost_events, "bad_measurements": self.stepper.bad_measurements if self.stepper else 0,
               "stamp_base_ns": self._stamp_base}
        for name, key in (("stamp", "stamp_rel_ns"), ("rx", "rx_latency_ns"), ("unpack", "unpack_ns"), ("step", "step_ns"),
                          ("pub", "command_publish_ns"), ("mon", "monitor_publish_ns")):
            out[key] = self.probe[name].tolist() if name in self.probe else []
        return out

    def _publish_diagnostics(self, event: bool = False) -> None:
        """The periodic status; ``event``: an extra one at a transition (stale, back, lost,
        switch), which leaves the bad-measurement WARN to the next periodic status."""
        d = self.stats()
        if self.stepper is None or not self._commanding:
            self.pub_diag.publish(diagnostic_array(self, "control loop", "gimc_ros/controller", "WARN",
                                                   "not active (lifecycle): not commanding", d))
            return
        if self.lost:
            level, msg = "ERROR", "lost peer: no measurements, coil off (safe state)"
        elif self.stale:
            level, msg = "ERROR", (f"measurements stale: none for > {self.stale_ns * 1e-6:.0f} ms, coil off at "
                                   f"{self.lost_timeout_ns * 1e-6:.0f} ms")
        elif d["received"] == 0:
            level, msg = "WARN", "no measurement received yet"
        elif d["bad_measurements"] > self._bad_seen:
            level, msg = "WARN", "bad measurements (NaN/inf/out of range) held"
        elif d["rate_hz"] == 0.0 and not event:
            level, msg = "STALE", "no measurement in the last period"
        else:
            level, msg = "OK", f"{d['active_controller']} active"
        if not event:
            self._bad_seen = d["bad_measurements"]
        self.pub_diag.publish(diagnostic_array(self, "control loop", "gimc_ros/controller", level, msg, d))
