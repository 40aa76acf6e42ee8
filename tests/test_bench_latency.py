"""gimc bench's latency figures from the plant's probes (gimc_ros/bench/loop.py latency_split),
on hand-made probe sets: no ROS process.

The floor's ping counts an echo taken in its own period's wait, timed at the take; the summary
latency counts ours the same way (the answers the plant took in their own sample's wait, marked
by their publish -> taken probe), and a second figure counts every answer. Mutants caught here:
the split by ``latency < period`` (the first case's 0.9 ms own-wait answer is dropped, the late
0.95 ms one kept), the apply stage left out, an unanswered sample counted in the share.
"""
from __future__ import annotations

import math

import pytest

from gimc_ros.bench.loop import latency_split

NAN = math.nan
P = 1_000_000


def test_own_wait_answers_against_every_answer():
    # four samples: own-wait answers of 200 and 900 us (the second timed late at its take), a
    # late answer taken in the next sample's wait at 1050 us, a 950 us late one, and no answer
    p = {"latency_ns": [200_000, 900_000, 1_050_000, 950_000, NAN],
         "command_apply_ns": [500, 500, 500, 500, NAN],
         "publish_to_command_ns": [150_000, 850_000, NAN, NAN, NAN]}
    own, every, share = latency_split(p, P)
    assert own["max"] == pytest.approx(900.5) and own["p50"] == pytest.approx(550.5)
    assert every["max"] == pytest.approx(1050.5)
    assert share == 0.5  # 2 of the 4 answered


def test_a_probe_set_without_the_mark_takes_the_answers_within_one_period():
    p = {"latency_ns": [200_000, 1_200_000, NAN]}  # the baseline's: transport only
    own, every, share = latency_split(p, P)
    assert own["max"] == pytest.approx(200.0) and every["max"] == pytest.approx(1200.0) and share == 0.5


def test_no_answer_at_all():
    own, every, share = latency_split({"latency_ns": [NAN, NAN], "command_apply_ns": [NAN, NAN],
                                       "publish_to_command_ns": [NAN, NAN]}, P)
    assert share == 0.0 and own["p50"] is None and every["p50"] is None
