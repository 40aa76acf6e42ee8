"""Nonlinear maglev simulator: eq. (8)-(9) integrated by RK4, with an actuator delay line.

Timing model (the same one the ROS ``plant_sim_node`` uses):

* The gap is sampled every ``Ts`` (1 ms) at t_k = k Ts; :meth:`MaglevSimulator.measure` returns it
  with sensor noise.
* A current command issued for sample k reaches the plant ``latency_s`` after t_k (the
  controller's computation and transport) and takes effect ``delay_s`` later still (the injected
  communication-delay fault). Both are rounded to the internal step ``h = 0.1 ms``, so 1 ms and
  1.5 ms are exact. The coil current is held between commands (zero-order hold). When the delay
  shrinks mid-run, a newer command supersedes every queued older one due at or after it.
* The coil driver is unipolar: the applied current is clipped to
  [``current_min_A``, ``current_max_A``] and each clipped command is counted.
* The gap is confined to [``gap_min_m``, ``gap_max_m``]: touching the magnet or dropping onto the
  support stops the ball (inelastic) and is recorded as an event, never as a NaN or exception.

More faults (after the GIMC fault-tolerance papers the paper cites, [5], [6]): a sensor gain
(``sensor_gain``, measured = gain x gap + bias) and bias (``sensor_bias_m``), a weakening coil
(``coil_gain`` scales k of (9): 1 is healthy, 0.8 a 20 % loss of actuator gain), and a constant
external force (``force_disturbance_N``).

Sensor-noise model: white Gaussian noise of standard deviation ``noise_std_m`` (default 2 um,
typical of an eddy-current gap sensor) added to every sample, from a seeded generator so runs are
reproducible. Without it the linear loop on the nominal plant has nothing to excite the
instability that a delay causes when the ball sits still at the operating point.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..control.plant import G_M_S2, NOMINAL, TS_S, MaglevParams

SUBSTEPS = 10  #: internal RK4 steps per sample (h = 0.1 ms)
H_S = TS_S / SUBSTEPS
QUEUE_LEN = 1024  #: pending commands; more than 100 ms of delay at 1 kHz


@dataclass
class Event:
    """A physical event: ``kind`` is 'touch' (ball on the magnet), 'drop' (ball on its support)
    or 'release' (ball left a stop again)."""

    t_s: float
    kind: str
    gap_m: float


@dataclass
class SimConfig:
    params: MaglevParams = field(default_factory=lambda: NOMINAL)
    delay_s: float = 0.0
    noise_std_m: float = 2e-6
    force_disturbance_N: float = 0.0  #: constant external force, positive pushes the ball down
    sensor_gain: float = 1.0
    sensor_bias_m: float = 0.0
    coil_gain: float = 1.0  #: multiplies k of (9)
    seed: int = 0


class MaglevSimulator:
    """Ball under an electromagnet, m x'' = m g - k (i/(x+x0))^2 + F_d, eq. (8)-(9).

    Parameters that faults change (``mass_kg``, ``delay_s``, ``noise_std_m``,
    ``force_disturbance_N``, ``sensor_gain``, ``sensor_bias_m``, ``coil_gain``) are plain
    attributes and may change between any two samples.
    """

    def __init__(self, config: SimConfig | None = None, gap_m: float | None = None):
        c = config or SimConfig()
        self.p = c.params
        self.mass_kg = c.params.mass_kg
        self.delay_s = c.delay_s
        self.noise_std_m = c.noise_std_m
        self.force_disturbance_N = c.force_disturbance_N
        self.sensor_gain = c.sensor_gain
        self.sensor_bias_m = c.sensor_bias_m
        self.coil_gain = c.coil_gain
        self._rng = np.random.default_rng(c.seed)
        self._noise = self._rng.standard_normal(4096)
        self._noise_i = 0
        self.events: list[Event] = []
        self.saturated_commands = 0
        self.substep = 0
        self._q_at = [0] * QUEUE_LEN
        self._q_val = [0.0] * QUEUE_LEN
        self._q_head = 0
        self._q_n = 0
        self.reset(gap_m)

    # -- state ------------------------------------------------------------------------------
    def reset(self, gap_m: float | None = None, current_A: float | None = None) -> None:
        """Ball at rest at ``gap_m`` (default X), coil at ``current_A`` (default: the equilibrium
        current for the present mass and coil gain). The clock keeps running and queued commands
        stay queued: a reset is an event in the run, not a new run."""
        self.gap_m = self.p.gap_op_m if gap_m is None else float(gap_m)
        self.vel_m_s = 0.0
        if current_A is None:
            current_A = (self.gap_m + self.p.x0_m) * math.sqrt(
                self.mass_kg * G_M_S2 / (self.coil_gain * self.p.k_Nm2_A2))
        self.current_A = current_A
        self.contact: str | None = None  # 'touch' / 'drop' while resting on a stop

    @property
    def t_s(self) -> float:
        return self.substep * H_S

    @property
    def sample(self) -> int:
        return self.substep // SUBSTEPS

    # -- sensor -----------------------------------------------------------------------------
    def measure(self) -> float:
        """Measured gap (m) now: sensor_gain x true gap + sensor_bias_m + white Gaussian noise,
        saturated at the sensor's range [gap_min_m, gap_max_m] (a ball on a stop reads the stop,
        not the stop minus noise: REP 117 ranges are within [min_range, max_range], and the
        controller refuses anything outside as a bad measurement)."""
        if self._noise_i == len(self._noise):
            self._noise = self._rng.standard_normal(len(self._noise))
            self._noise_i = 0
        n = self._noise[self._noise_i]
        self._noise_i += 1
        y = self.sensor_gain * self.gap_m + self.sensor_bias_m + self.noise_std_m * float(n)
        p = self.p
        return p.gap_min_m if y < p.gap_min_m else (p.gap_max_m if y > p.gap_max_m else y)

    # -- actuator ---------------------------------------------------------------------------
    def command(self, current_A: float, latency_s: float = 0.0) -> None:
        """Queue a current command that arrived ``latency_s`` after the current sample instant.

        It takes effect at the arrival plus ``delay_s``, rounded to the 0.1 ms step.
        """
        at = self.substep + int(round((latency_s + self.delay_s) / H_S))
        # a newer command supersedes queued older ones that would take effect at or after it
        while self._q_n and self._q_at[(self._q_head + self._q_n - 1) % QUEUE_LEN] >= at:
            self._q_n -= 1
        if self._q_n == QUEUE_LEN:  # queue full: drop the oldest
            self._q_head = (self._q_head + 1) % QUEUE_LEN
            self._q_n -= 1
        j = (self._q_head + self._q_n) % QUEUE_LEN
        self._q_at[j] = at
        self._q_val[j] = current_A
        self._q_n += 1

    def _apply_due(self) -> None:
        while self._q_n and self._q_at[self._q_head] <= self.substep:
            i = self._q_val[self._q_head]
            self._q_head = (self._q_head + 1) % QUEUE_LEN
            self._q_n -= 1
            if not (i >= self.p.current_min_A):  # also catches NaN
                i = self.p.current_min_A
                self.saturated_commands += 1
            elif i > self.p.current_max_A:
                i = self.p.current_max_A
                self.saturated_commands += 1
            self.current_A = i

    # -- dynamics ---------------------------------------------------------------------------
    def advance(self, n_substeps: int = SUBSTEPS) -> None:
        """Integrate ``n_substeps`` internal steps of 0.1 ms (default: one sample)."""
        p = self.p
        k_m = self.coil_gain * p.k_Nm2_A2 / self.mass_kg
        x0 = p.x0_m
        fd_m = self.force_disturbance_N / self.mass_kg
        h = H_S
        for _ in range(n_substeps):
            self._apply_due()
            i2 = self.current_A * self.current_A
            x, v = self.gap_m, self.vel_m_s
            g0 = G_M_S2 + fd_m
            # RK4 on x' = v, v' = g + F_d/m - (k/m) i^2/(x+x0)^2 (current held over the step)
            a1 = g0 - k_m * i2 / (x + x0) ** 2
            x2 = x + 0.5 * h * v
            v2 = v + 0.5 * h * a1
            a2 = g0 - k_m * i2 / (x2 + x0) ** 2
            x3 = x + 0.5 * h * v2
            v3 = v + 0.5 * h * a2
            a3 = g0 - k_m * i2 / (x3 + x0) ** 2
            x4 = x + h * v3
            v4 = v + h * a3
            a4 = g0 - k_m * i2 / (x4 + x0) ** 2
            x = x + h / 6.0 * (v + 2 * v2 + 2 * v3 + v4)
            v = v + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
            self.substep += 1
            self._limit(x, v, a4)

    def _limit(self, x: float, v: float, a: float) -> None:
        p = self.p
        if x <= p.gap_min_m:
            x, v = p.gap_min_m, 0.0
            if self.contact != "touch":
                self.contact = "touch"
                self.events.append(Event(self.t_s, "touch", x))
        elif x >= p.gap_max_m:
            x, v = p.gap_max_m, 0.0
            if self.contact != "drop":
                self.contact = "drop"
                self.events.append(Event(self.t_s, "drop", x))
        elif self.contact is not None:
            self.contact = None
            self.events.append(Event(self.t_s, "release", x))
        if self.contact == "touch" and a > 0 or self.contact == "drop" and a < 0:
            # net force pulls the ball off the stop: let it go on the next step
            x = x + (1e-9 if self.contact == "touch" else -1e-9)
        self.gap_m, self.vel_m_s = x, v

    @property
    def levitating(self) -> bool:
        return self.contact is None
