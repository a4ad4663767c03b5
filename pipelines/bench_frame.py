"""Benchmark: one whole 1228-disk frame, detection to forces (target ≤ 60 s on 2 cores).

    python pipelines/bench_frame.py [--executor processes:2] [--out out/bench_frame.json]

Renders a walled frictional packing (1228 bidisperse disks, ratio 1.4, μ = 0.5,
mean 1.5 fringes, realistic 8-bit camera) into a 2240×2240-class frame, writes it
as a one-frame biax folder, and times `pipeline.run_folder` on it stage by
stage. Prints the wall time of each stage, the force error of the solved
contacts against the truth (contacts above 0.1 fringe; unsolved ones reported
as a fraction, not as errors), the grains' flags and the radius offset the solve
fitted to the detected disks.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from photoforce import contacts as contact_stage
from photoforce import detect, io, photoelastic, solve
from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.executor import make_executor
from photoforce.packing import jammed_packing, packing_to_scene
from photoforce.synth import render_frame, write_frame

N_GRAINS, SIDE_PX = 1228, 2240


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--executor", default="processes:2")
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--out", default="out/bench_frame.json", type=Path)
    args = parser.parse_args()

    packing = jammed_packing(N_GRAINS, 1e-3, size_ratio=1.4, friction=0.5, walls=True, seed=11)
    radius = SIDE_PX / packing.box[0] / 2
    scene = Scene(
        meters_per_pixel=1e-4,
        fringe_value=200.0,
        friction=0.5,
        walls=True,
        blur_px=0.7,
        preset=args.preset,
        size_classes=(SizeClass("small", radius), SizeClass("large", 1.4 * radius)),
    )
    grains, contacts, info = packing_to_scene(
        packing,
        radius_px_small=radius,
        meters_per_pixel=scene.meters_per_pixel,
        fringe_value=scene.fringe_value,
        mean_fringes=1.5,
    )
    frame = render_frame(
        grains,
        contacts,
        scene,
        (info["height_px"], info["width_px"]),
        Camera(),
        seed=1,
        walls_px=info["walls_px"],
    )
    times = {}
    with tempfile.TemporaryDirectory() as folder, make_executor(args.executor) as executor:
        write_frame(frame, folder, "frame_0001", scene)
        t0 = time.perf_counter()
        image = io.read_frame(io.list_frames(folder, scene)[0], scene)
        times["read"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        found = detect.detect_disks(image.particle, scene)
        walls = detect.detect_walls(image.particle, scene, grains=found)
        found = detect.mark_edges(found, image.particle.shape, scene, walls)
        times["detect"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        candidates = contact_stage.find_contacts(found, image.fringe, scene, walls=walls)
        times["contacts"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        g_out, c_out = solve.solve_frame(
            image.fringe, found, candidates, scene, executor=executor, saturated=image.saturated
        )
        times["solve"] = time.perf_counter() - t0
    total = sum(times.values())

    # Force error of solved contacts against the truth, matched by grain centres.
    _, idx = cKDTree(frame.grains[["x_px", "y_px"]]).query(g_out[["x_px", "y_px"]])
    to_true = dict(zip(g_out["id"], frame.grains["id"].to_numpy()[idx], strict=True))
    truth = {
        (i, j, w if isinstance(w, str) else ""): (fn, ft)
        for i, j, w, fn, ft in contacts[["i", "j", "wall", "f_n", "f_t"]].itertuples(index=False)
    }
    diameter = 2 * frame.grains.set_index("id")["r"]
    errors, unsolved, strong = [], 0, 0
    for row in c_out.itertuples(index=False):
        key = (to_true[row.i], to_true.get(row.j, -1), row.wall if row.j == -1 else "")
        if key not in truth:
            continue
        f_true = np.hypot(*truth[key])
        if photoelastic.fringe_number(f_true, diameter[key[0]], scene.fringe_value) < 0.1:
            continue
        strong += 1
        if not row.solved:
            unsolved += 1
            continue
        errors.append(abs(np.hypot(row.f_n, row.f_t) - f_true) / f_true)
    errors = np.array(errors)
    result = {
        "grains": len(g_out),
        "image_px": list(image.fringe.shape),
        "executor": args.executor,
        "preset": args.preset,
        "seconds": times,
        "total_seconds": total,
        "target_seconds": 60.0,
        "grains_flagged": float((g_out["flag"] != "").mean()),
        "flag_counts": dict(Counter(part for flag in g_out["flag"] for part in flag.split(",")
                                    if part)),
        "radius_offset_px": float(g_out["radius_offset_px"].iloc[0]),
        "contacts_above_0.1_fringe": strong,
        "unsolved_fraction": unsolved / max(strong, 1),
        "median_rel_error": float(np.median(errors)) if errors.size else None,
        "p95_rel_error": float(np.percentile(errors, 95)) if errors.size else None,
    }
    print(f"{'stage':<10} {'seconds':>8}")
    for stage, seconds in times.items():
        print(f"{stage:<10} {seconds:>8.2f}")
    print(f"{'total':<10} {total:>8.2f}   (target 60 s, {args.executor}, preset {args.preset})")
    print(
        f"grains {len(g_out)}, flagged {result['grains_flagged']:.1%}; contacts > 0.1 fringe "
        f"{strong}, unsolved {result['unsolved_fraction']:.1%}; solved: median error "
        f"{result['median_rel_error']:.2%}, p95 {result['p95_rel_error']:.2%}"
    )
    print(f"flags: {result['flag_counts']}; radius offset fitted "
          f"{result['radius_offset_px']:+.3f} px")
    io.write_json(args.out, result)


if __name__ == "__main__":
    main()
