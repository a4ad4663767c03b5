"""Benchmark: render one 1228-disk, 2240×2240 px synthetic frame (target ≤ 10 s).

    python pipelines/bench_render.py [--out out/bench_render.json]

Makes a jammed bidisperse packing (the packing time is printed but not part of
the target), scales it to fill 2240 px, renders both light images with the
default 2×2 sub-pixel sampling and exposes them through a realistic camera.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.io import write_json
from photoforce.packing import jammed_packing, packing_to_scene
from photoforce.synth import render_frame

N_GRAINS, SIDE_PX = 1228, 2240


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/bench_render.json", type=Path)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    t0 = time.perf_counter()
    packing = jammed_packing(N_GRAINS, 1e-3, size_ratio=1.4, seed=1)
    t_pack = time.perf_counter() - t0
    radius_px = SIDE_PX / packing.box[0] / 2
    scene = Scene(
        meters_per_pixel=1e-4,
        fringe_value=200.0,
        blur_px=0.7,
        size_classes=(SizeClass("small", radius_px), SizeClass("large", 1.4 * radius_px)),
    )
    grains, contacts, info = packing_to_scene(
        packing,
        radius_px_small=radius_px,
        meters_per_pixel=scene.meters_per_pixel,
        fringe_value=scene.fringe_value,
        mean_fringes=2.0,
        margin_px=0.0,
    )
    shape = (info["height_px"], info["width_px"])
    times = []
    for k in range(args.repeats):
        t0 = time.perf_counter()
        render_frame(grains, contacts, scene, shape, Camera(), seed=k)
        times.append(time.perf_counter() - t0)
    best = min(times)
    print(
        f"{'grains':>8} {'image px':>11} {'r_small px':>10} {'render s (best)':>16} "
        f"{'median s':>9} {'target s':>9}"
    )
    print(
        f"{len(grains):>8} {shape[1]:>5}×{shape[0]:<5} {radius_px:>10.1f} {best:>16.2f} "
        f"{sorted(times)[len(times) // 2]:>9.2f} {10.0:>9.1f}"
    )
    print(f"(packing made in {t_pack:.1f} s, not part of the target)")
    write_json(
        args.out,
        {
            "grains": len(grains),
            "shape": shape,
            "radius_px_small": radius_px,
            "render_seconds": times,
            "best_seconds": best,
            "target_seconds": 10.0,
            "packing_seconds": t_pack,
        },
    )


if __name__ == "__main__":
    main()
