"""The executor interface: same results, same order, whichever runs them."""

import math

import pytest

from photoforce.executor import (
    DaskExecutor,
    ProcessExecutor,
    SerialExecutor,
    make_executor,
)


def _work(x):
    return math.sin(x) * x**0.5, x


def test_serial_and_processes_agree_exactly_and_keep_order():
    items = [0.1 * k for k in range(37)]
    serial = SerialExecutor().map(_work, items)
    with ProcessExecutor(2, chunksize=5) as pool:
        parallel = pool.map(_work, items)
        assert pool.map(_work, []) == []
    assert parallel == serial
    assert [x for _, x in parallel] == items


def test_make_executor_names():
    assert isinstance(make_executor(None), SerialExecutor)
    assert isinstance(make_executor("serial"), SerialExecutor)
    pool = make_executor("processes:3")
    assert isinstance(pool, ProcessExecutor) and pool.workers == 3
    same = SerialExecutor()
    assert make_executor(same) is same
    with pytest.raises(ValueError, match="unknown executor"):
        make_executor("threads")


def test_dask_executor_needs_distributed_or_runs():
    try:
        import distributed  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="photoforce\\[distributed\\]"):
            DaskExecutor()
        return
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, processes=False) as cluster, Client(cluster) as client:
        executor = DaskExecutor(client)
        assert executor.map(_work, [1.0, 2.0]) == [_work(1.0), _work(2.0)]
