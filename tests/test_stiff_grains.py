"""A stiff fit in a minimum where two contacts are both off is moved jointly (issue 12).

On a 12-fringe frictional frame of the robustness sweep, one grain's fit passed every
test with two contacts 0.4 fringe low (5 and 7 % off, 10 of their σ): any one-contact
move raised the misfit, a joint move of the two reached the right minimum (cost 3.35 →
2.60). Known answer: that grain (13 fringes, four contacts) drawn alone by the
independent renderer (``photoforce.mismatch``), fitted from starts a few tenths of a
fringe off on two contacts, which end in such minima; and, 20 % stiffer, a fit that
the levels flag must catch.
"""

import numpy as np
import pandas as pd
import pytest

from photoforce import photoelastic as pe
from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.mismatch import Effects, render_mismatch
from photoforce.solve import grain, start
from photoforce.solve import result as solve_result
from photoforce.solve.model import one_fringe_force
from photoforce.solve.photometry import Photometry

MPP, FS, R, SIZE = 1e-4, 200.0, 42.0, 120
BETA = np.array([-0.51, -1.557, 2.865, 1.926])  # the sweep's grain, its loads below
SCENE = Scene(meters_per_pixel=MPP, fringe_value=FS, friction=0.5, blur_px=0.7,
              size_classes=(SizeClass("small", R),))
PHOTOMETRY = Photometry(blur_px=0.7, contact_px=5.15, terms=("contact_width",))


def _render(scale: float = 1.0):
    """The grain alone at ``scale`` × its loads: image, fitting, true f_n and f_t."""
    theta = start.balanced_start(scale * pe.pack_forces([8.752, 1.355, 6.166, 4.995],
                                                        [0.505, -0.256, -0.353, 0.104]),
                                 BETA, SCENE.friction, False)
    f_n, f_t = theta[0::2], theta[1::2]
    centre = SIZE / 2
    grains = pd.DataFrame({"id": [0], "x": [centre * MPP], "y": [centre * MPP], "r": [R * MPP]})
    contacts = pd.DataFrame({"contact_id": np.arange(4), "i": 0, "j": -1,
                             "wall": ["left", "right", "top", "bottom"], "beta": BETA,
                             "f_n": f_n, "f_t": f_t})
    frame = render_mismatch(grains, contacts, SCENE, (SIZE, SIZE), Effects(),
                            Camera(photons=4000.0, read_noise=0.002, blur_px=0.7), seed=3)
    image = frame.fringe / 255.0
    fitting = grain.grain_fitting(image, centre, centre, R, BETA, SCENE, photometry=PHOTOMETRY)
    return image, fitting, f_n, f_t


@pytest.fixture(scope="module")
def stiff_grain():
    return _render()


def test_weak_loads_under_a_gain_beyond_full_scale_are_not_trusted():
    """At 1.2 × the loads (16 fringes) the lone grain, its levels taken off its own
    patch, fitted to ~zero loads under a gain of 2.3 (the patch spans 0.7): a weak
    pattern's light goes as gain·f², and the washed-out stiff grain's blur looks like
    one. Its bright fringe would lie at 2.8 × full scale where no pixel reaches 0.73:
    flagged ``levels``, not passed with zero forces."""
    image, _, f_n, _ = _render(1.2)
    centre = SIZE / 2
    fit = grain.solve_grain(image, centre, centre, R, BETA, SCENE, noise=0.002,
                            photometry=PHOTOMETRY)
    assert "levels" in fit.flag and not fit.solved
    assert fit.background + fit.gain > solve_result.MAX_PEAK
    assert image.max() < solve_result.UNCLIPPED


def _errors(run, f_n, f_t):
    theta = run.p[: 2 * BETA.size]
    return np.hypot(theta[0::2] - f_n, theta[1::2] - f_t) / np.hypot(f_n, f_t)


def test_pair_starts_move_every_pair_of_contacts_both_ways():
    theta = pe.pack_forces([3.0, 2.0, 2.5, 1.0], [0.1, 0.0, -0.1, 0.0])
    starts = start.pair_starts(theta, BETA, R, SCENE, frictionless=False)
    assert len(starts) == 2 * 4 * 3  # six pairs, four sign combinations
    assert len({tuple(np.round(s, 9)) for s in starts}) == len(starts)
    balance = start.admitted_balance(BETA, False)
    assert max(np.abs(balance @ s).max() for s in starts) < 1e-9
    assert start.pair_starts(np.array([2.0]), BETA[:1], R, SCENE, frictionless=True) == []
    assert len(start.pair_starts(np.array([2.0, 2.0]), np.array([0.0, np.pi]), R, SCENE,
                                 frictionless=True)) == 4


@pytest.mark.parametrize("moved", [(0, 2), (0, 3)])
def test_a_fit_with_two_contacts_off_reaches_the_right_minimum(stiff_grain, moved):
    _, fitting, f_n, f_t = stiff_grain
    truth_run = grain._fit_from(fitting, [pe.pack_forces(f_n, f_t)])
    assert _errors(truth_run, f_n, f_t).max() < 0.03
    off = pe.pack_forces(f_n, f_t)
    off[[2 * c for c in moved]] -= 0.4 * one_fringe_force(R, SCENE)
    wrong = grain._fit_from(fitting, [start.balanced_start(off, BETA, SCENE.friction, False)])
    assert _errors(wrong, f_n, f_t).max() > 0.04  # a minimum of its own, a contact > 4 % off
    assert wrong.cost > 1.5 * truth_run.cost
    found = grain._pair_search(fitting, wrong)
    assert found.cost == pytest.approx(truth_run.cost, rel=0.01)
    assert _errors(found, f_n, f_t).max() < 0.03
