"""The model-mismatch renderer: same physics as synth, each departure as documented."""

import numpy as np
import pandas as pd
import pytest

from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.mismatch import Effects, _arc_loads, render_mismatch
from photoforce.synth import render_frame
from photoforce.tables import force_vectors

SCENE = Scene(meters_per_pixel=1e-4, fringe_value=200.0, friction=0.5, walls=False,
              size_classes=(SizeClass("small", 30.0),))
QUIET = Camera(photons=None, read_noise=0.0, blur_px=0.7)


def _disk(f=0.6):
    """One disk of r = 30 px squeezed diametrically by f (N) in a 90×90 frame."""
    grains = pd.DataFrame({"id": [0], "x": [45e-4], "y": [45e-4], "r": [30e-4]})
    contacts = pd.DataFrame({"contact_id": [0, 1], "i": [0, 0], "j": [-1, -1],
                             "wall": ["top", "bottom"], "beta": [-np.pi / 2, np.pi / 2],
                             "f_n": [f, f], "f_t": [0.0, 0.0]})
    return grains, contacts


def test_without_effects_it_draws_the_same_disk_as_synth():
    grains, contacts = _disk()
    ours = render_mismatch(grains, contacts, SCENE, (90, 90), Effects(), QUIET).fringe / 255
    theirs = render_frame(grains, contacts, SCENE, (90, 90), QUIET).fringe / 255
    yy, xx = np.mgrid[:90, :90]
    calm = np.hypot(xx - 45, yy - 45) < 18  # away from the contacts' dense fringes
    assert np.abs(ours - theirs)[calm].max() < 0.02
    assert np.abs(ours - theirs).max() > 0.02  # but finer sampling: not the same image


def test_each_effect_changes_the_image_as_documented():
    grains, contacts = _disk()
    base = render_mismatch(grains, contacts, SCENE, (90, 90), Effects(), QUIET).fringe / 255
    leak = render_mismatch(grains, contacts, SCENE, (90, 90), Effects(leak=0.1), QUIET)
    gamma = render_mismatch(grains, contacts, SCENE, (90, 90), Effects(gamma=2.2), QUIET)
    yy, xx = np.mgrid[:90, :90]
    inside = np.hypot(xx - 45, yy - 45) < 25
    dark = inside & (base < 0.1)
    assert np.median(leak.fringe[dark] / 255 - base[dark]) == pytest.approx(0.09, abs=0.02)
    mid = inside & (base > 0.2) & (base < 0.6)
    assert np.allclose(gamma.fringe[mid] / 255, base[mid] ** (1 / 2.2), atol=0.02)
    # high orders wash out: a 6-fringe disk keeps little contrast at its centre
    stiff, stiff_contacts = _disk(3.0)
    sharp = render_mismatch(stiff, stiff_contacts, SCENE, (90, 90), Effects(), QUIET).fringe
    wide = render_mismatch(stiff, stiff_contacts, SCENE, (90, 90), Effects(bandwidth=0.1),
                           QUIET).fringe
    centre = np.hypot(xx - 45, yy - 45) < 12
    assert np.std(wide[centre]) < 0.5 * np.std(sharp[centre])


def test_a_finite_contact_keeps_the_resultant_force():
    beta, f_n, f_t = np.array([0.3, 2.0]), np.array([1.0, 0.5]), np.array([0.2, -0.1])
    sub_beta, sub_fn, sub_ft = _arc_loads(beta, f_n, f_t, 0.1)
    point = force_vectors(pd.DataFrame({"beta": beta, "f_n": f_n, "f_t": f_t}))
    spread = force_vectors(pd.DataFrame({"beta": sub_beta, "f_n": sub_fn, "f_t": sub_ft}))
    assert np.allclose(spread.reshape(2, -1, 2).sum(axis=1), point, rtol=1e-12)
    # 7 sub-contacts at u = −0.75 … 0.75 of the half angle
    assert np.ptp(sub_beta[:7]) == pytest.approx(2 * 0.1 * 0.75, rel=1e-12)


def test_it_is_deterministic_and_refuses_nonsense():
    grains, contacts = _disk()
    effects = Effects(residual=0.3, jpeg=80, psf="defocus")
    a = render_mismatch(grains, contacts, SCENE, (90, 90), effects, Camera(), seed=4)
    b = render_mismatch(grains, contacts, SCENE, (90, 90), effects, Camera(), seed=4)
    assert np.array_equal(a.fringe, b.fringe) and a.fringe.dtype == np.uint8
    with pytest.raises(ValueError):
        Effects(leak=1.5)
    with pytest.raises(ValueError):
        Effects(psf="airy")
