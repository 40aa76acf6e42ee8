"""The hot path's transitions as log lines and /diagnostics events, the same for the Python and
the native loop (posted to the outbox: never logged from the loop itself)."""
from __future__ import annotations


class ControllerTransitions:
    """Mixed into :class:`controller_node.node.ControllerNode`."""

    def _post_stale(self, quiet_ns: float) -> None:
        self.outbox.post("warning", f"no measurement for {quiet_ns * 1e-6:.1f} ms: measurements stale "
                         f"(coil off after {self.lost_timeout_ns * 1e-6:.0f} ms)", {"kind": "stale"})

    def _post_lost(self, quiet_ns: float) -> None:
        self.outbox.post("error", f"no measurement for {quiet_ns * 1e-6:.1f} ms: lost peer, coil off", {"kind": "lost"})

    def _post_back(self, was_lost: bool) -> None:
        if was_lost:
            self.outbox.post("warning", "measurements are back: controller states re-initialised", {"kind": "back"})
        else:
            self.outbox.post("info", "measurements are back", {"kind": "back"})

    def _post_reset(self) -> None:
        self.outbox.post("info", "reset: controller states zeroed, switch re-armed", {"kind": "reset"})

    def _post_reference(self, value: float, sns: int) -> None:
        self.outbox.post("info", f"scenario: reference_m := {value!r} at the measurement stamped {sns}",
                         {"kind": "reference", "value": value})

    def _post_switch(self, on: bool, t_s: float, cause: str, abs_r: float, j_th: float, energy: float,
                     e_th: float) -> None:
        what = "switch on: q = Q f applied (K)" if on else "switch off: back to K0"
        self.outbox.post("info", f"{what} at t = {t_s:.3f} s, cause {cause}: |r| = {abs_r:.3e} m (J_th {j_th:.3e}), "
                         f"energy = {energy:.3e} m^2 (E_th {e_th:.3e})", {"kind": "switch"})
