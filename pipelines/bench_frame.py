"""Benchmark: whole frames through ``run_folder`` (what users run), detection to stress.

    python pipelines/bench_frame.py [--executor processes:2] [--sizes 1228]
                                    [--baseline DIR [--repeats 2]] [--out out/bench_frame.json]

Renders walled frictional packings (bidisperse, ratio 1.4, μ = 0.5, mean 1.5
fringes, realistic 8-bit camera; the default 1228 disks make a 2240²-class
frame), writes each as a one-frame biax folder and times
:func:`photoforce.pipeline.run_folder` on it: wall-clock seconds of the whole
call (read, detect, contacts, solve, stress, writing the outputs) and each
stage's share from the store. Errors against the truth are *vector* errors
|f − f_true| / |f_true| of the solved contacts above 0.1 of the median load
(``photoforce.truth.compare_forces``); the share of those contacts left unsolved
is reported apart. ``--sizes 100,300,1000,3000`` prints seconds per grain
against N (cost linear in the work means a flat column). ``--baseline DIR`` times
the same frames with the photoforce found in ``DIR`` (e.g. ``git worktree add
/tmp/base <rev>``) and with this checkout, each in a fresh process as the CLI runs,
interleaved ``--repeats`` times, and prints the ratio of their medians: timed in
this process, after rendering, the same code ran 10 % slower than in a fresh one
(19.3 s against 17.5 s for the 1228-disk frame), which biased the old in-process
against subprocess ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from photoforce import io, truth
from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.executor import make_executor
from photoforce.packing import jammed_packing, packing_to_scene
from photoforce.pipeline import run_folder
from photoforce.store import read_store
from photoforce.synth import render_frame, write_frame

HERE = Path(__file__).resolve().parents[1]  # this checkout
PX_PER_GRAIN = 2240 / np.sqrt(1228)  # frame side per √N: the default frame's density
FRESH_RUN = """
import sys, time
from photoforce.config import load_scene
from photoforce.executor import make_executor
from photoforce.pipeline import run_folder
folder, out, executor = sys.argv[1:4]
scene = load_scene(folder + "/scene.toml")
with make_executor(executor) as ex:
    start = time.perf_counter()
    run_folder(folder, out, scene, executor=ex, resume=False)
    print(time.perf_counter() - start)
