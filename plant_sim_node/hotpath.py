"""The plant's per-sample I/O: publish the gap on t_k, wait for the command, apply it.

Two paths with one timing model. ``hot_path: native`` (the real-time default):
:meth:`gimc_ros.ros.plant_native.PlantIO.run` runs whole samples in one C call without the GIL
(plantio.c ``pio_run``: sleep, publish, wait, record, integrate, measure), and queues each
command in the C simulator (:class:`gimc_ros.ros.sim_native.NativeMaglev`) as it takes it,
counting it in the shared :class:`~gimc_ros.ros.plant_native.Book` (``book_apply``);
``true_state`` goes out from C too. It hands back to :meth:`PlantHotPath._sample_run` only at
the samples that need Python (a parameter change, a scenario event, a contact, a stall, ...).
``python`` (and lockstep): :class:`gimc_ros.ros.hotpath.HotReader`/``HotWriter`` and
:class:`gimc_ros.sim.ticks.TickSchedule`, and :meth:`PlantHotPath._apply` does the same in
Python, in the same Book, and the node integrates the next sample right after.
"""
from __future__ import annotations

import struct
import time

from gimc_ros.ros.cdr import unpack_command
from gimc_ros.ros.plant_native import RING, RUN_DONE, RUN_EVENTS, RUN_STALLED, STALLED, STOPPED

NS = 1_000_000_000
LATE_EVERY = 10  #: late_command events: at most one per this many samples (the largest since the last)
#: the --stats-out probes, per sample (the order of plantio.c's P_* names)
PROBES = ("slot", "late", "lat", "pub", "rtt", "apply")


