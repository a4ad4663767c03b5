"""Inverse force solve against known-answer images (synth) and hand-checked edge cases."""

import numpy as np
import pandas as pd
import pytest

from photoforce import photoelastic as pe
from photoforce import solve, synth
from photoforce.camera import NOISELESS, Camera
from photoforce.config import Scene, SizeClass
from photoforce.solve import calibrate, grain
from photoforce.solve import patch as grain_patch
from photoforce.solve.model import sample_mask
from photoforce.solve.optimise import levenberg_marquardt
from photoforce.solve.start import GradientMap
from photoforce.tables import WALL

MPP, FS = 1e-4, 200.0
WALLS = ("left", "right", "top", "bottom")


def make_scene(r_px=30.0, friction=0.5, blur=0.0, preset="balanced"):
    return Scene(meters_per_pixel=MPP, fringe_value=FS, size_classes=(SizeClass("s", r_px),),
                 friction=friction, blur_px=blur, preset=preset)


def balanced_load(rng, k, fringes, r_px, mu=0.5, min_gap=0.7):
    """k contacts with force and torque balance, f_n ≈ ``fringes`` fringes, in the μ cone."""
    diameter = 2 * r_px * MPP
    for _ in range(10_000):
        beta = np.sort(rng.uniform(0, 2 * np.pi, k))
        if np.diff(np.r_[beta, beta[0] + 2 * np.pi]).min() < min_gap:
            continue
        f_n = pe.force_from_fringes(rng.uniform(0.6, 1.0, k) * fringes, diameter, FS)
        bal = solve.balance_matrix(beta)
        theta = pe.pack_forces(f_n, 0.0)
        theta -= bal.T @ np.linalg.lstsq(bal @ bal.T, bal @ theta, rcond=None)[0]
        if np.all(theta[0::2] > 0) and np.all(np.abs(theta[1::2]) <= mu * theta[0::2]):
            return beta, theta[0::2], theta[1::2]
    raise RuntimeError("no balanced load found")


def render_grain(beta, f_n, f_t, r_px, scene, camera=NOISELESS, seed=0, centre=None):
    """Image (fraction of full scale) of one grain loaded through wall-type (one-sided) contacts."""
    size = int(2 * r_px + 16)
    cx, cy = centre or ((size - 1) / 2 + 0.3, (size - 1) / 2 - 0.2)
    grains = pd.DataFrame({"id": [0], "x": [cx * MPP], "y": [cy * MPP], "r": [r_px * MPP]})
    contacts = pd.DataFrame({
        "contact_id": np.arange(len(beta)), "i": 0, "j": WALL,
        "wall": [WALLS[k % 4] for k in range(len(beta))],
        "beta": beta, "f_n": f_n, "f_t": f_t,
    })
    frame = synth.render_frame(grains, contacts, scene, (size, size), camera=camera, seed=seed)
    return frame.fringe / camera.full_scale, cx, cy


def force_error(fit, f_n, f_t):
    return np.hypot(fit.f_n - f_n, fit.f_t - f_t) / np.hypot(f_n, f_t)


@pytest.mark.parametrize("fringes", [0.3, 1.0, 3.0, 6.0, 8.0, 10.0])
def test_noise_free_grains_are_recovered_or_flagged(fringes):
    """Exact answers for random loads of 0.3–10 fringes at r = 30 px.

    Past ~6 fringes the fringes near the contacts are far below the pixel; the
    gradient-map start, then the rescue, must still find the branch. A wrong fringe
    branch would have to be flagged poor_fit, never reported.
    """
    rng = np.random.default_rng(int(fringes * 10))
    scene = make_scene()
    exact = 0
    for _ in range(4):
        beta, f_n, f_t = balanced_load(rng, 4, fringes, 30)
        image, cx, cy = render_grain(beta, f_n, f_t, 30, scene)
        fit = solve.solve_grain(image, cx, cy, 30, beta, scene, gain=1.0, background=0.0)
        good = np.max(force_error(fit, f_n, f_t)) < 1e-3
        assert good or ("poor_fit" in fit.flag and not fit.solved)
        if good:
            assert fit.flag == "" and fit.converged and fit.residual < 1e-3
            assert np.all(np.isfinite(fit.f_n_err))
        exact += good
    assert exact == 4


