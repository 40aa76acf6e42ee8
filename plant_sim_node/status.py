"""The plant's /diagnostics and ``--stats-out`` probes (executor side: snapshots only)."""
from __future__ import annotations

import time

from gimc_ros.ros.diagnostics import diagnostic_array, rate_hz
from gimc_ros.sim.realtime import percentiles_us
from gimc_ros.sim.simulator import MaglevSimulator


class PlantStatus:
    """Mixed into :class:`plant_sim_node.node.PlantSimNode`."""

    def probes(self) -> dict:
        """The whole run's probes, for ``--stats-out`` (gimc bench)."""
        n = self.book.k + 1
        published = self.book.published
        out = {"published": published, "warmup_published": self.warmup_published,
               "warmup_skipped": self.warmup_skipped,
               "scheduled": n, "stall_skipped_samples": self.ticks.skipped_ns // self.period_ns,
               "stall_skips": self.ticks.skips,
               "published_true_state": -(-published // self.v["true_state_every"]),
               "gap_m": self.sim.gap_m, "contact": self.sim.contact, "period_ns": self.period_ns,
               "timing": self.timing, "stamp0_ns": self._t0_wall - self.ticks.skipped_ns,
               "hot_path": "native" if self.io else "python", "loop_handbacks": self.handbacks}
        for name, key in (("slot", "slot"), ("late", "tick_lateness_ns"), ("lat", "latency_ns"), ("pub", "gap_publish_ns"),
                          ("rtt", "publish_to_command_ns"), ("apply", "command_apply_ns")):
            out[key] = self.probe[name].a[:n].tolist() if name in self.probe else []
        return out

    def stats(self) -> dict:
        """Snapshot for /diagnostics (executor thread; copies, never blocks the loop). On the
        native path C runs without the GIL meanwhile, so the simulator's values (``t_sim_s``,
        ``gap_m``, ...) may come from two adjacent samples: monitoring only."""
        sim, b, r = self.sim, self.book, self.run
        wake = r if self.io else self.ticks  # the native loop's schedule lives in the Run while C runs
        answered = b.answered  # read before published, and keep the two reads adjacent: C counts a
        # sample before its answer, so answered <= published holds in the snapshot while the loop
        # runs without the GIL
        d = {"published": b.published, "commands": b.commands, "answered": answered,
             "unmatched": b.unmatched, "timeouts": self.timeouts, "late_ticks": r.late_ticks,
             "late_commands": b.late_commands, "runt_commands": b.runts,
             "stall_skips": self.ticks.skips, "stall_skipped_ms": self.ticks.skipped_ns * 1e-6,
             "max_tick_lateness_us": r.max_late_ns * 1e-3, "max_tick_lateness_sample": r.max_late_k,
             "t_sim_s": sim.t_s, "gap_m": sim.gap_m, "contact": sim.contact or "none",
             "saturated_commands": sim.saturated_commands, "timing": self.timing, "mass_kg": sim.mass_kg,
             "delay_s": sim.delay_s, "hot_path": "native" if self.io else "python",
             "simulator": "python" if type(sim) is MaglevSimulator else "native",
             "loop_handbacks": self.handbacks, "wake_lead_us": wake.lead_ns * 1e-3, "wake_spin_us": wake.spin_ns * 1e-3}
        late = percentiles_us(self._late.latest(1000))
        lat = percentiles_us(self._lat.since_last())
        d.update({"tick_lateness_p50_us": late["p50"], "tick_lateness_p99_us": late["p99"],
                  "latency_p50_us": lat["p50"], "latency_p99_us": lat["p99"], "latency_max_us": lat["max"]})
        return d

    def _publish_diagnostics(self) -> None:
        now = time.monotonic_ns()
        d = self.stats()
        t_prev, pub_prev, ans_prev = self._last_diag
        d["rate_hz"] = rate_hz(d["published"] - pub_prev, now - t_prev)
        d["answer_rate_hz"] = rate_hz(d["answered"] - ans_prev, now - t_prev)
        self._last_diag = (now, d["published"], d["answered"])
        if not self._thread.is_alive() and not self._stop.is_set():
            level, msg = "ERROR", "plant loop thread died (see the log)"
        elif d["contact"] != "none":
            level, msg = "WARN", f"ball on a stop ({d['contact']})"
        elif d["timeouts"] or d["late_ticks"]:
            level, msg = "OK", "running (some late ticks / timeouts)"
        else:
            level, msg = "OK", "running"
        self.pub_diag.publish(diagnostic_array(self, "plant loop", "gimc_ros/plant_sim", level, msg, d))
