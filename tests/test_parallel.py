"""The studies give the same results, to the last bit, whatever runs their cells: this process,
a pool of local processes, or a Dask cluster (issue 13 item 8, docs/scaling.md); and ``gimc
study`` refuses a bad --workers or --scheduler up front (exit 2, naming the value).

The Dask cluster is a LocalCluster of 2 single-threaded worker processes on this host (no ROS,
no DDS). Every wait is bounded: the maps by ``Backend.timeout_s``, the module by a faulthandler
watchdog that ends the run rather than let it hang."""
from __future__ import annotations

import faulthandler
import io
import json
import math
import socket

import pytest

from gimc_ros.cli.main import main
from gimc_ros.control.design import GimcDesign, load_threshold
from gimc_ros.experiments import parallel
from gimc_ros.experiments.calibration import k0_latency_rows
from gimc_ros.experiments.detection import _stall_run
from gimc_ros.experiments.parallel import SERIAL, Backend, BackendError, Progress, check_scheduler, map_cells
from gimc_ros.experiments.studies import calibration_study
from gimc_ros.experiments.sweep import sweep_study

MAP_TIMEOUT_S = 180.0  #: one map on 2 busy cores takes a few seconds
WATCHDOG_S = 900.0  #: the whole module, as a last resort


@pytest.fixture(scope="module")
def design():
    return GimcDesign.build()


@pytest.fixture(scope="module")
def dask_address():
    distributed = pytest.importorskip("distributed")
    faulthandler.dump_traceback_later(WATCHDOG_S, exit=True)
    cluster = None
    try:
        cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
        yield cluster.scheduler_address
    finally:
        if cluster is not None:
            cluster.close(timeout=60)
        faulthandler.cancel_dump_traceback_later()


def _results(design, backend) -> str:
    """A reduced sweep, the calibration study on 3 seeds, host-stall runs and K0's latency rows,
    as JSON (floats printed exactly: equal strings = equal bits)."""
    thr = load_threshold()
    stall_jobs = [(design, thr, mode, dur, 1.0, seed, hold, fault, "end")
                  for mode in ("skip", "backlog") for dur, seed, hold, fault in
                  ((0.01, 1, None, None), (0.02, 2, 0.1, None), (0.01, 1, 0.05, "delay 1.5 ms"), (0.005, 2, 0.0, "Table II"))]
    res = {"sweep": sweep_study(design, thr, delays_s=(0.0, 1.5e-3, 3e-3), masses_kg=(0.15, 0.357), backend=backend),
           "calibration": calibration_study(design, thr, seeds=range(1, 4), backend=backend),
           "stall": map_cells(_stall_run, stall_jobs, backend),
           "k0_latency": k0_latency_rows(design, (0.0, 0.5e-3, 1e-3), backend=backend)}
    return json.dumps(res, sort_keys=True)


@pytest.fixture(scope="module")
def serial(design):
    return _results(design, SERIAL)


def test_local_pool_gives_the_serial_results_bit_for_bit(design, serial):
    assert _results(design, Backend(workers=2, timeout_s=MAP_TIMEOUT_S)) == serial
    # the sweep's cells are what the results say they are (not an empty grid)
    assert json.loads(serial)["sweep"]["survives"]["K"] == [[True] * 3, [True] * 3]


def test_dask_cluster_gives_the_serial_results_bit_for_bit(design, serial, dask_address):
    assert _results(design, Backend(scheduler=dask_address, timeout_s=MAP_TIMEOUT_S)) == serial


@pytest.mark.parametrize("chunksize", [1, 4, 64])
def test_order_kept_whatever_the_chunking(chunksize, dask_address):
    want = [math.factorial(i) for i in range(40)]
    for b in (SERIAL, Backend(workers=2, chunksize=chunksize, timeout_s=MAP_TIMEOUT_S),
              Backend(scheduler=dask_address, chunksize=chunksize, timeout_s=MAP_TIMEOUT_S)):
        assert map_cells(math.factorial, range(40), b) == want, b.describe()
    assert map_cells(math.factorial, [], Backend(workers=2)) == []


