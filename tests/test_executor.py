"""The executor interface: same results, same order, whichever runs them."""

import math
import os
import signal
import sys

import pytest

from photoforce.errors import InputError, WorkerError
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
    with pytest.raises(InputError, match="unknown executor"):
        make_executor("threads")
    with pytest.raises(InputError, match="N >= 1"):
        make_executor("processes:0")  # not "all cores"
    with pytest.raises(InputError, match="whole number"):
        make_executor("processes:two")


def test_dask_executor_needs_distributed_or_runs():
    try:
        import distributed  # noqa: F401
    except ImportError:
        with pytest.raises(InputError, match="photoforce\\[distributed\\]"):
            DaskExecutor()
        return
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, processes=False) as cluster, Client(cluster) as client:
        executor = DaskExecutor(client)
        assert executor.map(_work, [1.0, 2.0]) == [_work(1.0), _work(2.0)]


def _die(x):
    if x == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    return x


def test_a_killed_worker_is_one_error_and_the_pool_comes_back():
    with ProcessExecutor(2, chunksize=1) as pool:
        with pytest.raises(WorkerError, match="worker process died"):
            pool.map(_die, range(6))
        assert pool.map(_work, [1.0, 4.0]) == SerialExecutor().map(_work, [1.0, 4.0])


def _parent_death_signal(_):
    import ctypes

    value = ctypes.c_int()
    ctypes.CDLL(None).prctl(2, ctypes.byref(value))  # PR_GET_PDEATHSIG
    return value.value


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux only")
def test_workers_end_with_their_parent():
    with ProcessExecutor(1) as pool:
        assert pool.map(_parent_death_signal, [0]) == [signal.SIGTERM]
