"""``plant_clock``'s message: how the plant keeps time (plain JSON in a ``std_msgs/String``, no
ROS import). Written by the plant just before sample 0 and after each stall skip; read by the controller
(its lockstep watchdog, its reference schedule), ``gimc monitor`` / ``demo`` and the tests."""
from __future__ import annotations

import json
from typing import NamedTuple

TIMINGS = ("realtime", "lockstep")


class PlantClock(NamedTuple):
    timing: str  #: 'realtime' or 'lockstep'
    stamp0_ns: int  #: sample 0's stamp
    skipped_ns: int  #: the stall skips so far: the stamps run ahead of the samples by this

    @property
    def lockstep(self) -> bool:
        return self.timing == "lockstep"

    def encode(self) -> str:
        return json.dumps(self._asdict())


def parse(data: str) -> PlantClock:
    """The message's JSON -> :class:`PlantClock`; ValueError names the value that is wrong."""
    try:
        c = json.loads(data)
        clock = PlantClock(c["timing"], c["stamp0_ns"], c["skipped_ns"])
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"plant_clock {data[:200]!r}: want JSON with timing, stamp0_ns, skipped_ns ({e!r})") from None
    if clock.timing not in TIMINGS:
        raise ValueError(f"plant_clock timing {clock.timing!r}: allowed {', '.join(TIMINGS)}")
    if not all(type(v) is int and v >= 0 for v in clock[1:]):
        raise ValueError(f"plant_clock stamp0_ns {clock.stamp0_ns!r}, skipped_ns {clock.skipped_ns!r}: "
                         "want integers >= 0 (ns)")
    return clock