def test_a_failing_cell_raises_on_every_backend(dask_address):
    for b in (SERIAL, Backend(workers=2, timeout_s=MAP_TIMEOUT_S), Backend(scheduler=dask_address, timeout_s=MAP_TIMEOUT_S)):
        with pytest.raises(ValueError, match="math domain error"):
            map_cells(math.sqrt, [1.0, 4.0, -1.0, 9.0], b)


def test_a_map_past_its_timeout_raises_and_does_not_wait():
    import time

    t0 = time.monotonic()
    with pytest.raises(TimeoutError):
        map_cells(time.sleep, [30.0, 30.0], Backend(workers=2, chunksize=1, timeout_s=0.5))
    assert time.monotonic() - t0 < 15


def test_scheduler_addresses():
    for ok in ("tcp://127.0.0.1:8786", "tls://sched.example.org:8786", "tcp://[::1]:8786", "local-dask"):
        assert check_scheduler(ok) == ok
    for bad in ("foo", "127.0.0.1:8786", "tcp://host", "http://host:8786", "tcp://:8786", "tcp://h:0",
                "tcp://h:99999", "tcp://h:port", "tcp://h:8786/x", ""):
        with pytest.raises(ValueError, match="is not a Dask scheduler address"):
            check_scheduler(bad)
    with pytest.raises(ValueError):
        Backend(workers=0)


def test_unreachable_scheduler_is_a_clear_error():
    pytest.importorskip("distributed")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(BackendError, match=f"cannot reach the Dask scheduler tcp://127.0.0.1:{port}"):
        map_cells(math.factorial, [1, 2], Backend(scheduler=f"tcp://127.0.0.1:{port}", connect_timeout_s=2))


def test_without_dask_the_scheduler_says_what_to_install(monkeypatch, capsys):
    monkeypatch.setitem(__import__("sys").modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(BackendError, match=r"pip install 'gimc_ros\[cluster\]'"):
        map_cells(math.factorial, [1, 2], Backend(scheduler="tcp://127.0.0.1:8786"))
    monkeypatch.setattr(parallel, "dask_available", lambda: False)
    with pytest.raises(SystemExit) as e:
        main(["study", "sweep", "--scheduler", "tcp://127.0.0.1:8786"])
    assert e.value.code == 2 and "--scheduler needs dask[distributed]" in capsys.readouterr().err


def test_progress_bar_only_when_asked_or_on_a_terminal():
    quiet = io.StringIO()
    p = Progress(3, "sweep", stream=quiet)  # not a TTY: silent by default
    p.update(3)
    p.close()
    assert quiet.getvalue() == ""
    loud = io.StringIO()
    p = Progress(3, "sweep", enabled=True, stream=loud)
    p.update(1)
    p.update(2)
    p.close()
    text = loud.getvalue()
    assert "sweep:" in text and "3/3 cells" in text and "cells/s" in text and text.endswith("\n")


@pytest.mark.parametrize("args,names", [
    (["--workers", "0"], ["0", "[1, 1024]"]),
    (["--workers", "2000"], ["2000", "[1, 1024]"]),
    (["--workers", "two"], ["'two'", "[1, 1024]"]),
    (["--scheduler", "localhost:8786"], ["'localhost:8786'", "tcp://host:port"]),
    (["--scheduler", "tcp://host:123456"], ["'tcp://host:123456'", "tcp://host:port"]),
])
def test_study_cli_refuses_bad_backends(args, names, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["study", "sweep", "--out", str(tmp_path), *args])
    err = capsys.readouterr().err
    assert e.value.code == 2
    for n in names:
        assert n in err, err
    assert not any(tmp_path.iterdir())  # refused before anything ran


def test_study_cli_same_files_on_the_pool_and_on_dask(tmp_path, dask_address, capsys):
    a, b = tmp_path / "pool", tmp_path / "dask"
    assert main(["study", "calibration", "--out", str(a), "--workers", "2"]) == 0
    assert main(["study", "calibration", "--out", str(b), "--scheduler", dask_address, "--no-progress"]) == 0
    assert (a / "calibration.json").read_text() == (b / "calibration.json").read_text()
    assert (a / "calibration.md").read_text() == (b / "calibration.md").read_text()
    out = capsys.readouterr().out
    assert "(2 local processes)" in out and f"(Dask scheduler {dask_address})" in out
