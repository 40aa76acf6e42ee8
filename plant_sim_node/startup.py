"""How the plant's loop starts: matched peers, then (real time) a warm-up until the controller
answers, so sample 0 is the first sample a commanding controller sees."""
from __future__ import annotations

import time

from gimc_ros.sim.realtime import DeadlineSleeper

NS = 1_000_000_000


class PlantStartup:
    """Mixed into :class:`plant_sim_node.node.PlantSimNode` (its loop thread)."""

    def _wait_for_peers(self) -> None:
        """Matched endpoints on both sides, not names in the graph (on a loaded machine the graph
        showed the controller ~1.6 s before its commands arrived)."""
        t_log = time.monotonic()
        while not self._stop.is_set():
            if (self.pub_gap.get_subscription_count() >= self.v["wait_for_subscribers"]
                    and self.sub_cmd.get_publisher_count() > 0):
                time.sleep(0.3)  # let discovery of the return path settle both ways
                return
            if time.monotonic() - t_log > 5.0:
                self.outbox.post("info", "waiting for a controller (gap subscriber, coil_current publisher)")
                t_log = time.monotonic()
            time.sleep(0.02)

    def _warm_up(self, t0: int) -> int:
        """Real time, before sample 0: the ball at rest on the 1 kHz schedule (noise-free, nothing
        integrated, answers not applied) until the controller answers one: matched endpoints do
        not mean an active controller (it may still be configuring). Returns sample 0's instant,
        the next slot of the same schedule, so the stamps the controller sees run on evenly."""
        ticks, P = self.ticks, self.period_ns
        ticks.start(t0)
        sleeper = DeadlineSleeper()
        rest = self.sim.gap_m
        t_log = time.monotonic()
        while not self._warm_answers and not self._stop.is_set():
            dl = ticks.deadline_ns()
            sleeper.sleep_until_ns(dl)
            s, ns = divmod(dl + self._wall_minus_mono, NS)
            self.pub_gap.publish(self._gap_buf.pack(s, ns, rest))
            self.warmup_published += 1
            self.sub_cmd.wait_ns(dl + P - ticks.lead_ns - time.monotonic_ns())
            self._drain_commands()
            ticks.advance()
            if time.monotonic() - t_log > 5.0:
                self.outbox.post("info", "warm-up: waiting for the controller to answer")
                t_log = time.monotonic()
        dl = ticks.deadline_ns()  # the next slot, at least a period ahead (a late warm-up skips some)
        return dl + max(0, -(-(time.monotonic_ns() + P - dl) // P)) * P
