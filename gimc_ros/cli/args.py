"""Argument types that check ranges before anything starts: a bad value ends ``gimc`` with exit
code 2 and a message naming the value and what is allowed (argparse's own error path)."""
from __future__ import annotations

import argparse
import math


def bounded(kind, lo=None, hi=None, lo_open: bool = False, unit: str = ""):
    """An argparse ``type``: ``kind`` (float or int) within [lo, hi] ((lo, hi] with ``lo_open``)."""
    lb = "(" if lo_open else "["
    u = f" {unit}" if unit else ""
    what = f"{'a finite number' if kind is float else 'an integer'} in {lb}{lo}, {hi}]{u}"

    def convert(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if kind is float and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
        if (lo is not None and (v < lo or (lo_open and v == lo))) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{text} is outside {what}")
        return v

    convert.__name__ = f"{kind.__name__} in {lb}{lo}, {hi}]"
    return convert


DOMAIN = bounded(int, 0, 232)  #: ROS_DOMAIN_ID range that maps to valid ports (ROS 2 docs: 0-232)
