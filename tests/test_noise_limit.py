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
from photoforce.imaging import censored_noise, difference_noise, quantisation_noise
from photoforce.solve.calibrate import first_limit, misfit_cap, misfit_limit, noise_misfit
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
    spread = np.sqrt(1 + 3 * np.sqrt(2 / right.n_pixels))  # the noise's chance spread
    assert limit <= misfit_cap(opts.misfit_max, noise * spread)


def test_the_cap_is_misfit_max_beyond_the_noise():
    """Noise-free: the limits of before; noise adds in quadrature (misfits × gain)."""
    opts = solve.solve_options(SCENE)
    assert misfit_cap(opts.misfit_max) == opts.misfit_max
    assert misfit_cap(0.25, 0.4) == pytest.approx(np.hypot(0.25, 0.4))
    assert noise_misfit([], 0.05) == 0.0



def test_the_limit_is_a_multiple_of_the_model_error_beyond_the_noise():
    """On a noisy frame the right fits leave the noise: a misfit of twice the noise is a
    wrong branch and is flagged (the multiple of the whole misfit let it pass, 3 × 0.09);
    the noise's own chance spread over a grain's pixels is allowed; noise-free, the limit
    is the multiple of the misfit as before."""
    opts = solve.solve_options(SCENE)

    def fit(misfit, n_pixels=2000):
        one = np.ones(1)
        return solve.GrainFit(one, one, one, one, residual=0.9 * misfit, misfit=misfit,
                              converged=True, gain=0.9, theta=np.ones(2), n_pixels=n_pixels)

    noise = 0.09
    rng = np.random.default_rng(0)
    right = [fit(noise * np.sqrt(rng.chisquare(2000) / 2000)) for _ in range(40)]
    limit = misfit_limit(right, opts, noise=noise)
    assert all(f.misfit <= limit for f in right)
    assert limit < 1.1 * noise < 2 * noise  # twice the noise: flagged
    assert limit == pytest.approx(np.hypot(opts.misfit_floor, noise * np.sqrt(
        1 + 3 * np.sqrt(2 / 2000))), rel=1e-9)
    model_error = [fit(np.hypot(noise, 0.03))] * 5  # a model error of 0.03 beyond the noise
    assert misfit_limit(model_error, opts, noise=noise) == pytest.approx(
        np.hypot(3 * 0.03, noise * np.sqrt(1 + 3 * np.sqrt(2 / 2000))), rel=1e-6)
    assert misfit_limit([fit(0.03)] * 5, opts) == pytest.approx(3 * 0.03)


@pytest.mark.parametrize("sigma", [0.04, 0.08, 0.12])
def test_noise_of_a_dark_background_that_the_camera_clips(sigma):
    """A dark field's gaps at background 0.04 and read noise σ up to 3× that: a share of the
    pixels is clipped at black, the neighbour differences shrink with them (the solver's
    limit then fell below the right fits' misfits); the unclipped side still shows σ."""
    rng = np.random.default_rng(int(sigma * 100))
    light = 0.04 + rng.normal(0.0, sigma, (200, 200))
    image = np.rint(np.clip(light, 0.0, 1.0) * 255).astype(np.uint8)
    values = image / 255.0
    differences = difference_noise(np.diff(values, axis=1), quantisation_noise(image))
    censored = censored_noise(values)
    assert censored == pytest.approx(sigma, rel=0.05)  # the unclipped side shows σ ...
    assert differences < 0.95 * censored  # ... the clip hides some from the differences
    unclipped = np.rint(np.clip(0.5 + rng.normal(0.0, sigma, (200, 200)), 0, 1) * 255) / 255
    assert censored_noise(unclipped) == 0.0  # nothing clipped: the differences say it


def test_the_first_limit_without_a_converged_calibration_fit_is_misfit_max():
    """The calibration's limit is an upper bound the main pass lowers to the frame's own;
    with no converged calibration fit it is ``misfit_max`` beyond the noise (not the strict
    lone-grain ``misfit``, which then held for the whole frame), else misfit_limit's."""
    opts = solve.solve_options(SCENE)

    def fit(misfit, converged):
        one = np.ones(1)
        return solve.GrainFit(one, one, one, one, residual=0.9 * misfit, misfit=misfit,
                              converged=converged, gain=0.9, theta=np.ones(2), n_pixels=2000)

    stalled = [fit(0.15, False), fit(0.2, False)]
    assert first_limit(stalled, opts, noise=0.01) == misfit_cap(opts.misfit_max, 0.01)
    assert misfit_limit(stalled, opts, noise=0.01) == misfit_cap(opts.misfit, 0.01)
    settled = [fit(0.03, True), fit(0.2, False)]
    assert first_limit(settled, opts, 0.01) == misfit_limit(settled, opts, 0.01) < 0.1
