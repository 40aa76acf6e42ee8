"""Run the independent cells of a study in parallel: in process, on a pool of local processes
or on a Dask cluster, with the same results whatever the backend.

    map_cells(fn, cells, backend)  ==  [fn(c) for c in cells]   (same order, same values)

``fn`` must be a module-level function (pickled by reference: workers import it, so a Dask
worker needs the same gimc_ros installed) and each cell carries everything its run depends on,
its seed included: no state is shared between cells, so neither the backend, the number of
workers nor the chunking (cells are sent in chunks to keep the per-task overhead small) changes
a single float. A :class:`Backend` says where cells run:

* ``Backend()``: a process pool on all local cores (the default of every study);
* ``Backend(workers=1)`` (:data:`SERIAL`): in this process, one cell after the other;
* ``Backend(scheduler="tcp://host:8786")``: the workers of a running Dask scheduler
  (``dask scheduler`` on one host, ``dask worker tcp://host:8786`` on each; docs/scaling.md);
* ``Backend(workers=n, scheduler="local-dask")``: a throw-away Dask ``LocalCluster`` of n
  single-threaded worker processes on this host (the Dask path without a cluster).

Dask (``dask[distributed]``, the ``cluster`` extra) is imported only when a scheduler is given.
A progress bar (cells done / total, cells per second) goes to stderr when it is a terminal, or
when ``Backend(progress=True)``.
"""
from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import sys
import time
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from urllib.parse import urlsplit

LOCAL_DASK = "local-dask"  #: ``scheduler`` value: a LocalCluster of ``workers`` processes, for this run
SCHEMES = ("tcp", "tls")  #: Dask comm protocols accepted in a scheduler address
DASK_MISSING = "--scheduler needs dask[distributed]: pip install 'gimc_ros[cluster]'"
CHUNKS_PER_WORKER = 8  #: automatic chunking: about this many chunks per worker (load balance)


class BackendError(RuntimeError):
    """The backend cannot run: Dask missing, scheduler unreachable."""


def local_cores() -> int:
    """Cores this process may run on (its CPU affinity; os.cpu_count() where unknown)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def check_scheduler(text: str) -> str:
    """``text`` if it is :data:`LOCAL_DASK` or a Dask address ``tcp://host:port`` (or
    ``tls://``); else ValueError naming it."""
    if text == LOCAL_DASK:
        return text
    what = f"a Dask scheduler address {'://host:port or '.join(SCHEMES)}://host:port, or {LOCAL_DASK!r}"
    try:
        u = urlsplit(text)
        port = u.port
    except ValueError:
        raise ValueError(f"{text!r} is not {what}") from None
    if u.scheme not in SCHEMES or not u.hostname or port is None or not 0 < port < 65536 or u.path not in ("", "/"):
        raise ValueError(f"{text!r} is not {what}")
    return text


def dask_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("distributed") is not None


@dataclass(frozen=True)
class Backend:
    """Where the cells of a study run (see the module docstring)."""

    workers: int | None = None  #: local processes (None: all local cores; 1: serial, in process)
    scheduler: str | None = None  #: None: local; a Dask address; or :data:`LOCAL_DASK`
    progress: bool | None = None  #: progress bar on stderr (None: when stderr is a terminal)
    chunksize: int | None = None  #: cells per task (None: about CHUNKS_PER_WORKER chunks per worker)
    connect_timeout_s: float = 30.0  #: time to reach a Dask scheduler
    timeout_s: float | None = None  #: wall time allowed for one map (None: no limit); TimeoutError after it

    def __post_init__(self):
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"workers must be >= 1, not {self.workers}")
        if self.scheduler is not None:
            check_scheduler(self.scheduler)

    @property
    def n_workers(self) -> int:
        return self.workers or local_cores()

    def describe(self) -> str:
        if self.scheduler == LOCAL_DASK:
            return f"Dask LocalCluster of {self.n_workers} processes"
        if self.scheduler:
            return f"Dask scheduler {self.scheduler}"
        return "serial, in process" if self.n_workers == 1 else f"{self.n_workers} local processes"


SERIAL = Backend(workers=1)


def map_cells(fn, cells, backend: Backend | None = None, label: str = "cells") -> list:
    """``[fn(c) for c in cells]`` on ``backend`` (default: a pool on all local cores)."""
    cells = list(cells)
    backend = backend or Backend()
    if not cells:
        return []
    bar = Progress(len(cells), label, backend.progress)
    try:
        if backend.scheduler:
            return _map_dask(fn, cells, backend, bar)
        if backend.n_workers == 1 or len(cells) == 1:
            out = []
            for c in cells:
                out.append(fn(c))
                bar.update(1)
            return out
        return _map_pool(fn, cells, backend, bar)
    finally:
        bar.close()


def _run_chunk(fn, chunk: list) -> list:
    return [fn(c) for c in chunk]


