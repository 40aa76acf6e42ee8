"""The `gimc` command refuses bad arguments before it starts anything (exit 2, a message naming
the value and what is allowed), and its exit code tells the truth."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BAD = [  # (arguments, what the message must name)
    (["sim", "--latency", "-1"], ["-1", "[0, 0.01] s"]),
    (["sim", "--threshold", "0"], ["0", "(0, 0.01] m"]),
    (["sim", "--scenario", "nope"], ["'nope'", "stability"]),
    (["design", "--timeout", "0"], ["0", "(0, 3600] s"]),
    (["bench-step", "--steps", "0"], ["0", "[1, 10000000]"]),
    (["study", "nope"], ["'nope'", "sweep"]),
    (["bench", "--rate", "0"], ["0", "[100, 20000] Hz"]),
    (["bench", "--duration", "-5"], ["-5", "[1, 3600] s"]),
    (["bench", "--domain", "300"], ["300", "[0, 232]"]),
    (["demo", "--duration", "-3"], ["-3", "[0.5, 600] s"]),
    (["demo", "--rt-priority", "100"], ["100", "[0, 99]"]),
    (["demo", "--timing", "fast"], ["'fast'", "lockstep"]),
    (["param", "get", "/controller", "mode", "--timeout", "nan"], ["'nan'", "(0, 600] s"]),
    (["echo", "gap", "--every", "0"], ["0", "[1, 1000000]"]),
    (["echo", "nope", "--timeout", "1"], ["'nope'", "coil_current"]),
    (["record", "--out", "x", "--depth", "0"], ["0", "[1, 1000000]"]),
    (["monitor", "--period", "0"], ["0", "[0.01, 60] s"]),
    (["up", "--plant-params", "/nonexistent.yaml"], ["/nonexistent.yaml", "does not exist"]),
]


@pytest.mark.parametrize("args,names", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_arguments_refused_up_front(args, names, tmp_path):
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "gimc_ros.cli", *args], cwd=tmp_path, capture_output=True,
                       text=True, timeout=120, env={"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": "231",
                                                    "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    assert r.returncode == 2, (r.returncode, r.stdout[-1000:], r.stderr[-1000:])
    for n in names:
        assert n in r.stderr, (n, r.stderr)
    assert not list(tmp_path.glob("out*")), "a refused command wrote output"
    assert time.monotonic() - t0 < 60  # refused before anything started (no node, no run)
