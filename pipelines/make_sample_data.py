"""Regenerate sample_data/: a small synthetic biax run with known forces.

Three frames of one walled frictional packing (120 bidisperse disks, the
experiment's N/5 large at diameter ratio 1.2, μ = 0.5): the jammed state, then
two small pure-shear steps, so grains move a little between frames. Images are
8-bit RGB PNGs (disks in red, dark-field fringes in green, as in PeGS
photographs) from a realistic camera; the truth (grains, contacts with forces
in N, camera) is written under sample_data/truth/.

    python pipelines/make_sample_data.py [--out sample_data]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.io import atomic_write_text, write_image
from photoforce.packing import jammed_packing, packing_to_scene, shear_packing
from photoforce.synth import compose_rgb, render_frame, write_frame

RADIUS_PX_SMALL = 30.0
SIZE_RATIO = 1.2
SCENE = Scene(
    name="sample-biax",
    meters_per_pixel=1.0e-4,
    fringe_value=200.0,
    friction=0.5,
    walls=True,
    expected_grains=120,
    blur_px=0.7,
    size_classes=(
        SizeClass("small", RADIUS_PX_SMALL),
        SizeClass("large", RADIUS_PX_SMALL * SIZE_RATIO),
    ),
)
CAMERA = Camera(background=0.04, gain=0.9, blur_px=0.7, photons=4000.0, read_noise=0.002)


def make(out: Path) -> list[Path]:
    packing = jammed_packing(
        120,
        1e-3,
        size_ratio=SIZE_RATIO,
        large_fraction=0.2,
        friction=SCENE.friction,
        walls=True,
        seed=2024,
    )
    states = [packing]
    for _ in range(2):
        states.append(shear_packing(states[-1], 5e-4))
    scenes = [
        packing_to_scene(
            state,
            radius_px_small=RADIUS_PX_SMALL,
            meters_per_pixel=SCENE.meters_per_pixel,
            fringe_value=SCENE.fringe_value,
            mean_fringes=1.5,
        )
        for state in states
    ]
    # One camera, one image size for the whole run: the largest box plus its margin.
    shape = (max(s[2]["height_px"] for s in scenes), max(s[2]["width_px"] for s in scenes))
    paths = [atomic_write_text(out / "scene.toml", SCENE.to_toml())]
    for k, (grains, contacts, info) in enumerate(scenes, start=1):
        grains["size_class"] = grains["size_class"].astype(str)
        frame = render_frame(
            grains,
            contacts,
            SCENE,
            shape,
            CAMERA,
            seed=k,
            walls_px=info["walls_px"],
        )
        paths += write_frame(frame, out, f"biax_{k:04d}", SCENE)
        if k == 1:
            paths.append(write_image(Path("docs") / "sample_frame.png", compose_rgb(frame, SCENE)))
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="sample_data", type=Path)
    args = parser.parse_args()
    for path in make(args.out):
        print(path)


if __name__ == "__main__":
    main()
