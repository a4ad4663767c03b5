"""Killed at any point, a run resumes to outputs identical to an uninterrupted run's.

A forked child runs :func:`run_folder` and is SIGKILLed after a delay; 20 delays
spread over the whole run (so every write of it is a kill point of some trial).
The resumed run must then give the same summary numbers and tables.
"""

import multiprocessing
import os
import shutil
import signal
import sys
import time

import numpy as np
import pandas as pd
import pytest

from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.packing import jammed_packing, packing_to_scene
from photoforce.pipeline import read_run, run_folder
from photoforce.synth import render_frame, write_frame

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="needs fork and SIGKILL")

SCENE = Scene(
    meters_per_pixel=1e-4, fringe_value=200.0, friction=0.0, walls=True, blur_px=0.7,
    size_classes=(SizeClass("small", 16.0), SizeClass("large", 19.2)), expected_grains=12,
    preset="fast", radius_fit_px=0.0,  # this test is about the files, not the fits: be quick
)
KILLS = 20
NUMBERS = ["n_grains", "n_contacts", "n_stress", "solved_share", "gamma", "tau"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("frames")
    packing = jammed_packing(12, 1e-3, size_ratio=1.2, large_fraction=0.2, walls=True, seed=2)
    grains, contacts, info = packing_to_scene(
        packing, radius_px_small=16.0, meters_per_pixel=SCENE.meters_per_pixel,
        fringe_value=SCENE.fringe_value, mean_fringes=1.5)
    for k in (1, 2):
        frame = render_frame(grains, contacts, SCENE, (info["height_px"], info["width_px"]),
                             Camera(), seed=k, walls_px=info["walls_px"])
        write_frame(frame, folder, f"f_{k}", SCENE)
    shutil.rmtree(folder / "truth")
    return folder


def _outputs(out):
    summary = pd.read_csv(out / "summary.csv")
    tables = {p.name: pd.read_csv(p) for p in sorted((out / "tables").glob("*.csv"))}
    return summary, tables, read_run(out)


def _child(folder, out):
    run_folder(folder, out, SCENE)
    os._exit(0)


def test_killed_anywhere_a_rerun_gives_the_uninterrupted_outputs(folder, tmp_path):
    start = time.perf_counter()
    run_folder(folder, tmp_path / "whole", SCENE, strict=True)
    duration = time.perf_counter() - start
    print(f"uninterrupted run {duration:.2f} s")
    summary, tables, stores = _outputs(tmp_path / "whole")
    fork = multiprocessing.get_context("fork")
    for trial in range(KILLS):
        out = tmp_path / f"killed_{trial}"
        child = fork.Process(target=_child, args=(folder, out))
        child.start()
        child.join(timeout=duration * (trial + 0.5) / KILLS)
        if child.is_alive():
            os.kill(child.pid, signal.SIGKILL)
        child.join()
        again = run_folder(folder, out, SCENE, strict=True)
        assert list(again["status"]) == ["ok"] * 2, trial
        assert np.allclose(again[NUMBERS].to_numpy(float), summary[NUMBERS].to_numpy(float),
                           rtol=1e-12), trial
        got_summary, got_tables, got_stores = _outputs(out)
        assert list(got_tables) == list(tables), trial
        for name, table in tables.items():
            pd.testing.assert_frame_equal(got_tables[name], table, rtol=1e-12, obj=name)
        for (g, c), (g0, c0) in zip(got_stores, stores, strict=True):
            pd.testing.assert_frame_equal(g, g0, rtol=1e-12)
            pd.testing.assert_frame_equal(c, c0, rtol=1e-12)
        assert not list(out.rglob("*.part")), trial