class PlantHotPath:
    """Mixed into :class:`plant_sim_node.node.PlantSimNode` (its loop thread)."""

    io = None  #: the PlantIO, when hot_path is native (real time) and it loaded
    handbacks = 0  #: pio_run calls (each returns when a sample needs Python): /diagnostics loop_handbacks

    def _init_io(self) -> None:
        """At construction: the native I/O, or a WARN and the Python path (the reason logged)."""
        if self.v["hot_path"] != "native" or self.lockstep:
            return
        try:
            from gimc_ros.ros.plant_native import PlantIO

            self.io = PlantIO(self.context.handle, self.sub_cmd.handle, self.pub_gap.pub.handle, self._gap_buf,
                              self.pub_state.pub.handle, self._state_buf)
        except Exception as e:  # noqa: BLE001 - NativeUnavailable, or an rcl error: say why, run Python
            self.get_logger().warning(f"hot_path native unavailable, the Python path runs instead: {e}")
            return
        self.get_logger().info("hot path: native (C, without the GIL)")

    def _sync_book(self) -> None:
        """At sample 0 and after a stall: the schedule's origins into the Book (book_apply and
        _apply match stamps and arrivals against them)."""
        b = self.book
        b.t0_ns, b.t0_wall_ns, b.started = self.ticks.t0_ns, self._t0_wall, 1

    # ---------------------------------------------------------------- one real-time sample
    def _sample_run(self, k: int, gap: float) -> bool:
        """Sample k (its gap measured) and the samples after it that need no Python, in one C
        call (plantio.c pio_run: each integrated, measured, published, answered and recorded as
        :meth:`_sample` and :meth:`_sample_native` do). The rare ones come back: a sample after
        a queued change, a scenario event, the noise block's end or a late command (Python runs
        the next), a contact event (Python measures that sample), a stall (Python runs that
        sample). Returns after the last sample done, as the other paths do."""
        run, ticks, sim, trace = self.run, self.ticks, self.sim, self.trace
        while True:
            stop_k = self.schedule.next_k if self.n_samples is None else min(self.schedule.next_k, self.n_samples)
            run.enter(ticks, sim, stop_k, self._late_post_k, trace)
            rc = self.io.run(gap)
            run.leave(ticks, sim, trace)
            self.handbacks += 1
            k = ticks.k
            if rc == RUN_DONE:
                self._after_command(k)
                return True
            if rc == RUN_EVENTS:
                gap = self._sample(k, integrated=True)
            elif rc == RUN_STALLED:
                skip = ticks.woke(self.io.out.woke_ns)
                stall = ticks.over_ns
                self._stalled(skip)
                return self._sample_native(k, run.gap, stall)
            else:
                if rc != STOPPED:  # not rclpy shutting down: say why the loop ends
                    self.get_logger().error(f"plant loop: pio_run returned {rc} (not attached?)")
                return False

    def _sample_native(self, k: int, gap: float, stall: int = 0) -> bool:
        """Once per sample after a stall (pio_run hands it back): sleep, publish sample k on
        t_k, wait for its command and queue every command taken (one C call), then true_state if
        due (C). ``stall``: how late the wake-up was, if it was a stall; the lateness recorded is
        the longest of the sample's stalls (a host stall on the wake-up after a freeze's skip
        once hid the freeze). False if rclpy shut down under the call."""
        io, ticks, out, P = self.io, self.ticks, self.io.out, self.period_ns
        while True:
            dl = ticks.deadline_ns(k)
            s, ns = divmod(self._t0_wall + k * P, NS)
            rc = io.cycle(ticks.wake_ns(), dl, ticks.stall_ns, s, ns, gap, dl + P - ticks.cutoff_ns)
            skip = ticks.woke(out.woke_ns)
            if rc != STALLED:
                break
            stall = max(stall, ticks.over_ns)
            self._stalled(skip)
        if rc < 0:
            return False
        self._sent(k, out.pub0_ns, out.pub1_ns)
        if self.probe:
            self._probe_commands(k)
        if k % self._state_every == 0:  # the state at t_k: commands only queue, nothing is integrated yet
            sim = self.sim
            io.state(s, ns, sim.gap_m, sim.vel_m_s, sim.current_A)
        self._record_lateness(k, stall or out.pub0_ns - dl)
        if self.trace is not None:
            self._trace_row(k, gap)
        self._after_command(k)  # true_state went out above: only the late-command announcement
        return True

    def _sample_python(self, k: int, gap: float) -> bool:
        """Once per sample: the same in Python (GIL released in the sleep and the wait only)."""
        ticks = self.ticks
        skip = ticks.wake()
        if skip:
            self._stalled(skip)
        self._record_lateness(k, ticks.spin_to_deadline())
        self._publish_python(k, gap)
        self._await_command(k, ticks.deadline_ns(k + 1) - ticks.cutoff_ns)
        self._after_command(k)
        return True

    def _publish_python(self, k: int, gap: float) -> None:
        """Once per sample (Python path and lockstep): sample k's gap published from Python."""
        p0 = time.monotonic_ns()
        self.pub_gap.publish(self._gap_buf.pack(*divmod(self._t0_wall + k * self.period_ns, NS), gap))
        self.book.published += 1
        self._sent(k, p0, time.monotonic_ns())
        self._keep_state(k, gap)

    def _stalled(self, skip: int) -> None:
        """Rare: this process stalled; the schedule moved on by ``skip`` ns."""
        self._t0_wall += skip
        self._sync_book()
        self.outbox.post("warning", f"plant stalled {self.ticks.over_ns * 1e-6:.1f} ms: schedule moved "
                         f"on by {skip * 1e-6:.0f} ms", {"kind": "stall", "t_s": self.sim.t_s,
                         "late_s": self.ticks.over_ns * 1e-9, "skipped_s": skip * 1e-9,
                         "skipped_total_ns": self.ticks.skipped_ns})

    def _record_lateness(self, k: int, late: int) -> None:
        """Once per sample (Python path; plantio.c record_late on the native one): the wake-up
        lateness record."""
        self._late.put(late)
        if "late" in self.probe:
            self.probe["late"].put(k, late)
        r = self.run
        if late > self.period_ns // 2:
            r.late_ticks += 1
        if late > r.max_late_ns:
            r.max_late_ns, r.max_late_k = late, k

    def _probe_commands(self, k: int) -> None:
        """Once per sample with --stats-out (native path, after a stall): the probes of the first answers C
        took in the last cycle (their transport; for sample k's, publish -> taken and taken ->
        queued)."""
        first_j, arrival, applied = self.io.firsts
        t0, P = self.ticks.t0_ns, self.period_ns
        for i in range(self.io.out.n):
            j = first_j[i]
            if j >= 0:
                self._probe_first(j, k, arrival[i] - (t0 + j * P), arrival[i], applied[i])

    def _probe_first(self, j: int, k: int, transport: int, now: int, applied: int) -> None:
        """Once per first answer with --stats-out: its transport and taken -> queued (every
        answer, also one taken after its sample's wait: bench adds the two for the latency), and
        for sample k's own, publish -> taken."""
        probe = self.probe
        probe["lat"].put(j, transport)
        probe["apply"].put(j, applied - now)
        if j == k:
            probe["rtt"].put(j, now - self._sent_ns)

    def _sent(self, k: int, p0: int, p1: int) -> None:
        """Once per sample: sample k went out at ``p0`` (the call took until ``p1``; counted in
        the Book: by C on the native path, before its answer can be)."""
        self._sent_ns = p0
        if self.probe:
            self.probe["pub"].put(k, p1 - p0)
            self.probe["slot"].put(k, k + self.ticks.skipped_ns // self.period_ns)

    def _trace_row(self, k: int, gap: float) -> None:
        """Once per sample, with --trace-out: sample k's row (the state at t_k: nothing has been
        integrated since)."""
        sim = self.sim
        self.trace.put(k, self._t0_wall + k * self.period_ns, gap, sim.gap_m, sim.current_A)

    def _keep_state(self, k: int, gap: float) -> None:
        """Once per sample (Python path and lockstep): the trace row and true_state packed (the
        state at t_k; sent after the command)."""
        sim = self.sim
        if self.trace is not None:
            self._trace_row(k, gap)
        if k % self._state_every == 0:
            self._state_buf.pack(*divmod(self._t0_wall + k * self.period_ns, NS), sim.gap_m, sim.vel_m_s, sim.current_A)
            self._state_due = True

    def _after_command(self, k: int) -> None:
        """Once per sample, after the command: true_state if due (Python path and lockstep; the
        native path sends it from C), a late command announced."""
        self._publish_state()
        if self.book.late_max and k - self._late_post_k >= LATE_EVERY:
            self._announce_late(k)

    def _publish_state(self) -> None:
        """Once per sample, after the command: the monitoring stream true_state, if due."""
        if self._state_due:
            self._state_due = False
            self.pub_state.publish(self._state_buf.buf)

    def _announce_late(self, k: int) -> None:
        """Rare (at most every LATE_EVERY samples): a command came late (transport only, not the
        injected delay): the controller holds its evidence over the transient (issue 12)."""
        late_s = self.book.late_max * 1e-9 * self._sim_per_wall
        self.book.late_max = 0
        self._late_post_k = k
        self.outbox.post("info", None, {"kind": "late_command", "t_s": self.sim.t_s, "late_s": late_s})

    # ---------------------------------------------------------------- commands (Python path)
    def _await_command(self, k: int, until_ns: int) -> None:
        """Once per sample: wait on the command subscription until sample k is answered or
        ``until_ns``; every command taken meanwhile is applied (GIL released while waiting)."""
        mono = time.monotonic_ns
        while not self._flags[k % RING] and not self._stop.is_set():
            left = until_ns - mono()
            if left <= 0:
                return
            self.sub_cmd.wait_ns(left)
            self._drain_commands()

    def _drain_commands(self) -> None:
        """Take and apply every command waiting (usually one, or none); malformed CDR as
        plantio.c takes it: too short for a stamp, dropped and counted (``runts``), else a
        command with no effort (NaN), which is neither applied nor counted."""
        take = self.sub_cmd.take
        b = take()
        while b is not None:
            now = time.monotonic_ns()
            try:
                cmd = unpack_command(b)
            except (struct.error, ValueError):  # rare: a foreign writer's bytes (no effort: not applied)
                self.book.runts += len(b) < 12
            else:
                self._apply(*cmd, now)
            b = take()

    def _apply(self, sec: int, nsec: int, current: float, now: int) -> None:
        """Once per command (Python path and lockstep; the native path runs the same rules in C,
        plantio.c book_apply): queue it in the simulator at its arrival offset ``now`` within the
        sample (lockstep: at lockstep_latency_s), and count it in the Book."""
        b = self.book
        if not b.started or current != current:  # before sample 0 (a warm-up answer), or no effort (NaN)
            b.warm_answers += current == current
            return
        b.commands += 1
        P = b.period_ns
        t0 = b.t0_ns
        j = (sec * NS + nsec - b.t0_wall_ns + P // 2) // P
        k = b.k
        if j < 0:  # a late answer to the warm-up: never applied
            return
        if not (0 <= k - j < RING):
            # answers no recent sample (e.g. the controller's coil-off on a lost peer): in real
            # time the coil driver applies it like any command; lockstep ignores it
            b.unmatched += 1
            if not self.lockstep:
                lat = (now - (t0 + self.sim.sample * P)) * 1e-9 * b.sim_per_wall
                self.sim.command(current, lat if lat > 0.0 else 0.0)
            return
        flags = self._flags
        first = not flags[j % RING]
        if self.lockstep:
            if not first:  # a second answer to one sample (sample 0 is sent until answered): ignored
                return
            if j != k:
                b.unmatched += 1  # an answer that came after its timeout: ignored
                return
            self.sim.command(current, self.lockstep_latency_s)
        else:
            lat = (now - (t0 + self.sim.sample * P)) * 1e-9 * b.sim_per_wall
            self.sim.command(current, lat if lat > 0.0 else 0.0)
            transport = now - (t0 + j * P)
            self._lat.put(transport)
            if transport > b.late_ns and first:
                b.late_commands += 1
                if transport > b.late_max:
                    b.late_max = transport
            if first and self.probe:
                self._probe_first(j, k, transport, now, time.monotonic_ns())
        if first:
            flags[j % RING] = 1
            b.answered += 1
