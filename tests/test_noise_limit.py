"""The poor-fit limit follows the image's measured noise (issue 12).

A right fit leaves the image's pixel noise; ``misfit_max`` bounds the model error
beyond it (:func:`photoforce.solve.calibrate.misfit_cap`), so that a noisy image's right
fits are not flagged while a fit that is poor relative to the noise still is. Known
answers: one disk with four contacts rendered at read noise 0–0.12 of full scale with
a camera gain of 0.3 (noise up to 0.4 of the gain), fitted from the true forces at
the camera's levels (the frame's calibrated levels stand for them), and fitted with
its contacts 0.5 rad from the true ones (a deliberately wrong fit).
"""

import numpy as np
import pandas as pd
import pytest

from photoforce import photoelastic as pe
from photoforce import solve, synth
from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.contacts import background_noise
from photoforce.solve.calibrate import misfit_cap, misfit_limit, noise_misfit
from photoforce.tables import WALL

MPP, FS, R = 1e-4, 200.0, 30.0
SCENE = Scene(meters_per_pixel=MPP, fringe_value=FS, friction=0.5, blur_px=0.7,
              size_classes=(SizeClass("small", R),))
CAMERA_GAIN, CAMERA_BACKGROUND = 0.3, 0.3
BETA = np.array([0.3, 1.9, 0.3 + np.pi, 1.9 + np.pi])  # two diametral pairs: balanced
F_N = np.array([2.0, 1.2, 2.0, 1.2]) * pe.force_from_fringes(1.0, 2 * R * MPP, FS)


def _rendered(sigma: float, seed: int):
    """The disk's image (fractions of full scale), its centre and radius (px)."""
    grains = pd.DataFrame({"id": [0], "x": [45.3e-4], "y": [44.8e-4], "r": [R * MPP]})
    contacts = pd.DataFrame({"contact_id": [0, 1, 2, 3], "i": 0, "j": WALL,
                             "wall": ["left", "right", "top", "bottom"], "beta": BETA,
                             "f_n": F_N, "f_t": 0.0})
    camera = Camera(gain=CAMERA_GAIN, background=CAMERA_BACKGROUND, read_noise=sigma)
    frame = synth.render_frame(grains, contacts, SCENE, (91, 91), camera=camera, seed=seed)
    row = frame.grains.iloc[0]
    return frame.fringe / camera.full_scale, row.x_px, row.y_px, row.r_px


@pytest.mark.parametrize("sigma", [0.0, 0.04, 0.08, 0.12])
def test_right_fits_pass_and_a_wrong_fit_is_flagged_at_every_noise(sigma):
    image, x, y, r = _rendered(sigma, seed=1)
    measured = background_noise(image, [x], [y], [r])
    assert measured == pytest.approx(max(sigma, 0.0087), rel=0.15)  # shot noise at σ = 0
    levels = {"gain": CAMERA_GAIN, "background": CAMERA_BACKGROUND}
    right = solve.solve_grain(image, x, y, r, BETA, SCENE, start=(F_N, np.zeros(4)), **levels)
    wrong = solve.solve_grain(image, x, y, r, BETA + 0.5, SCENE, start=(F_N, np.zeros(4)),
                              **levels)
    assert np.abs(right.f_n / F_N - 1).max() < 0.02  # the right fit is right ...
    noise = noise_misfit([right], measured)
    assert noise == pytest.approx(measured / CAMERA_GAIN)
    opts = solve.solve_options(SCENE)
    limit = misfit_limit([right], opts, noise=noise)
    assert right.misfit <= limit  # ... and passes, whatever the noise
    assert wrong.misfit > limit  # the wrong one is flagged
    assert limit <= misfit_cap(opts.misfit_max, noise)


def test_the_cap_is_misfit_max_beyond_the_noise():
    """Noise-free: the limits of before; noise adds in quadrature (misfits × gain)."""
    opts = solve.solve_options(SCENE)
    assert misfit_cap(opts.misfit_max) == opts.misfit_max
    assert misfit_cap(0.25, 0.4) == pytest.approx(np.hypot(0.25, 0.4))
    assert noise_misfit([], 0.05) == 0.0

