"""One executor interface for per-item work: serial, local processes, or dask.distributed.

Every executor has ``map(fn, items, progress=None) -> list`` that returns
``[fn(x) for x in items]`` in input order, calling ``progress(n)`` as n more items
are done (for a progress bar; it never changes the results). ``fn`` must be a
module-level (picklable) function and must not depend on global random state, so
that results are bit-identical whichever executor runs them (DESIGN.md §7). The
solver maps over grains, the pipeline over frames. Use :func:`make_executor` to
build one from a name such as ``"serial"``, ``"processes"``, ``"processes:4"`` or
``"dask://scheduler:8786"``.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from functools import partial

from photoforce.errors import InputError, WorkerError


def _chunk_size(n_items: int, workers: int) -> int:
    """Items per chunk: about :data:`CHUNKS_PER_WORKER` chunks for each worker, at least 1."""
    return max(1, n_items // (CHUNKS_PER_WORKER * max(workers, 1)))


def _run_chunk(fn: Callable, chunk: list) -> list:
    """``[fn(x) for x in chunk]``: one task of a chunked map."""
    return [fn(x) for x in chunk]


def _reporting(results: Iterable, progress: Callable[[int], None] | None) -> Iterable:
    """The results as they come, calling ``progress(1)`` after each."""
    for result in results:
        yield result
        if progress is not None:
            progress(1)


class Executor:
    """Runs ``fn`` over items; subclasses decide where. Use as a context manager to free workers."""

    name = "base"

    def map(self, fn: Callable, items: Iterable, progress: Callable[[int], None] | None = None
            ) -> list:
        raise NotImplementedError

    def close(self) -> None:
        """Release workers (no-op for the serial executor)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SerialExecutor(Executor):
    """Runs everything in this process, in order."""

    name = "serial"

    def map(self, fn, items, progress=None):
        return list(_reporting(map(fn, items), progress))


def available_cpus() -> int:
    """CPUs this process may use (its affinity mask on Linux; all CPUs elsewhere)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _die_with_parent() -> None:
    """Worker initializer: on Linux, ask the kernel to end this worker when its parent dies.

    Without it a killed run leaves its workers behind, still holding memory.
    """
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


DASK_CONNECT_TIMEOUT_S = 10.0  # s: a scheduler that does not answer by then is not there
# Chunks per worker of a map: enough that the last ones even out the workers' loads (one
# chunk's time is what a worker may idle at the end: 1228 grains on 2 workers make chunks
# of 38 grains, ~1 s), few enough that sending them costs little.
CHUNKS_PER_WORKER = 16
PR_SET_PDEATHSIG = 1  # prctl option (linux/prctl.h): signal sent when the parent dies


class ProcessExecutor(Executor):
    """A pool of local worker processes (``concurrent.futures``); pool started on first use.

    ``workers``: number of processes (default: the CPUs this process may use; at
    least 1); ``chunksize``: items sent to a worker at a time (default: about
    :data:`CHUNKS_PER_WORKER` chunks per worker). Workers end with the parent process
    (Linux). A worker that dies (killed, out of memory) is a
    :class:`~photoforce.errors.WorkerError`; the pool is restarted on the next call.
    """

    name = "processes"

    def __init__(self, workers: int | None = None, chunksize: int | None = None):
        if workers is not None and int(workers) < 1:
            raise InputError(f"processes:N needs N >= 1 worker, got {workers!r}")
        self.workers = int(workers) if workers is not None else available_cpus()
        self.chunksize = chunksize
        self._pool: ProcessPoolExecutor | None = None

    def map(self, fn, items, progress=None):
        items = list(items)
        if not items:
            return []
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.workers,
                                             initializer=_die_with_parent)
        chunk = self.chunksize or _chunk_size(len(items), self.workers)
        try:
            return list(_reporting(self._pool.map(fn, items, chunksize=chunk), progress))
        except BrokenProcessPool:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
            raise WorkerError("a worker process died (killed, or out of memory); "
                              "the pool is restarted for the next frame") from None

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


class DaskExecutor(Executor):
    """A dask.distributed cluster: ``client`` (a ``distributed.Client``) or its ``address``.

    Items go to the cluster in chunks (``chunksize`` items a task; default: about
    :data:`CHUNKS_PER_WORKER` chunks per worker thread), so that the scheduler's cost
    per task (about a millisecond) is paid per chunk, not per grain; ``progress`` is
    called as each chunk finishes. Needs the optional ``distributed`` extra (``pip
    install photoforce[distributed]``); without it, or with a scheduler that does not
    answer within ``DASK_CONNECT_TIMEOUT_S``, a one-line
    :class:`~photoforce.errors.InputError`.
    """

    name = "dask"

    def __init__(self, client=None, address: str | None = None, chunksize: int | None = None):
        try:
            from distributed import Client
        except ImportError:
            raise InputError(
                "the dask executor needs dask.distributed: pip install 'photoforce[distributed]'"
            ) from None
        self._own = client is None
        if client is None:
            try:
                client = Client(address, timeout=DASK_CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError) as exc:
                raise InputError(f"dask scheduler {address}: cannot connect within "
                                 f"{DASK_CONNECT_TIMEOUT_S:g} s ({exc})") from None
        self.client = client
        self.chunksize = chunksize

    def map(self, fn, items, progress=None):
        from distributed import as_completed

        items = list(items)
        if not items:
            return []
        size = self.chunksize or _chunk_size(len(items), sum(self.client.nthreads().values()))
        chunks = [items[k:k + size] for k in range(0, len(items), size)]
        futures = self.client.map(partial(_run_chunk, fn), chunks, pure=False)
        position = {future.key: k for k, future in enumerate(futures)}
        results: list = [None] * len(futures)
        for future in as_completed(futures):
            results[position[future.key]] = future.result()
            if progress is not None:
                progress(len(results[position[future.key]]))
        return [result for chunk in results for result in chunk]

    def close(self):
        if self._own:
            self.client.close()


def make_executor(spec: str | Executor | None = None) -> Executor:
    """An executor from a name: None/"serial", "processes[:N]", "dask[://address]", or one as is."""
    if isinstance(spec, Executor):
        return spec
    if spec is None or spec == "serial":
        return SerialExecutor()
    if spec == "processes" or spec.startswith("processes:"):
        _, _, n = spec.partition(":")
        if n and not n.isdigit():
            raise InputError(f"executor {spec!r}: N in processes:N must be a whole number")
        return ProcessExecutor(int(n) if n else None)
    if spec == "dask" or spec.startswith("dask://"):
        address = spec[len("dask://"):] or None
        return DaskExecutor(address=address)
    raise InputError(
        f"unknown executor {spec!r}: use 'serial', 'processes[:N]' or 'dask[://address]'"
    )