"""


def make_folder(n_grains: int, folder: Path, preset: str) -> Scene:
    """Render one frame of ``n_grains`` disks into ``folder`` (with scene.toml and truth)."""
    packing = jammed_packing(n_grains, 1e-3, size_ratio=1.4, friction=0.5, walls=True, seed=11)
    radius = float(PX_PER_GRAIN * np.sqrt(n_grains) / packing.box[0] / 2)  # TOML-writable
    scene = Scene(meters_per_pixel=1e-4, fringe_value=200.0, friction=0.5, walls=True,
                  blur_px=0.7, preset=preset,
                  size_classes=(SizeClass("small", radius), SizeClass("large", 1.4 * radius)))
    grains, contacts, info = packing_to_scene(packing, radius_px_small=radius,
                                              meters_per_pixel=scene.meters_per_pixel,
                                              fringe_value=scene.fringe_value, mean_fringes=1.5)
    frame = render_frame(grains, contacts, scene, (info["height_px"], info["width_px"]),
                         Camera(), seed=1, walls_px=info["walls_px"])
    write_frame(frame, folder, "frame_0001", scene)
    io.atomic_write_text(folder / "scene.toml", scene.to_toml())
    return scene


def measure(folder: Path, scene: Scene, executor: str) -> dict:
    """Time run_folder on one folder and compare its outputs with the truth."""
    out = folder.parent / f"{folder.name}_out"
    with make_executor(executor) as pool:
        start = time.perf_counter()
        summary = run_folder(folder, out, scene, executor=pool, resume=False)
        wall = time.perf_counter() - start
    tables, meta = read_store(out / "frames" / "frame_0001.h5")
    grains, contacts = tables["grains"], tables["contacts"]
    table = truth.compare_forces(grains, contacts, *truth.read_truth(folder / "x.png",
                                                                     "frame_0001"))
    loaded = table[table["load"] > 0.1]
    errors = loaded.loc[loaded["solved"], "error"].to_numpy()
    row = summary.iloc[0]
    return {
        "grains": len(grains),
        "wall_seconds": wall, "stage_seconds": meta["stage_seconds"],
        "seconds_per_grain": wall / len(grains),
        "gamma": float(row["gamma"]), "n_stress": int(row["n_stress"]),
        "flag_counts": dict(Counter(p for f in grains["flag"] for p in f.split(",") if p)),
        "contacts_loaded": int(len(loaded)),
        "unsolved_fraction": float(1 - loaded["solved"].mean()),
        "median_vector_error": float(np.median(errors)) if errors.size else None,
        "p95_vector_error": float(np.percentile(errors, 95)) if errors.size else None,
        "radius_offset_px": float(grains["radius_offset_px"].iloc[0]),
    }


def fresh_wall(folder: Path, directory: Path, executor: str, tag: str) -> float:
    """Wall seconds of run_folder with the photoforce in ``directory``, in a fresh process."""
    env = {**os.environ, "PYTHONPATH": str(directory)}
    out = folder.parent / f"{folder.name}_{tag}"
    done = subprocess.run([sys.executable, "-c", FRESH_RUN, str(folder), str(out), executor],
                          env=env, capture_output=True, text=True, check=True)
    return float(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--executor", default="processes:2")
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--sizes", default="1228", help="comma-separated disk counts")
    parser.add_argument("--baseline", type=Path, help="a checkout of the code to compare with")
    parser.add_argument("--repeats", type=int, default=2,
                        help="interleaved fresh-process runs of each code (with --baseline)")
    parser.add_argument("--out", default="out/bench_frame.json", type=Path)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, n in enumerate(int(s) for s in args.sizes.split(",")):
            folder = Path(tmp) / f"n{n}_{k}"  # a size may repeat (interleaved reruns)
            scene = make_folder(n, folder, args.preset)
            row = {"n": n, **measure(folder, scene, args.executor)}
            if args.baseline:
                pairs = [(fresh_wall(folder, HERE, args.executor, "this"),
                          fresh_wall(folder, args.baseline, args.executor, "baseline"))
                         for _ in range(max(args.repeats, 1))]
                row["fresh_wall_seconds"] = float(np.median([a for a, _ in pairs]))
                row["baseline_wall_seconds"] = float(np.median([b for _, b in pairs]))
                row["fresh_pairs"] = pairs
                row["ratio_to_baseline"] = (row["fresh_wall_seconds"]
                                            / row["baseline_wall_seconds"])
            rows.append(row)
    print(f"whole frames through run_folder, {args.executor}, preset {args.preset}")
    print(f"{'disks':>6} {'wall s':>8} {'s/grain':>8} {'detect':>7} {'contacts':>8} {'solve':>7} "
          f"{'stress':>7} {'unsolved':>8} {'median':>8} {'p95':>8}" +
          (f" {'fresh':>7} {'baseline':>9} {'ratio':>6}" if args.baseline else ""))
    for r in rows:
        st = r["stage_seconds"]
        line = (f"{r['n']:6d} {r['wall_seconds']:8.2f} {r['seconds_per_grain']:8.4f} "
                f"{st['detect']:7.2f} {st['contacts']:8.2f} {st['solve']:7.2f} "
                f"{st['stress']:7.2f} {r['unsolved_fraction']:8.2%} "
                f"{r['median_vector_error']:8.3%} {r['p95_vector_error']:8.3%}")
        if args.baseline:
            line += (f" {r['fresh_wall_seconds']:7.2f} {r['baseline_wall_seconds']:9.2f} "
                     f"{r['ratio_to_baseline']:6.2f}")
        print(line)
    if len({r["n"] for r in rows}) > 1:
        per_grain = [r["seconds_per_grain"] for r in rows]
        print(f"seconds per grain over {min(r['n'] for r in rows)}–{max(r['n'] for r in rows)} "
              f"disks: {max(per_grain) / min(per_grain):.2f}× from the lowest to the highest")
    for r in rows:
        print(f"{r['n']} disks: flags {r['flag_counts']}, radius offset "
              f"{r['radius_offset_px']:+.3f} px, Γ {r['gamma']:.4g}, stress on {r['n_stress']}")
    io.atomic_write_text(args.out, json.dumps({"benchmark": "whole frame", "rows": rows},
                                              indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
