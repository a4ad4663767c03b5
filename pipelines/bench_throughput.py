"""Benchmark: frames per minute through run_folder per executor, and peak memory against frames.

    python pipelines/bench_throughput.py [--frames 6] [--grains 120] [--repeats 2]
                                         [--rss-frames 10,50,200] [--rss-grains 30]
                                         [--out out/bench_throughput.json]

Renders a small biax run as ``pipelines/make_sample_data.py`` does (one walled
frictional packing of ``--grains`` bidisperse disks, sheared a small step between
frames, realistic 8-bit camera) and reduces that one folder with
:func:`photoforce.pipeline.run_folder` through each executor, in one run: serial,
``processes:2``, and a dask.distributed ``LocalCluster`` of 2 single-threaded worker
processes (without the ``distributed`` extra a line says it is skipped). Each pass
runs the executors in turn, the next pass in the reverse order (the machine's speed
drifts); frames per minute is the best pass's wall clock, the cluster's start-up
timed apart. Every executor's forces and errors must equal the serial ones bit for
bit (``identical``). Then, for each count of ``--rss-frames``, a folder of that many
frames (copies of a few rendered frames of ``--rss-grains`` disks) is reduced with
``processes:2`` in a fresh interpreter, which reports its own peak resident memory
and its largest worker's (``resource.getrusage``, KiB → MiB): flat in the number of
frames means that nothing accumulates per frame.
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from photoforce import io
from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.executor import DaskExecutor, make_executor
from photoforce.packing import jammed_packing, packing_to_scene, shear_packing
from photoforce.pipeline import run_folder
from photoforce.store import read_store
from photoforce.synth import render_frame, write_frame

RADIUS_PX = 30.0  # small disks (px), large 1.2× (as sample_data)
SHEAR_STEP = 5e-4  # pure-shear strain between frames
CAMERA = Camera(background=0.04, gain=0.9, blur_px=0.7, photons=4000.0, read_noise=0.002)
WORKERS = 2  # processes:2 and the LocalCluster's workers
FORCE_COLUMNS = ["f_n", "f_t", "f_n_err", "f_t_err"]
RSS_RUN = """
import json, resource, sys
from photoforce.config import load_scene
from photoforce.executor import make_executor
from photoforce.pipeline import run_folder
folder, out, executor = sys.argv[1:4]
with make_executor(executor) as pool:
    run_folder(folder, out, load_scene(folder + "/scene.toml"), executor=pool, resume=False)
