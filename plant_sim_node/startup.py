"""How the plant's loop starts: matched peers, then (real time) a warm-up until the controller
answers, so sample 0 is the first sample a commanding controller sees."""
from __future__ import annotations

import time

from rclpy.duration import Duration

from gimc_ros.sim.realtime import DeadlineSleeper

NS = 1_000_000_000
CLOCK_ACK_S = 5.0  #: lockstep: how long sample 0 waits for plant_clock's acknowledgements
#: lockstep: an unanswered sample 0 is sent again this often (a controller not yet active drops
#: it; the first wait was once the whole lockstep_timeout_s: a demo whose controller came up late
#: started 2 s late)
RESEND_NS = 50_000_000


class PlantStartup:
    """Mixed into :class:`plant_sim_node.node.PlantSimNode` (its loop thread)."""

    def _wait_for_peers(self) -> None:
        """Matched endpoints on both sides, not names in the graph (on a loaded machine the graph
        showed the controller ~1.6 s before its commands arrived). With a scenario file the
        controller places its reference events from sample 0's stamp (on ``plant_clock``), so as
        many ``plant_clock`` readers as gap readers: an observer's reader alone once let the start
        reach a controller matched later, 6 samples after the reference step was due."""
        n = self.v["wait_for_subscribers"]
        scenario = bool(len(self.schedule) or self.v["scenario_file"])
        t_log = time.monotonic()
        while not self._stop.is_set():
            if (self.pub_gap.get_subscription_count() >= n and self.sub_cmd.get_publisher_count() > 0
                    and (not scenario or self.pub_clock.get_subscription_count() >= n)):
                time.sleep(0.3)  # let discovery of the return path settle both ways
                return
            if time.monotonic() - t_log > 5.0:
                self.outbox.post("info", f"waiting for a controller: gap subscribers {self.pub_gap.get_subscription_count()}"
                                 f"/{n}, coil_current publishers {self.sub_cmd.get_publisher_count()}/1"
                                 + (f", plant_clock subscribers {self.pub_clock.get_subscription_count()}/{n}" if scenario else ""))
                t_log = time.monotonic()
            time.sleep(0.02)

    def _await_clock_acked(self) -> None:
        """Lockstep, before sample 0: the plant_clock just published acknowledged by every reader
        matched (it is reliable), so the controller has it before its first measurement. Matched
        on the plant's side is not matched on the reader's: beside a CPU hog a controller once got
        it ~250 ms late, after sample 318, measured lockstep stamps as late and missed its
        reference step at sample 100. At most ``CLOCK_ACK_S``, then a WARN and on."""
        t_end = time.monotonic() + CLOCK_ACK_S
        while not self._stop.is_set():
            if self.pub_clock.wait_for_all_acked(Duration(nanoseconds=20_000_000)):
                return
            if time.monotonic() > t_end:
                self.outbox.post("warning", f"plant_clock not acknowledged by all its readers within {CLOCK_ACK_S} s: "
                                 "sample 0 goes out anyway (a reader that has not got it runs without the "
                                 "plant's timing and scenario clock)")
                return

    def _hold_sample0(self, timeout_ns: int) -> None:
        """Lockstep: sample 0 is held until answered (the controller may not be active yet): sent
        again, the same bytes, so every run starts the same way (the controller answers a repeated
        stamp with its previous command, without stepping)."""
        t_log = time.monotonic()
        while not self._flags[0] and not self._stop.is_set():
            self.pub_gap.publish(self._gap_buf.buf)
            self._await_command(0, time.monotonic_ns() + min(timeout_ns, RESEND_NS))
            if time.monotonic() - t_log > 5.0:
                self.outbox.post("info", "holding sample 0: waiting for the controller to answer")
                t_log = time.monotonic()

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
        while not self.book.warm_answers and not self._stop.is_set():
            dl = ticks.deadline_ns()
            sleeper.sleep_until_ns(dl)
            s, ns = divmod(dl + self._wall_minus_mono, NS)
            self.pub_gap.publish(self._gap_buf.pack(s, ns, rest))
            self.warmup_published += 1
            self.sub_cmd.wait_ns(dl + P - ticks.cutoff_ns - time.monotonic_ns())
            self._drain_commands()
            ticks.advance()
            if time.monotonic() - t_log > 5.0:
                self.outbox.post("info", "warm-up: waiting for the controller to answer")
                t_log = time.monotonic()
        dl = ticks.deadline_ns()  # the next slot, if there is still the lead's time before it
        late = time.monotonic_ns() + ticks.cutoff_ns - dl  # a late warm-up skips slots (counted)
        self.warmup_skipped = -(-late // P) if late > 0 else 0
        return dl + self.warmup_skipped * P
