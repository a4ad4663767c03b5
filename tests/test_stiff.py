"""The solver's cliffs (issue 12): stiff grains, and frictionless grains of two contacts.

Known answers from the solver's own renderer (``synth``) and the independent one
(``mismatch``: 5×5 sub-pixel sampling, 8 bits), true geometry and levels.
"""

import numpy as np
import pandas as pd
import pytest

from photoforce import photoelastic as pe
from photoforce import solve, synth
from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.mismatch import Effects, render_mismatch
from photoforce.solve import grain, result
from photoforce.solve.start import admitted_balance, balanced_start
from photoforce.tables import WALL

MPP, FS, R_PX, BLUR = 1e-4, 200.0, 30.0, 0.7
F_1 = pe.force_from_fringes(1.0, 2 * R_PX * MPP, FS)  # one fringe at the diameter (N)
CLEAN = Camera(background=0.0, gain=1.0, blur_px=BLUR, photons=None, read_noise=0.0,
               bit_depth=16)
NOISY = Camera(background=0.0, gain=1.0, blur_px=BLUR, photons=4000.0, read_noise=0.002)
WRONG = 0.05  # a trusted force off by more than this is a wrong force (bench_robust's rule)


def scene(friction):
    return Scene(meters_per_pixel=MPP, fringe_value=FS, size_classes=(SizeClass("s", R_PX),),
                 friction=friction, blur_px=BLUR)


def render(renderer, beta, f_n, f_t, friction, camera=CLEAN, seed=0):
    """Image (fractions of full scale) of one grain loaded through one-sided contacts."""
    size = int(2 * R_PX + 16)
    cx, cy = (size - 1) / 2 + 0.3, (size - 1) / 2 - 0.2
    grains = pd.DataFrame({"id": [0], "x": [cx * MPP], "y": [cy * MPP], "r": [R_PX * MPP]})
    contacts = pd.DataFrame({"contact_id": np.arange(len(beta)), "i": 0, "j": WALL,
                             "wall": [("left", "right", "top", "bottom")[k % 4]
                                      for k in range(len(beta))],
                             "beta": beta, "f_n": f_n, "f_t": f_t})
    if renderer == "synth":
        frame = synth.render_frame(grains, contacts, scene(friction), (size, size),
                                   camera=camera, seed=seed)
        return frame.fringe / camera.full_scale, cx, cy
    frame = render_mismatch(grains, contacts, scene(friction), (size, size), Effects(), camera,
                            seed=seed)
    return frame.fringe / 255.0, cx, cy  # the independent renderer records 8 bits


def balanced(rng, k, fringes, mu=0.5):
    """k contacts in force and torque balance, f_n ≈ 0.6–1 × ``fringes`` fringes, in the cone."""
    while True:
        beta = np.sort(rng.uniform(0, 2 * np.pi, k))
        if np.diff(np.r_[beta, beta[0] + 2 * np.pi]).min() < 0.7:
            continue
        theta = pe.pack_forces(rng.uniform(0.6, 1.0, k) * fringes * F_1, 0.0)
        bal = solve.balance_matrix(beta)
        theta -= bal.T @ np.linalg.lstsq(bal @ bal.T, bal @ theta, rcond=None)[0]
        if np.all(theta[0::2] > 0) and np.all(np.abs(theta[1::2]) <= mu * theta[0::2]):
            return beta, theta[0::2], theta[1::2]


def error(fit, f_n, f_t):
    return float(np.max(np.hypot(fit.f_n - f_n, fit.f_t - f_t) / np.hypot(f_n, f_t)))


