"""The small walled test scene that the pipeline and fault tests share.

30 bidisperse frictional disks (r = 24 / 28.8 px) between walls, 1.5 fringes mean,
rendered by :func:`photoforce.synth.render_frame` through the default camera.
"""

from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.packing import jammed_packing, packing_to_scene
from photoforce.synth import render_frame

SCENE = Scene(
    meters_per_pixel=1e-4, fringe_value=200.0, friction=0.5, walls=True, blur_px=0.7,
    size_classes=(SizeClass("small", 24.0), SizeClass("large", 28.8)), expected_grains=30,
)


def small_walled_frames(seeds):
    """One rendered frame per camera noise seed, all of the same packing (seed 5)."""
    packing = jammed_packing(30, 1e-3, size_ratio=1.2, large_fraction=0.2, friction=0.5,
                             walls=True, seed=5)
    grains, contacts, info = packing_to_scene(
        packing, radius_px_small=24.0, meters_per_pixel=SCENE.meters_per_pixel,
        fringe_value=SCENE.fringe_value, mean_fringes=1.5)
    shape = (info["height_px"], info["width_px"])
    return [render_frame(grains, contacts, SCENE, shape, Camera(), seed=seed,
                         walls_px=info["walls_px"]) for seed in seeds]
