"""Per-sample traces a node writes of what it did itself (``--trace-out``), no ROS import.

An observer on the topics can lose samples (best-effort 1 kHz streams); the nodes cannot lose their
own. ``plant_sim_node --trace-out plant.csv`` writes, per plant sample k, the stamp it published
and the measured gap, true gap and applied current at t_k; ``controller_node --trace-out
controller.csv`` writes, per measurement it stepped, the stamp it answered, r, f, the switch and
the command. Joined on the stamp, the two give the loop sample by sample (:func:`join`); in
lockstep timing two runs of the same case write byte-identical files (floats as ``repr``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

PLANT_COLUMNS = ("k", "stamp_ns", "y_m", "gap_m", "current_A")
CONTROLLER_COLUMNS = ("stamp_ns", "r_m", "f_m", "switch_on", "command_A")


class SampleTrace:
    """Preallocated rows (``capacity`` x columns, float64; stamps kept as int64 apart). ``put``
    runs once per sample: scalar stores into preallocated arrays, nothing allocated."""

    def __init__(self, columns: tuple, capacity: int):
        self.columns = columns
        self.stamps = np.zeros(int(capacity), dtype=np.int64)
        self.values = np.zeros((int(capacity), len(columns) - 1 - ("k" in columns)))
        self.keys = np.zeros(int(capacity), dtype=np.int64)
        self.n = 0

    def put(self, key: int, stamp_ns: int, a: float, b: float, c: float, d: float = 0.0) -> None:
        """Once per sample: one row (dropped when the capacity is full)."""
        i = self.n
        if i >= len(self.stamps):
            return
        self.keys[i] = key
        self.stamps[i] = stamp_ns
        row = self.values[i]
        row[0] = a
        row[1] = b
        row[2] = c
        if len(row) > 3:
            row[3] = d
        self.n = i + 1

    def write(self, path) -> None:
        """The rows as CSV, floats as ``repr`` (exact round trip: byte-identical for identical runs)."""
        with open(path, "w") as fh:
            fh.write(",".join(self.columns) + "\n")
            has_k = "k" in self.columns
            for i in range(self.n):
                head = [str(int(self.keys[i]))] if has_k else []
                vals = [repr(float(x)) for x in self.values[i]]
                fh.write(",".join(head + [str(int(self.stamps[i]))] + vals) + "\n")


def read(path) -> dict:
    """A trace CSV as {column: array} (stamps and k as int64)."""
    path = Path(path)
    lines = path.read_text().splitlines()
    cols = lines[0].split(",")
    rows = [ln.split(",") for ln in lines[1:]]
    out = {}
    for j, c in enumerate(cols):
        if c in ("k", "stamp_ns"):
            out[c] = np.array([int(r[j]) for r in rows], dtype=np.int64)
        else:
            out[c] = np.array([float(r[j]) for r in rows])
    return out


def join(plant: dict, controller: dict) -> dict:
    """The plant's samples with the controller's answer to each (NaN where none: a lost sample or
    a stale one); the controller's rows keyed by the stamp they echo. Adds ``answered``."""
    n = len(plant["stamp_ns"])
    idx = {int(s): i for i, s in enumerate(controller["stamp_ns"])}
    out = dict(plant)
    take = np.array([idx.get(int(s), -1) for s in plant["stamp_ns"]], dtype=np.int64)
    ok = take >= 0
    for c in CONTROLLER_COLUMNS[1:]:
        col = np.full(n, np.nan)
        col[ok] = controller[c][take[ok]]
        out[c] = col
    out["answered"] = ok
    return out
