"""The gradient-map start of a noisy image is taken on the patch smoothed for it (issue 12).

At read noise 0.12 of full scale (0.13 of the gain) the squared gradient of the patch as
recorded is mostly noise: the map's start missed four of a frame's five calibration
grains by ~30 %, those poor fits passed for evidence of residual birefringence and an
illumination gradient, and the frame's forces came out 2–6 % off. Known answers: a
walled 40-disk packing drawn by the independent renderer (``photoforce.mismatch``) with
the true geometry, and the smoothing rule itself.
"""

import numpy as np
import pytest

from photoforce import truth
from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.mismatch import Effects, render_mismatch
from photoforce.packing import jammed_packing, packing_to_scene
from photoforce.solve import solve_frame, start

MPP, FS, R = 1e-4, 200.0, 30.0


@pytest.mark.parametrize("noise", [0.0, 0.02, 0.04, 0.08, 0.133, 0.3])
def test_the_smoothing_brings_the_maps_gradient_noise_down_to_the_starts_limit(noise):
    width = start.map_smoothing(noise, R)
    if noise <= start.MAP_NOISE:
        assert width == 0.0
        return
    assert noise**2 * start.gradient_noise_gain(width) <= start.MAP_NOISE**2
    narrower = width - 0.25  # the least width on the grid that does it
    assert noise**2 * start.gradient_noise_gain(narrower) > start.MAP_NOISE**2
    # central differences of white noise: variance ½ per axis, unsmoothed
    assert start.gradient_noise_gain(0.0) == pytest.approx(1.0)


def test_the_smoothing_of_a_small_disk_is_at_most_a_tenth_of_its_radius():
    assert start.map_smoothing(0.3, 5.0) == pytest.approx(0.5)
    assert start.map_smoothing(0.3, 5.0) < start.map_smoothing(0.3, R)


def _noisy_frame(noise: float):
    packing = jammed_packing(40, 1e-3, friction=0.5, walls=True, seed=1)
    grains, contacts, info = packing_to_scene(packing, radius_px_small=R, meters_per_pixel=MPP,
                                              fringe_value=FS, mean_fringes=1.5)
    scene = Scene(meters_per_pixel=MPP, fringe_value=FS, friction=0.5, walls=True,
                  blur_px=0.7, size_classes=(SizeClass("small", R), SizeClass("large", 1.4 * R)))
    camera = Camera(photons=4000.0, read_noise=noise, blur_px=0.7)
    frame = render_mismatch(grains, contacts, scene, (info["height_px"], info["width_px"]),
                            Effects(), camera, seed=1, walls_px=info["walls_px"])
    return frame.fringe / 255.0, frame.grains, contacts, scene


def _errors(image, grains, contacts, scene):
    given = contacts.drop(columns=["f_n", "f_t"])
    g, c = solve_frame(image, grains, given, scene)
    table = truth.compare_forces(g, c, grains, contacts)
    loaded = table[table["load"] > 0.1]
    return g, loaded, loaded.loc[loaded["solved"], "error"].to_numpy()


def test_a_frame_at_noise_012_is_calibrated_and_solved_from_smoothed_starts(monkeypatch):
    image, grains, contacts, scene = _noisy_frame(0.12)
    g, loaded, errors = _errors(image, grains, contacts, scene)
    assert g["model_terms"].iloc[0] == ""  # the scene has none of the model's extra terms
    assert loaded["solved"].mean() > 0.95
    assert np.median(errors) < 0.01 and (errors > 0.05).sum() == 0
    # the patch as recorded, as before: terms the scene does not have, forces far off
    monkeypatch.setattr(start, "MAP_NOISE", np.inf)
    g, loaded, errors = _errors(image, grains, contacts, scene)
    assert g["model_terms"].iloc[0] != "" and np.median(errors) > 0.03
