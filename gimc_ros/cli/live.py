"""Latest values of the service's topics, for ``gimc monitor`` and ``gimc demo``."""
from __future__ import annotations

import json
import math
import threading

from ..ros import plant_clock
from ..ros.session import RosSession, diag_values


class Live:
    """Latest values of the project's topics, for monitor and demo."""

    def __init__(self, s: RosSession, record: bool = False, fast_extras: bool = True, count_gap: bool = False):
        self.gap = math.nan
        self.t_plant = math.nan
        self.true_gap = math.nan
        self.current = math.nan
        self.cmd = math.nan
        self.r = math.nan
        self.switch = None
        self.active = "?"
        self.events = []
        self.switch_log = []
        self.diag = {}
        self.record = record
        self.rec_state = []  # (t_sim, gap, current)
        self.rec_r = []  # (t_wall, r)
        self.stamp0_ns = None
        self.gaps_seen = 0
        self._lock = threading.Lock()
        s.subscribe("true_state", self._state)
        s.subscribe("residual", self._r)
        s.subscribe("active_controller", self._active)
        s.subscribe("events", self._event)
        s.subscribe("plant_clock", self._clock)
        s.subscribe("/diagnostics", self._diag)
        if count_gap:  # serialised, not converted: a counter (and a gap subscriber the plant can wait for)
            s.subscribe("gap", self._gap, raw=True)
        if fast_extras:  # two more 1 kHz streams: the monitor shows them, the demo does not
            s.subscribe("switch_state", self._switch)
            s.subscribe("coil_current", self._cmd)

    def _state(self, m):
        st = m.header.stamp
        if self.stamp0_ns is None:
            return  # the plant's plant_clock (latched) gives the stamp of sample 0
        self.t_plant = (st.sec * 1_000_000_000 + st.nanosec - self.stamp0_ns) * 1e-9
        self.true_gap, self.current = m.position[0], m.effort[0]
        if self.record:
            self.rec_state.append((self.t_plant, self.true_gap, self.current))

    def _gap(self, b):
        self.gaps_seen += 1

    def _r(self, m):
        self.r = m.data
        if self.record:
            self.rec_r.append((self.t_plant, m.data))

    def _cmd(self, m):
        self.cmd = m.effort[0] if m.effort else math.nan

    def _switch(self, m):
        self.switch = m.data

    def _active(self, m):
        self.active = m.data
        self.switch_log.append((self.t_plant, m.data))

    def _event(self, m):
        try:
            e = json.loads(m.data)
        except ValueError:
            e = {"raw": m.data}
        self.events.append(e)

    def _clock(self, m):
        try:
            self.stamp0_ns = plant_clock.parse(m.data).stamp0_ns
        except ValueError:
            pass  # not this project's plant_clock: t_plant stays unknown

    def _diag(self, m):
        for st in m.status:
            self.diag[st.name.split(":")[0]] = diag_values(st)