def test_rescue_recovers_a_grain_whose_start_failed(monkeypatch):
    """A collapsed start (all loads ×0.05, as blur makes of a stiff grain's gradient map):
    without the rescue the fit is flagged poor_fit; with it, the exact answer."""
    rng = np.random.default_rng(21)
    scene = make_scene()
    beta, f_n, f_t = balanced_load(rng, 4, 6.0, 30)
    image, cx, cy = render_grain(beta, f_n, f_t, 30, scene)
    real_start = grain.gradient_start

    def collapsed(*args, **kwargs):
        gmap, _ = real_start(*args, **kwargs)
        return gmap, 0.05 * pe.pack_forces(f_n, f_t)

    monkeypatch.setattr(grain, "gradient_start", collapsed)
    kw = dict(gain=1.0, background=0.0)
    plain = solve.solve_grain(image, cx, cy, 30, beta, scene,
                              options=solve.solve_options(scene, rescue_rounds=0), **kw)
    assert "poor_fit" in plain.flag and not plain.solved
    fit = solve.solve_grain(image, cx, cy, 30, beta, scene, **kw)
    assert fit.flag == "" and np.max(force_error(fit, f_n, f_t)) < 1e-3


def test_gradient_map_minimum_is_near_the_true_load():
    """The phase-demodulated gradient map: its LM minimum from the true load of a
    6-fringe grain moves each contact by < 0.3 fringe (noise-free) and < 0.5 (camera),
    inside the basin of the intensity fit."""
    rng = np.random.default_rng(8)
    for camera, tol in ((NOISELESS, 0.3), (Camera(), 0.5)):
        scene = make_scene(blur=camera.blur_px)
        beta, f_n, f_t = balanced_load(rng, 4, 6.0, 30)
        image, cx, cy = render_grain(beta, f_n, f_t, 30, scene, camera=camera, seed=3)
        gmap = GradientMap(image, cx, cy, 30, beta, scene, solve.solve_options(scene),
                           (camera.gain, camera.background), False)
        theta = pe.pack_forces(f_n, f_t)
        p = levenberg_marquardt(gmap, theta, 0.5, False, 50, 1e-10).p
        f_1 = pe.force_from_fringes(1.0, 60 * MPP, FS)
        assert np.max(np.abs(p - theta)) < tol * f_1


def test_misfit_limit_follows_the_frame_noise():
    """3× the frame's median misfit, clipped to [misfit_floor, misfit_max]; a fit above it is
    poor."""
    opts = solve.solve_options("balanced")

    def fit(residual, flag=""):
        one = np.ones(1)
        return solve.GrainFit(one, one, one, one, residual=residual, misfit=residual / 0.9,
                              converged=True, flag=flag, gain=0.9, theta=np.ones(2))

    noisy = [fit(0.9 * 0.011)] * 9 + [fit(0.9 * 0.05)]
    assert calibrate.misfit_limit(noisy, opts) == pytest.approx(0.033)
    assert calibrate.misfit_limit([fit(1e-6)] * 5, opts) == opts.misfit_floor
    assert calibrate.misfit_limit([fit(0.04)] * 5, opts) == pytest.approx(3 * 0.04 / 0.9)
    assert calibrate.misfit_limit([fit(0.1)] * 5, opts) == opts.misfit_max
    poor = calibrate.mark_poor(fit(0.05, "not_converged"))
    assert poor.flag == "poor_fit,not_converged" and not poor.solved


def test_camera_noise_and_blur_with_fitted_levels():
    rng = np.random.default_rng(7)
    camera = Camera()
    scene = make_scene(blur=camera.blur_px)
    beta, f_n, f_t = balanced_load(rng, 3, 1.5, 30)
    image, cx, cy = render_grain(beta, f_n, f_t, 30, scene, camera=camera, seed=3)
    fit = solve.solve_grain(image, cx, cy, 30, beta, scene)
    assert np.median(force_error(fit, f_n, f_t)) < 0.03
    assert fit.gain == pytest.approx(camera.gain, rel=0.05)
    assert fit.background == pytest.approx(camera.background, abs=0.01)
    # standard errors are the right size: the errors are a few sigma at most
    z = np.abs(fit.f_n - f_n) / fit.f_n_err
    assert np.all(fit.f_n_err > 0) and np.median(z) < 4


