"""Loop margins on a dense frequency grid.

``control.margin`` is unreliable on an open-loop-unstable loop with several crossings, so margins
are read off L(jw) (or L(e^{jw Ts})) sampled on a dense logarithmic grid, each crossing refined
by linear interpolation in log-frequency, and then checked against closed-loop poles by
``tests/test_core_synthesis.py``.

For an open-loop unstable plant the loop tolerates a gain *decrease* down to a lower gain margin
(below 1, reported as negative dB) and an increase up to an upper one (if any).
Delay margin = min over gain crossovers with positive phase margin of PM / w_c.
"""
from __future__ import annotations

import numpy as np


def _crossings(w: np.ndarray, g: np.ndarray) -> list[float]:
    """Frequencies where g changes sign, interpolated in log w."""
    idx = np.where(np.sign(g[:-1]) * np.sign(g[1:]) < 0)[0]
    lw = np.log(w)
    return [float(np.exp(lw[i] - g[i] * (lw[i + 1] - lw[i]) / (g[i + 1] - g[i]))) for i in idx]


def margins(loop, w: np.ndarray) -> dict:
    """Margins of the negative-feedback loop with frequency response ``loop(w) -> complex``."""
    Lw = loop(w)
    mag = np.abs(Lw)
    phase = np.unwrap(np.angle(Lw))
    wc = _crossings(w, np.log(mag))
    pms = []
    for c in wc:
        Lc = loop(np.array([c]))[0]
        pm = float((np.degrees(np.angle(Lc)) + 180.0 + 180.0) % 360.0 - 180.0)
        pms.append((c, pm))
    # phase crossovers: phase = -180 (mod 360)
    wp = [c for c in _crossings(w, np.sin(phase)) if np.cos(np.interp(np.log(c), np.log(w), phase)) < 0]
    gms = [float(1.0 / np.abs(loop(np.array([c]))[0])) for c in wp]
    lower = [g for g in gms if g < 1]
    upper = [g for g in gms if g > 1]
    positive = [(c, pm) for c, pm in pms if pm > 0]
    dm = min((np.radians(pm) / c for c, pm in positive), default=0.0)
    c_main, pm_main = min(pms, key=lambda t: t[1]) if pms else (float("nan"), float("nan"))
    return {
        "crossover_rad_s": c_main,
        "phase_margin_deg": pm_main,
        "gain_crossovers_rad_s": [c for c, _ in pms],
        "phase_margins_deg": [pm for _, pm in pms],
        "phase_crossovers_rad_s": wp,
        "gain_margin_lower_db": float(20 * np.log10(max(lower))) if lower else None,
        "gain_margin_upper_db": float(20 * np.log10(min(upper))) if upper else None,
        "delay_margin_s": float(dm),
    }
