"""The executor interface: same results, same order, whichever runs them."""

import math
import os
import signal
import sys

import pandas as pd
import pytest

from photoforce import packing, synth
from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.errors import InputError, WorkerError
from photoforce.executor import (
    DaskExecutor,
    ProcessExecutor,
    SerialExecutor,
    make_executor,
)
from photoforce.solve import solve_frame, solve_options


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
        seen = []
        items = [0.1 * k for k in range(11)]
        chunked = DaskExecutor(client, chunksize=3)
        assert chunked.map(_work, items, progress=seen.append) == SerialExecutor().map(_work,
                                                                                       items)
        assert sorted(seen) == [2, 3, 3, 3] and chunked.map(_work, []) == []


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


def test_chunks_keep_order_and_report_every_item():
    items = list(range(53))
    seen = []
    with ProcessExecutor(2) as pool:  # default chunks: 53 // 32 = 1 item each
        assert pool.map(_work, items, progress=seen.append) == SerialExecutor().map(_work, items)
    assert sum(seen) == len(items)


@pytest.fixture(scope="module")
def small_frame():
    """A 14-grain walled frictional frame through the realistic camera, and its scene."""
    pack = packing.jammed_packing(14, 1e-3, friction=0.5, walls=True, seed=2)
    grains, contacts, info = packing.packing_to_scene(
        pack, radius_px_small=16, meters_per_pixel=1e-4, fringe_value=200.0, mean_fringes=1.0)
    camera = Camera()
    scene = Scene(meters_per_pixel=1e-4, fringe_value=200.0, friction=0.5,
                  blur_px=camera.blur_px, size_classes=(SizeClass("s", 16.0),))
    frame = synth.render_frame(grains, contacts, scene, (info["height_px"], info["width_px"]),
                               camera=camera, seed=4, walls_px=info["walls_px"])
    geometry = frame.contacts.drop(columns=["f_n", "f_t"])
    return frame.fringe / camera.full_scale, frame.grains, geometry, scene


def _solve_on(frame, executor):
    image, grains, geometry, scene = frame
    # levels calibrated on the frame, no radius-offset grid: the test's time is the fits'
    return solve_frame(image, grains, geometry, scene, executor=executor,
                       options=solve_options(scene, radius_range=0.0))


def test_a_frame_solves_identically_on_every_executor(small_frame):
    serial_grains, serial_contacts = _solve_on(small_frame, "serial")
    assert serial_contacts["solved"].any()
    runs = []
    with ProcessExecutor(2, chunksize=3) as pool:
        runs.append(_solve_on(small_frame, pool))
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        pass
    else:  # two worker processes, as a real cluster
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster, Client(cluster) as client:
            runs.append(_solve_on(small_frame, DaskExecutor(client, chunksize=2)))
    for grains, contacts in runs:
        pd.testing.assert_frame_equal(grains, serial_grains, check_exact=True)
        pd.testing.assert_frame_equal(contacts, serial_contacts, check_exact=True)