print(json.dumps({"self_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "workers_kib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))
"""


def render_run(folder: Path, n_frames: int, n_grains: int, seed: int = 2024) -> Scene:
    """A biax folder of ``n_frames`` frames of one sheared packing of ``n_grains`` disks."""
    scene = Scene(name="bench-throughput", meters_per_pixel=1e-4, fringe_value=200.0,
                  friction=0.5, walls=True, blur_px=CAMERA.blur_px,
                  size_classes=(SizeClass("small", RADIUS_PX),
                                SizeClass("large", 1.2 * RADIUS_PX)))
    states = [jammed_packing(n_grains, 1e-3, size_ratio=1.2, large_fraction=0.2,
                             friction=scene.friction, walls=True, seed=seed)]
    while len(states) < n_frames:
        states.append(shear_packing(states[-1], SHEAR_STEP))
    scenes = [packing_to_scene(s, radius_px_small=RADIUS_PX,
                               meters_per_pixel=scene.meters_per_pixel,
                               fringe_value=scene.fringe_value, mean_fringes=1.5)
              for s in states]
    shape = (max(s[2]["height_px"] for s in scenes), max(s[2]["width_px"] for s in scenes))
    for k, (grains, contacts, info) in enumerate(scenes, start=1):
        frame = render_frame(grains, contacts, scene, shape, CAMERA, seed=k,
                             walls_px=info["walls_px"])
        write_frame(frame, folder, f"biax_{k:04d}", scene)
    io.atomic_write_text(folder / "scene.toml", scene.to_toml())
    return scene


def forces(out: Path) -> pd.DataFrame:
    """The force and error columns of every frame of a run's output, in frame order."""
    stores = sorted((out / "frames").glob("*.h5"), key=lambda p: io.natural_key(p.name))
    return pd.concat([read_store(p)[0]["contacts"][FORCE_COLUMNS] for p in stores],
                     ignore_index=True)


def timed_run(folder: Path, out: Path, scene: Scene, executor) -> float:
    """Wall seconds of one run_folder over the whole folder (outputs redone)."""
    start = time.perf_counter()
    run_folder(folder, out, scene, executor=executor, resume=False)
    return time.perf_counter() - start


def dask_cluster():
    """A LocalCluster of WORKERS single-threaded processes and its client, or None."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        return None
    cluster = LocalCluster(n_workers=WORKERS, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=logging.ERROR)
    return cluster, Client(cluster)


def throughput(folder: Path, scene: Scene, n_frames: int, repeats: int) -> list[dict]:
    """Frames per minute of each executor over the same folder, passes interleaved."""
    start = time.perf_counter()
    dask = dask_cluster()
    startup = time.perf_counter() - start
    executors = {"serial": make_executor("serial"),
                 f"processes:{WORKERS}": make_executor(f"processes:{WORKERS}")}
    if dask is not None:
        executors[f"dask LocalCluster {WORKERS} workers"] = DaskExecutor(dask[1])
    names = list(executors)
    seconds = {name: [] for name in names}
    try:
        for rep in range(repeats):
            for name in names if rep % 2 == 0 else names[::-1]:
                # a fresh folder a run: forked workers hold the lock of the folder they started in
                out = folder.parent / f"out_{names.index(name)}_{rep}"
                seconds[name].append(timed_run(folder, out, scene, executors[name]))
    finally:
        for executor in executors.values():
            executor.close()
        if dask is not None:
            dask[1].close()
            dask[0].close()
    serial = forces(folder.parent / "out_0_0")
    rows = []
    for k, name in enumerate(names):
        best = min(seconds[name])
        rows.append({"executor": name, "frames": n_frames, "seconds": seconds[name],
                     "best_seconds": best, "frames_per_minute": 60 * n_frames / best,
                     "startup_seconds": startup if name.startswith("dask") else 0.0,
                     "identical": all(forces(folder.parent / f"out_{k}_{rep}").equals(serial)
                                      for rep in range(repeats))})
    if dask is None:
        print("dask LocalCluster skipped: pip install 'photoforce[distributed]'")
    return rows


def peak_memory(template: Path, counts: list[int], tmp: Path) -> list[dict]:
    """Peak RSS (MiB) of run_folder on folders of ``counts`` frames, each in a fresh process.

    Each folder holds copies of the frames of ``template`` (cycled) and its scene.
    """
    frames = sorted(template.glob("biax_*.png"), key=lambda p: io.natural_key(p.name))
    rows = []
    for count in counts:
        folder = tmp / f"rss_{count}"
        folder.mkdir()
        shutil.copy(template / "scene.toml", folder / "scene.toml")
        for k in range(count):
            shutil.copy(frames[k % len(frames)], folder / f"biax_{k + 1:04d}.png")
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", RSS_RUN, str(folder), str(tmp / "rss_out"),
                               f"processes:{WORKERS}"], capture_output=True, text=True,
                              check=True)
        seconds = time.perf_counter() - start
        usage = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append({"frames": count, "seconds": seconds,
                     "main_peak_mib": usage["self_kib"] / 1024,
                     "worker_peak_mib": usage["workers_kib"] / 1024})
        shutil.rmtree(folder)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--grains", type=int, default=120)
    parser.add_argument("--repeats", type=int, default=2, help="passes over the executors")
    parser.add_argument("--rss-frames", default="10,50,200", help="comma-separated counts")
    parser.add_argument("--rss-grains", type=int, default=30)
    parser.add_argument("--out", default="out/bench_throughput.json", type=Path)
    args = parser.parse_args()
    counts = [int(s) for s in args.rss_frames.split(",") if s]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = render_run(tmp / "run", args.frames, args.grains)
        rows = throughput(tmp / "run", scene, args.frames, args.repeats)
        render_run(tmp / "small", 3, args.rss_grains)
        memory = peak_memory(tmp / "small", counts, tmp) if counts else []
    print(f"throughput: {args.frames} frames of {args.grains} disks through run_folder "
          f"(best of {args.repeats} interleaved passes)")
    print(f"{'executor':28s} {'best s':>8s} {'frames/min':>10s} {'start-up s':>10s} "
          f"{'identical':>9s}  passes (s)")
    for r in rows:
        print(f"{r['executor']:28s} {r['best_seconds']:8.1f} {r['frames_per_minute']:10.1f} "
              f"{r['startup_seconds']:10.1f} {'yes' if r['identical'] else 'NO':>9s}  "
              + " ".join(f"{s:.1f}" for s in r["seconds"]))
    if memory:
        print(f"\npeak resident memory, processes:{WORKERS}, frames of {args.rss_grains} disks")
        print(f"{'frames':>6s} {'seconds':>8s} {'main MiB':>9s} {'worker MiB':>10s}")
        for m in memory:
            print(f"{m['frames']:6d} {m['seconds']:8.1f} {m['main_peak_mib']:9.1f} "
                  f"{m['worker_peak_mib']:10.1f}")
        spread = np.ptp([m["main_peak_mib"] for m in memory])
        print(f"main peak spread over {counts[0]}–{counts[-1]} frames: {spread:.1f} MiB")
    this = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    io.atomic_write_text(args.out, json.dumps(
        {"benchmark": "throughput", "args": {k: str(v) for k, v in vars(args).items()},
         "throughput": rows, "peak_memory": memory, "benchmark_peak_mib": this},
        indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