def test_frictionless_scene_fits_normal_forces_only():
    scene = make_scene(friction=0.0)
    beta = np.array([0.3, 0.3 + 2 * np.pi / 3, 0.3 + 4 * np.pi / 3])
    f_n = np.full(3, pe.force_from_fringes(1.2, 60 * MPP, FS))
    image, cx, cy = render_grain(beta, f_n, 0 * f_n, 30, scene)
    fit = solve.solve_grain(image, cx, cy, 30, beta, scene, gain=1.0, background=0.0)
    assert np.allclose(fit.f_t, 0.0) and np.allclose(fit.f_t_err, 0.0)
    assert np.max(np.abs(fit.f_n / f_n - 1)) < 1e-3


def test_one_contact_is_flagged_not_solved():
    scene = make_scene()
    image, cx, cy = render_grain([0.5], [0.1], [0.0], 30, scene)
    fit = solve.solve_grain(image, cx, cy, 30, [0.5], scene, gain=1.0, background=0.0)
    assert fit.flag == "one_contact" and not fit.solved
    assert np.all(np.isnan(fit.f_n)) and np.all(np.isnan(fit.f_t))


def test_grain_cut_by_the_border_is_flagged():
    scene = make_scene()
    beta = np.array([0.0, np.pi])
    f = pe.force_from_fringes(1.0, 60 * MPP, FS)
    image, cx, cy = render_grain(beta, [f, f], [0, 0], 30, scene, centre=(20.0, 40.0))
    fit = solve.solve_grain(image, cx, cy, 30, beta, scene, gain=1.0, background=0.0)
    assert fit.flag == "edge" and np.all(np.isnan(fit.f_n))
    flagged = solve.solve_grain(image, 40.3, 40.0, 30, beta, scene, edge=True)
    assert flagged.flag == "edge"


def test_a_grain_whose_blur_window_the_border_cuts_fits_as_in_a_wider_frame():
    """The disk lies inside the image, only the blur's reach past it does not: the fit is
    the one in a frame with more rows below (before, such a grain was flagged ``edge`` or
    fitted on a clipped model, so a crop and its full frame disagreed)."""
    camera = Camera(background=0.0, gain=1.0, blur_px=2.0, photons=None, read_noise=0.0,
                    bit_depth=16)
    scene = make_scene(blur=camera.blur_px)
    rng = np.random.default_rng(3)
    beta, f_n, f_t = balanced_load(rng, 3, 2.0, 30)
    wide, cx, cy = render_grain(beta, f_n, f_t, 30, scene, camera=camera)
    bottom = int(np.ceil(cy + 30)) + 2  # two rows past the disk: fewer than the blur's reach
    crop = wide[:bottom]
    fits = [solve.solve_grain(image, cx, cy, 30, beta, scene, gain=1.0, background=0.0,
                              keep_model=True)
            for image in (wide, crop)]
    assert fits[1].flag == "" and fits[0].flag == ""
    assert np.allclose(fits[1].f_n, fits[0].f_n, rtol=1e-9, atol=0)
    assert np.allclose(fits[1].f_t, fits[0].f_t, rtol=1e-9, atol=1e-12)
    assert np.max(force_error(fits[1], f_n, f_t)) < 0.01
    r0, r1, c0, c1 = fits[1].window
    assert r1 == crop.shape[0] and fits[1].model.shape == (r1 - r0, c1 - c0)