@pytest.mark.parametrize("off", [0.0, 0.05, 0.3])
def test_two_frictionless_contacts_admit_the_equal_pair(off):
    """Two radial forces balance only as an equal, opposite pair: the admitted rows are the
    balance's for contacts exactly opposite, else they hold f_n,0 = f_n,1 alone, and the
    start keeps the pair's mean load instead of projecting it to zero."""
    beta = np.array([0.4, 0.4 + np.pi - off])
    rows = admitted_balance(beta, True)
    assert np.abs(rows @ [1.0, 1.0]).max() < 1e-12
    assert np.abs(rows @ [1.0, -1.0]).max() > 1.0
    if off == 0.0:
        assert np.allclose(rows, solve.balance_matrix(beta, True))
    assert np.allclose(balanced_start(np.array([3.0, 1.0]), beta, 0.0, True), [2.0, 2.0])
    three = np.array([0.3, 2.0, 4.0])  # a null space of its own: the balance as it is
    assert np.array_equal(admitted_balance(three, True), solve.balance_matrix(three, True))
    assert np.array_equal(admitted_balance(beta, False), solve.balance_matrix(beta, False))


@pytest.mark.parametrize("renderer,tol", [("synth", 1e-3), ("mismatch", 5e-3)])
@pytest.mark.parametrize("off", [0.05, 0.3])
@pytest.mark.parametrize("fringes", [0.5, 3.0])
def test_frictionless_two_contact_grain_gets_its_two_force_solution(renderer, tol, off, fringes):
    """Contacts 0.05 and 0.3 rad from opposite, equal radial loads, levels fitted: the exact
    pair, unflagged (the old start was projected to zero forces and stayed there)."""
    beta = np.array([0.4, 0.4 + np.pi - off])
    f = np.full(2, fringes * F_1)
    image, cx, cy = render(renderer, beta, f, 0 * f, 0.0)
    fit = solve.solve_grain(image, cx, cy, R_PX, beta, scene(0.0), bit_depth=8)
    assert fit.solved and fit.flag == ""
    assert np.max(np.abs(fit.f_n / f - 1)) < tol


@pytest.mark.parametrize("fringes", [12.0, 16.0, 20.0])
def test_stiff_frictional_grains_are_right_or_flagged(fringes):
    """12–20 fringes at r = 30 px (μ = 0.5), the bench's camera noise and blur, the
    independent renderer: no trusted force off by more than 5 %."""
    rng = np.random.default_rng(int(fringes))
    for k in (3, 4):
        beta, f_n, f_t = balanced(rng, k, fringes)
        image, cx, cy = render("mismatch", beta, f_n, f_t, 0.5, NOISY, seed=k)
        fit = solve.solve_grain(image, cx, cy, R_PX, beta, scene(0.5), gain=1.0,
                                background=0.0, bit_depth=8)
        assert error(fit, f_n, f_t) <= WRONG or not fit.solved, (k, fit.flag, fit.misfit)


def test_wrong_branch_of_an_unresolved_grain_is_flagged():
    """From loads 25 % low (a branch the gradient map gives a stiff grain), a 20-fringe
    grain whose fringes are finer than the pixels almost everywhere: not trusted."""
    beta, f_n, f_t = balanced(np.random.default_rng(5), 3, 20.0)
    image, cx, cy = render("mismatch", beta, f_n, f_t, 0.5, NOISY)
    fit = solve.solve_grain(image, cx, cy, R_PX, beta, scene(0.5), gain=1.0, background=0.0,
                            bit_depth=8, start=(0.75 * f_n, 0.75 * f_t))
    assert error(fit, f_n, f_t) > WRONG  # the branch it was started on
    assert not fit.solved and "unresolved" in fit.flag and "poor_fit" in fit.flag


def test_noise_free_unresolved_fit_is_trusted():
    """The right fit of an image it reproduces exactly (misfit below ``misfit_floor``) is
    trusted however fine its fringes."""
    beta, f_n, f_t = balanced(np.random.default_rng(5), 3, 20.0)
    image, cx, cy = render("synth", beta, f_n, f_t, 0.5)
    fit = solve.solve_grain(image, cx, cy, R_PX, beta, scene(0.5), gain=1.0, background=0.0,
                            start=(f_n, f_t))
    problem = grain.grain_fitting(image, cx, cy, R_PX, beta, scene(0.5), gain=1.0,
                                  background=0.0).problem
    assert result.unresolved_share(problem, fit.params) > result.UNRESOLVED_SHARE
    assert fit.solved and error(fit, f_n, f_t) < 1e-3


