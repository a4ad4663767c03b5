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
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor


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


class ProcessExecutor(Executor):
    """A pool of local worker processes (``concurrent.futures``); pool started on first use.

    ``workers``: number of processes (default: the CPUs this process may use);
    ``chunksize``: items sent to a worker at a time (default: about 4 chunks per worker).
    """

    name = "processes"

    def __init__(self, workers: int | None = None, chunksize: int | None = None):
        self.workers = int(workers or len(os.sched_getaffinity(0)))
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers!r}")
        self.chunksize = chunksize
        self._pool: ProcessPoolExecutor | None = None

    def map(self, fn, items, progress=None):
        items = list(items)
        if not items:
            return []
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.workers)
        chunk = self.chunksize or max(1, len(items) // (4 * self.workers))
        return list(_reporting(self._pool.map(fn, items, chunksize=chunk), progress))

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


class DaskExecutor(Executor):
    """A dask.distributed cluster: ``client`` (a ``distributed.Client``) or its ``address``.

    Needs the optional ``distributed`` extra (``pip install photoforce[distributed]``).
    """

    name = "dask"

    def __init__(self, client=None, address: str | None = None):
        try:
            from distributed import Client
        except ImportError as exc:
            raise ImportError(
                "the dask executor needs dask.distributed: pip install 'photoforce[distributed]'"
            ) from exc
        self._own = client is None
        self.client = client if client is not None else Client(address)

    def map(self, fn, items, progress=None):
        items = list(items)
        futures = self.client.map(fn, items, pure=False)
        results = self.client.gather(futures)
        if progress is not None:
            progress(len(results))
        return results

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
        return ProcessExecutor(int(n) if n else None)
    if spec == "dask" or spec.startswith("dask://"):
        address = spec[len("dask://"):] or None
        return DaskExecutor(address=address)
    raise ValueError(
        f"unknown executor {spec!r}: use 'serial', 'processes[:N]' or 'dask[://address]'"
    )