def test_a_large_blurred_disk_is_fitted_on_block_averages():
    """A disk of ~125 000 pixels (r = 200 px) under a blurred camera: a stride of 5 would
    keep max_pixels of them but evaluate the blurred model on the whole disk; the patch
    is averaged in 5×5 blocks instead (every pixel's light enters) and the forces come
    out as from the full resolution. The kept model patch is on the window's pixels."""
    camera = Camera(background=0.0, gain=1.0, blur_px=1.5, photons=None, read_noise=0.0,
                    bit_depth=16)
    scene = make_scene(r_px=200.0, blur=camera.blur_px)
    rng = np.random.default_rng(5)
    beta, f_n, f_t = balanced_load(rng, 3, 4.0, 200)
    image, cx, cy = render_grain(beta, f_n, f_t, 200, scene, camera=camera)
    fit = solve.solve_grain(image, cx, cy, 200, beta, scene, gain=1.0, background=0.0,
                            keep_model=True)
    opts = solve.solve_options(scene)
    assert fit.binning == grain_patch.bin_factor(np.pi * 200**2, opts) == 5
    assert fit.flag == "" and fit.n_pixels <= opts.max_pixels
    assert np.max(force_error(fit, f_n, f_t)) < 2e-3
    r0, r1, c0, c1 = fit.window
    assert fit.model.shape == (r1 - r0, c1 - c0)
    patch, b = image[r0:r1, c0:c1], fit.binning
    h, w = patch.shape[0] // b * b, patch.shape[1] // b * b
    blocks = patch[:h, :w].reshape(h // b, b, w // b, b).mean(axis=(1, 3))
    model = fit.model[:h:b, :w:b]  # one value per block, on each of its pixels
    inside = np.isfinite(model)
    assert np.isfinite(fit.model[:h, :w]).sum() == inside.sum() * b * b
    assert np.median(np.abs(model[inside] - blocks[inside])) < 0.005  # aligned with them
    small = grain_patch.bin_factor(np.pi * 30**2, opts)
    assert small == 1  # a strided fit of every 2nd pixel or denser stays as it was


def test_a_fit_that_leaves_its_load_unbalanced_is_flagged_whatever_its_misfit():
    """Fringes that no balanced load makes (one of two opposite contacts loaded): under a
    limit lenient enough to pass the misfit (a frame whose model is poor everywhere,
    e.g. a lone lab disk, gets misfit_max), the fit's own net force, over half its load,
    flags it ``poor_fit,unbalanced``; a balanced load on the same disk is not."""
    scene = make_scene()
    f = pe.force_from_fringes(2.0, 60 * MPP, FS)
    beta = np.array([-np.pi / 2, np.pi / 2])
    lenient = solve.solve_options(scene, misfit=1.0)
    one_sided, cx, cy = render_grain(beta, [f, 0.0], [0, 0], 30, scene)
    fit = solve.solve_grain(one_sided, cx, cy, 30, beta, scene, options=lenient, gain=1.0,
                            background=0.0)
    assert fit.misfit < lenient.misfit and "unbalanced" in fit.flag and not fit.solved
    balanced, cx, cy = render_grain(beta, [f, f], [0, 0], 30, scene)
    fit = solve.solve_grain(balanced, cx, cy, 30, beta, scene, options=lenient, gain=1.0,
                            background=0.0)
    assert fit.flag == "" and np.allclose(fit.f_n, f, rtol=1e-4)


def test_saturated_pixels_are_left_out_or_the_grain_flagged():
    scene = make_scene()
    rng = np.random.default_rng(3)
    beta, f_n, f_t = balanced_load(rng, 3, 1.0, 30)
    image, cx, cy = render_grain(beta, f_n, f_t, 30, scene)
    # gain 1.04: the brightest fringes clip at full scale
    clipped = np.clip(1.04 * image, 0, 1)
    assert (clipped == 1).sum() > 20
    fit = solve.solve_grain(clipped, cx, cy, 30, beta, scene, gain=1.04, background=0.0)
    assert fit.flag == "" and np.max(force_error(fit, f_n, f_t)) < 1e-3
    # a grain that is mostly clipped is flagged, with no forces
    burnt = np.clip(4.0 * image + 0.5, 0, 1)
    fit = solve.solve_grain(burnt, cx, cy, 30, beta, scene, gain=4.0, background=0.5)
    assert fit.flag == "saturated" and np.all(np.isnan(fit.f_n))
    # ... also where its contacts were not found (a clipped disk shows no lit contacts)
    blind = solve.solve_grain(burnt, cx, cy, 30, np.array([]), scene, gain=4.0, background=0.5)
    assert blind.flag == "saturated"


def test_nearly_coincident_contacts_are_flagged_or_accurate():
    scene = make_scene()
    f = pe.force_from_fringes(1.0, 60 * MPP, FS)
    beta = np.array([0.0, np.deg2rad(6.0), np.pi + np.deg2rad(3.0)])
    f_n = np.array([f / 2, f / 2, f * np.cos(np.deg2rad(3.0))])
    bal = solve.balance_matrix(beta)
    theta = pe.pack_forces(f_n, 0.0)
    theta -= bal.T @ np.linalg.lstsq(bal @ bal.T, bal @ theta, rcond=None)[0]
    f_n, f_t = theta[0::2], theta[1::2]
    image, cx, cy = render_grain(beta, f_n, f_t, 30, scene)
    fit = solve.solve_grain(image, cx, cy, 30, beta, scene, gain=1.0, background=0.0)
    assert np.all(np.isfinite(fit.f_n)) and np.all(np.isfinite(fit.f_n_err))
    # the pair's total is well determined whatever the split
    total = fit.f_n[0] + fit.f_n[1]
    assert total == pytest.approx(f_n[0] + f_n[1], rel=0.02)
    split_ok = np.max(force_error(fit, f_n, f_t)) < 0.02
    assert split_ok or "ill_conditioned" in fit.flag or np.max(fit.f_n_err[:2]) > 0.05 * f


def test_many_fringes_diametric_load():
    scene = make_scene()
    f = pe.force_from_fringes(10.0, 60 * MPP, FS)
    beta = np.array([0.4, 0.4 + np.pi])
    image, cx, cy = render_grain(beta, [f, f], [0, 0], 30, scene)
    fit = solve.solve_grain(image, cx, cy, 30, beta, scene, gain=1.0, background=0.0)
    err = np.abs(fit.f_n / f - 1)
    assert np.max(err) < 1e-3 and fit.flag == ""


def test_forces_near_zero_are_finite_and_small():
    scene = make_scene()
    f = pe.force_from_fringes(0.02, 60 * MPP, FS)
    beta = np.array([0.1, 0.1 + np.pi])
    image, cx, cy = render_grain(beta, [f, f], [0, 0], 30, scene)
    fit = solve.solve_grain(image, cx, cy, 30, beta, scene, gain=1.0, background=0.0)
    f_1 = pe.force_from_fringes(1.0, 60 * MPP, FS)
    assert np.all(np.isfinite(fit.f_n)) and np.all(fit.f_n >= 0)
    assert np.max(np.abs(fit.f_n - f)) < 0.01 * f_1


@pytest.mark.parametrize("r_px", [8.0, 150.0])
def test_tiny_and_huge_disks(r_px):
    scene = make_scene(r_px=r_px)
    rng = np.random.default_rng(int(r_px))
    beta, f_n, f_t = balanced_load(rng, 3, 1.0, r_px)
    image, cx, cy = render_grain(beta, f_n, f_t, r_px, scene)
    fit = solve.solve_grain(image, cx, cy, r_px, beta, scene, gain=1.0, background=0.0)
    assert np.all(np.isfinite(fit.f_n))
    assert np.max(force_error(fit, f_n, f_t)) < (0.02 if r_px > 10 else 0.05)


def test_presets_come_from_the_scene():
    assert solve.solve_options(make_scene(preset="fast")) == solve.solve_options("fast")
    assert solve.solve_options("accurate") != solve.solve_options("balanced")
    with pytest.raises(ValueError, match="preset"):
        solve.solve_options("best")


def test_reconcile_weights_the_two_sides_by_their_information():
    beta = np.array([0.0])
    a = solve.GrainFit(f_n=np.array([1.0]), f_t=np.array([0.0]), f_n_err=np.ones(1),
                       f_t_err=np.ones(1), theta=np.array([1.0, 0.0]),
                       information=np.diag([4.0, 4.0]), gradient=np.zeros(2),
                       balance_rows=np.zeros((3, 2)))
    b = solve.GrainFit(f_n=np.array([2.0]), f_t=np.array([0.5]), f_n_err=np.ones(1),
                       f_t_err=np.ones(1), theta=np.array([2.0, 0.5]),
                       information=np.diag([1.0, 1.0]), gradient=np.zeros(2),
                       balance_rows=np.zeros((3, 2)))
    contacts = pd.DataFrame({"contact_id": [7, 7], "i": [0, 1], "j": [1, 0], "wall": "",
                             "beta": [beta[0], beta[0] + np.pi]})
    f_n, f_t, e_n, e_t, sides = solve.reconcile([a, b], [np.array([0]), np.array([1])],
                                                contacts, False, 0.5)
    assert np.allclose(f_n, (4 * 1.0 + 1 * 2.0) / 5) and np.allclose(f_t, 0.5 / 5)
    assert np.allclose(e_n, 1 / np.sqrt(5)) and np.all(sides == 2)


def test_two_sides_that_disagree_beyond_their_errors_widen_the_reconciled_error():
    """Contact 0's own fits differ by 0.4 N in f_n and 0.1 N in f_t while each claims an
    error of 0.01 N: the reconciled error is at least half the disagreement (the other
    contacts, fitted alike from both sides, keep the scaled errors)."""
    from photoforce.solve.job import FrameModel

    fits, rows, contacts = _two_sided_fits(8, 0.0005, 0.01)
    for fit in fits:
        fit.information, fit.gradient = np.diag([1e4, 1e4]), np.zeros(2)
        fit.balance_rows = np.zeros((3, 2))
    fits[1].theta = fits[1].theta + np.array([0.4, 0.1])
    fits[1].f_n, fits[1].f_t = fits[1].theta[:1], fits[1].theta[1:]
    grains = pd.DataFrame({"id": np.arange(16), "x_px": 0.0, "y_px": 0.0, "r_px": 10.0})
    _, out = solve.assemble.frame_tables(fits, grains, contacts, rows, make_scene(),
                                         FrameModel())
    first = out["contact_id"] == 0
    assert np.all(out.loc[first, "f_n_err"] >= 0.2) and np.all(out.loc[first, "f_t_err"] >= 0.05)
    assert np.all(out.loc[~first, "f_n_err"] < 0.02)


def _two_sided_fits(n_contacts, spread, sigma, seed=0):
    """Grain pairs (2k, 2k + 1) sharing contact k, each side's own fit the true force plus
    noise of standard deviation ``spread`` per component, reporting the error ``sigma``."""
    rng = np.random.default_rng(seed)
    fits, rows, table = [], [], []
    for k in range(n_contacts):
        for side in (0, 1):
            f = np.array([1.0, 0.1]) + rng.normal(0.0, spread, 2)
            fits.append(solve.GrainFit(f_n=f[:1], f_t=f[1:], f_n_err=np.full(1, sigma),
                                       f_t_err=np.full(1, sigma), theta=f.copy()))
            rows.append(np.array([2 * k + side]))
            table.append({"contact_id": k, "i": 2 * k + side, "j": 2 * k + 1 - side,
                          "wall": "", "beta": 0.0 if side == 0 else np.pi})
    return fits, rows, pd.DataFrame(table)


@pytest.mark.parametrize("spread, expected", [(0.05, 5.0), (0.005, 1.0)])
def test_error_scale_is_the_two_sided_spread_over_the_reported_errors(spread, expected):
    """Own fits that scatter 5× (or 0.5×) their reported σ = 0.01: the scale is 5 (within
    the sampling error of a median over 400 contacts), and never below 1; with fewer than
    MIN_TWO_SIDED contacts it is not measured (NaN)."""
    fits, rows, contacts = _two_sided_fits(400, spread, 0.01)
    scale = solve.assemble.error_scale(fits, rows, contacts, frictionless=False)
    assert scale == pytest.approx(expected, rel=0.08)
    few = solve.assemble.MIN_TWO_SIDED - 1
    fits, rows, contacts = _two_sided_fits(few, spread, 0.01)
    assert np.isnan(solve.assemble.error_scale(fits, rows, contacts, frictionless=False))


@pytest.fixture(scope="module")
def packed_frame():
    from photoforce import packing

    pack = packing.jammed_packing(14, 1e-3, friction=0.5, walls=True, seed=2)
    grains, contacts, info = packing.packing_to_scene(
        pack, radius_px_small=16, meters_per_pixel=MPP, fringe_value=FS, mean_fringes=0.8)
    scene = make_scene(r_px=16.0)
    frame = synth.render_frame(grains, contacts, scene, (info["height_px"], info["width_px"]),
                               camera=NOISELESS, walls_px=info["walls_px"])
    return frame, scene


def test_frame_solve_reciprocity_and_honest_flags(packed_frame):
    frame, scene = packed_frame
    truth = frame.contacts
    geometry = truth.drop(columns=["f_n", "f_t"])
    grains, contacts = solve.solve_frame(frame.fringe / NOISELESS.full_scale, frame.grains,
                                         geometry, scene)
    assert {"f_n", "f_t", "f_n_err", "f_t_err", "solved", "flag"} <= set(contacts.columns)
    assert {"residual", "converged", "cond", "flag", "n_contacts", "i0"} <= set(grains.columns)
    # both rows of a contact carry one reconciled value
    pairs = contacts[contacts["j"] != WALL].groupby("contact_id")
    assert np.all(pairs["f_n"].nunique(dropna=False) == 1)
    # never a silent NaN: an unsolved row says why; never a silent 0 for unsolved grains
    assert np.all(contacts.loc[~contacts["solved"], "flag"].str.len() > 0)
    assert np.all(contacts.loc[contacts["solved"], "flag"] == "")
    assert np.all(np.isfinite(contacts.loc[contacts["solved"], ["f_n", "f_n_err"]]))
    unsolved = grains.loc[~grains["solved"]]
    reasons = set(",".join(unsolved["flag"]).split(","))
    assert reasons <= {"no_contacts", "one_contact", "edge", "poor_fit", "not_converged"}
    solved = contacts["solved"].to_numpy()
    err = np.hypot(contacts["f_n"] - truth["f_n"], contacts["f_t"] - truth["f_t"])
    size = np.hypot(truth["f_n"], truth["f_t"])
    big = solved & (size > pe.force_from_fringes(0.1, 32 * MPP, FS))
    assert np.median(err[big] / size[big]) < 1e-3


def test_frame_fits_a_detectors_radius_bias(packed_frame):
    """Radii given 0.4 px small (a dark rim's bias): the frame's offset is found to
    0.05 px, the output radii include it, and the forces stay accurate (median 1e-3)."""
    frame, scene = packed_frame
    truth = frame.contacts
    shrunk = frame.grains.assign(r_px=frame.grains["r_px"] - 0.4)
    grains, contacts = solve.solve_frame(frame.fringe / NOISELESS.full_scale, shrunk,
                                         truth.drop(columns=["f_n", "f_t"]), scene)
    assert grains["radius_offset_px"].iloc[0] == pytest.approx(0.4, abs=0.05)
    np.testing.assert_allclose(grains["r_px"], frame.grains["r_px"], atol=0.05)
    solved = contacts["solved"].to_numpy()
    err = np.hypot(contacts["f_n"] - truth["f_n"], contacts["f_t"] - truth["f_t"])
    size = np.hypot(truth["f_n"], truth["f_t"])
    big = solved & (size > pe.force_from_fringes(0.1, 32 * MPP, FS))
    assert big.sum() > 0.8 * (size > pe.force_from_fringes(0.1, 32 * MPP, FS)).sum()
    assert np.median(err[big] / size[big]) < 1e-3


def test_executors_give_identical_results(packed_frame):
    from photoforce.executor import ProcessExecutor

    frame, scene = packed_frame
    image = frame.fringe / NOISELESS.full_scale
    geometry = frame.contacts.drop(columns=["f_n", "f_t"])
    kwargs = dict(gain=1.0, background=0.0)
    _, serial = solve.solve_frame(image, frame.grains, geometry, scene, **kwargs)
    with ProcessExecutor(2) as pool:
        _, parallel = solve.solve_frame(image, frame.grains, geometry, scene, executor=pool,
                                        **kwargs)
    pd.testing.assert_frame_equal(serial, parallel, check_exact=True)


@pytest.mark.parametrize("polariscope", ["dark", "bright"])
def test_grain_model_jacobian_matches_the_reference_and_finite_differences(polariscope):
    """The fused Jacobian of GrainModel.light equals pe.intensity_jacobian's, and finite steps."""
    import dataclasses

    rng = np.random.default_rng(3)
    scene = dataclasses.replace(make_scene(blur=0.7), polariscope=polariscope)
    beta, f_n, f_t = balanced_load(rng, 4, 2.0, 30)
    shape, cx, cy = (78, 78), 38.3, 37.8
    opts = solve.solve_options(scene)
    sample = sample_mask(shape, cx, cy, 30, beta, opts)
    model = solve.GrainModel(shape, cx, cy, 30, beta, sample, scene=scene, oversample=2,
                             frictionless=False)
    theta = pe.pack_forces(f_n, f_t)
    value, jac = model.light(theta)
    ref_v, ref_j = pe.intensity_jacobian(model.a, model.b, theta, FS, polariscope)
    pix = model.average @ np.column_stack((ref_v, ref_j))
    pix[:, 0] -= model.outside * model.fraction
    ref = model.blur(pix)
    np.testing.assert_allclose(value, model.outside + ref[:, 0], atol=1e-12)
    np.testing.assert_allclose(jac, ref[:, 1:], atol=1e-9 * np.abs(ref[:, 1:]).max())
    np.testing.assert_allclose(model.light(theta, jac=False)[0], value, atol=1e-12)
    h = 1e-6 * np.abs(theta).max()
    for col in range(theta.size):
        step = np.zeros_like(theta)
        step[col] = h
        fd = (model.light(theta + step, False)[0] - model.light(theta - step, False)[0]) / (2 * h)
        np.testing.assert_allclose(jac[:, col], fd, atol=1e-5 * np.abs(jac).max())


def test_gradient_map_jacobian_matches_finite_differences():
    rng = np.random.default_rng(5)
    scene = make_scene(blur=0.7)
    beta, f_n, f_t = balanced_load(rng, 4, 3.0, 30)
    image, cx, cy = render_grain(beta, f_n, f_t, 30, scene, camera=Camera(), seed=1)
    gmap = GradientMap(image, cx, cy, 30, beta, scene, solve.solve_options(scene),
                       (0.9, 0.04), False)
    theta = pe.pack_forces(f_n, f_t)
    r, jac = gmap(theta)
    np.testing.assert_allclose(gmap(theta, jac=False)[0], r)
    h = 1e-6 * np.abs(theta).max()
    for col in range(theta.size):
        step = np.zeros_like(theta)
        step[col] = h
        fd = (gmap(theta + step, False)[0] - gmap(theta - step, False)[0]) / (2 * h)
        np.testing.assert_allclose(jac[:, col], fd, atol=1e-4 * np.abs(jac).max())


def test_saturation_threshold_follows_the_bit_depth():
    """Half a count below full scale: the 8-bit rule by default, finer at 16 bits; a mask
    read with the image is used as it is."""
    from photoforce.solve.model import saturated_pixels, saturation_threshold

    assert saturation_threshold() == saturation_threshold(8) == 1.0 - 0.5 / 255
    assert saturation_threshold(16) == 1.0 - 0.5 / 65535
    image = np.array([0.998, 0.999, 0.999995, 1.0])
    assert saturated_pixels(image).tolist() == [False, True, True, True]
    assert saturated_pixels(image, bit_depth=16).tolist() == [False, False, True, True]
    mask = np.array([True, False, False, False])
    assert saturated_pixels(image, mask, bit_depth=16).tolist() == mask.tolist()