def _chunks(cells: list, workers: int, chunksize: int | None) -> list[list]:
    size = chunksize or max(1, len(cells) // (CHUNKS_PER_WORKER * workers))
    return [cells[i:i + size] for i in range(0, len(cells), size)]


def _map_pool(fn, cells: list, backend: Backend, bar: Progress) -> list:
    chunks = _chunks(cells, backend.n_workers, backend.chunksize)
    # forkserver, not fork: a fork of a process with threads (rclpy's, Fast DDS's) can inherit a
    # held lock and hang for ever (seen once: a CI run's pytest never exited)
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["numpy", "scipy.signal", "control"])  # imported once, in the server
    ex = ProcessPoolExecutor(max_workers=min(backend.n_workers, len(chunks)), mp_context=ctx)
    ok = False
    try:
        futs = {ex.submit(_run_chunk, fn, ch): i for i, ch in enumerate(chunks)}
        done: list = [None] * len(chunks)
        for f in as_completed(futs, timeout=backend.timeout_s):
            i = futs[f]
            done[i] = f.result()
            bar.update(len(chunks[i]))
        ok = True
    finally:
        if not ok:  # a cell failed or the time is up: do not wait for the running ones
            _terminate(ex)
        ex.shutdown(wait=ok, cancel_futures=not ok)
    return [r for part in done for r in part]


def _terminate(ex: ProcessPoolExecutor) -> None:
    if hasattr(ex, "terminate_workers"):  # Python >= 3.14
        ex.terminate_workers()
        return
    for p in list((getattr(ex, "_processes", None) or {}).values()):
        p.kill()  # SIGKILL: a worker stuck in C never runs a Python SIGTERM handler


@contextmanager
def session(backend: Backend | None = None):
    """``backend`` for several :func:`map_cells` calls: with :data:`LOCAL_DASK`, one
    LocalCluster for all of them (its address in the yielded Backend), closed at the end."""
    backend = backend or Backend()
    if backend.scheduler != LOCAL_DASK:
        yield backend
        return
    cluster = _local_cluster(backend.n_workers)
    try:
        yield dataclasses.replace(backend, scheduler=cluster.scheduler_address)
    finally:
        cluster.close()


def _local_cluster(n_workers: int):
    try:
        import distributed
    except ImportError:
        raise BackendError(DASK_MISSING) from None
    return distributed.LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None)


def _dask_client(backend: Backend):
    """(client, cluster or None) for ``backend.scheduler``."""
    try:
        import distributed
    except ImportError:
        raise BackendError(DASK_MISSING) from None
    if backend.scheduler == LOCAL_DASK:
        cluster = _local_cluster(backend.n_workers)
        try:
            return distributed.Client(cluster, timeout=backend.connect_timeout_s), cluster
        except BaseException:
            cluster.close()
            raise
    try:
        return distributed.Client(backend.scheduler, timeout=backend.connect_timeout_s), None
    except (OSError, TimeoutError) as e:
        raise BackendError(f"cannot reach the Dask scheduler {backend.scheduler}: {e}") from e


def _map_dask(fn, cells: list, backend: Backend, bar: Progress) -> list:
    client, cluster = _dask_client(backend)  # first: BackendError if Dask is missing
    import distributed

    try:
        workers = max(1, sum(client.nthreads().values()))
        chunks = _chunks(cells, workers, backend.chunksize)
        tag = uuid.uuid4().hex[:8]
        futs = [client.submit(_run_chunk, fn, ch, key=f"{getattr(fn, '__name__', 'cell')}-{tag}-{i}", pure=False)
                for i, ch in enumerate(chunks)]
        size = {f.key: len(ch) for f, ch in zip(futs, chunks)}
        try:
            for f in distributed.as_completed(futs, timeout=backend.timeout_s):
                if f.status == "error":
                    f.result()  # raises the cell's exception here
                bar.update(size[f.key])
            done = client.gather(futs)
        except BaseException:
            client.cancel(futs)
            raise
        return [r for part in done for r in part]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


class Progress:
    """``label: done/total cells, x cells/s, elapsed`` on one line of stderr (when enabled)."""

    def __init__(self, total: int, label: str = "cells", enabled: bool | None = None, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = enabled if enabled is not None else _isatty(self.stream)
        self.total, self.label, self.done = total, label, 0
        self.t0 = self.shown = time.monotonic()
        if self.enabled:
            self._show()

    def update(self, n: int) -> None:
        self.done += n
        now = time.monotonic()
        if self.enabled and now - self.shown >= 0.2 and self.done < self.total:  # the last one: close()
            self.shown = now
            self._show()

    def _show(self) -> None:
        dt = time.monotonic() - self.t0
        rate = self.done / dt if dt > 0 else 0.0
        width = 24
        fill = math.floor(width * self.done / self.total) if self.total else width
        self.stream.write(f"\r{self.label}: [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} cells, "
                          f"{rate:.2f} cells/s, {dt:.0f} s ")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self._show()
            self.stream.write("\n")
            self.stream.flush()
            self.enabled = False


def _isatty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