def test_stiff_grain_half_a_fringe_off_is_rescued(monkeypatch):
    """A 10-fringe grain whose start is 0.6 fringe high at every contact (where the
    aliased gradient map puts such grains): that branch fits below the poor-fit limit,
    so only the stiff grain's rescue (its fringes finer than the pixels on more than
    ``STIFF_SHARE`` of them) finds the exact answer."""
    beta, f_n, f_t = balanced(np.random.default_rng(3), 3, 10.0)
    image, cx, cy = render("synth", beta, f_n, f_t, 0.5)
    real_start = grain.gradient_start

    def shifted(*args, **kwargs):
        gmap, _ = real_start(*args, **kwargs)
        return gmap, pe.pack_forces(f_n + 0.6 * F_1, f_t)

    monkeypatch.setattr(grain, "gradient_start", shifted)
    kw = dict(gain=1.0, background=0.0)
    fit = solve.solve_grain(image, cx, cy, R_PX, beta, scene(0.5), **kw)
    assert fit.flag == "" and error(fit, f_n, f_t) < 1e-3
    monkeypatch.setattr(grain, "STIFF_SHARE", 1.0)  # the rescue on the misfit alone
    plain = solve.solve_grain(image, cx, cy, R_PX, beta, scene(0.5), **kw)
    assert plain.solved and plain.misfit < 0.06 and error(plain, f_n, f_t) > WRONG


def test_a_stiff_frame_is_calibrated_on_grains_that_fit_and_passes_no_wrong_force():
    """bench_robust's 8-fringe frictionless frame (40 walled disks, r = 30 px, the
    independent renderer, detection included): its most-fringed grains, which calibrate
    the frame, all fitted poorly before their levels were known, so the levels (gain 0.75
    against 0.9) and the model terms rested on wrong fits and the forces passed as
    solved at ~100 % error. Poor calibration grains are now replaced by the next by G²."""
    from photoforce import truth
    from photoforce.api import reduce_frame
    from photoforce.io import frame_from_arrays
    from photoforce.packing import jammed_packing, packing_to_scene

    packing = jammed_packing(40, 1e-3, friction=0.0, walls=True, seed=1)
    grains, contacts, info = packing_to_scene(packing, radius_px_small=R_PX,
                                              meters_per_pixel=MPP, fringe_value=FS,
                                              mean_fringes=8.0)
    camera = Camera(photons=4000.0, read_noise=0.002, blur_px=BLUR)
    scene = Scene(meters_per_pixel=MPP, fringe_value=FS, friction=0.0, walls=True,
                  blur_px=BLUR, size_classes=(SizeClass("small", R_PX),
                                              SizeClass("large", 1.4 * R_PX)))
    frame = render_mismatch(grains, contacts, scene, (info["height_px"], info["width_px"]),
                            Effects(), camera, seed=1, walls_px=info["walls_px"])
    result = reduce_frame(frame_from_arrays("stiff", frame.fringe, frame.particle), scene)
    solved = result.grains["solved"].to_numpy(bool)
    assert np.median(result.grains["i0"].to_numpy()[solved]) == pytest.approx(camera.gain,
                                                                              rel=0.03)
    table = truth.compare_forces(result.grains, result.contacts, frame.grains, contacts)
    loaded = table[table["load"] > 0.1]
    errors = loaded.loc[loaded["solved"], "error"]
    assert loaded["solved"].mean() > 0.4
    assert errors.median() < 0.02
    assert (errors > WRONG).sum() == 0
