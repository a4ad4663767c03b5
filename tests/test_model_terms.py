"""The solver's model terms against images the solver's model did not make.

Each departure of ``photoforce.mismatch`` is rendered alone into one small walled
packing; the frame's calibration must switch the matching term on (and fit its value
where it has one) and the forces must come out within 2 % (median); an image without
the departure must switch nothing on. Also: the plane polariscope, the Jacobian of every
term, the scene keys and a frame whose fits cannot reach their limit failing fast.
"""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from photoforce import packing, solve, synth, truth
from photoforce import photoelastic as pe
from photoforce.camera import NOISELESS, Camera
from photoforce.config import Scene, SizeClass
from photoforce.mismatch import Effects, render_mismatch
from photoforce.solve.model import sample_mask
from photoforce.solve.photometry import Photometry
from photoforce.tables import WALL

MPP, FS, R = 1e-4, 200.0, 16.0
SCENE = Scene(meters_per_pixel=MPP, fringe_value=FS, friction=0.5, blur_px=0.7,
              size_classes=(SizeClass("small", R), SizeClass("large", 1.4 * R)))


@pytest.fixture(scope="module")
def packed():
    """16 walled frictional disks (r = 16 / 22.4 px), 1.5 fringes on average: the truth."""
    pack = packing.jammed_packing(16, 1e-3, friction=0.5, walls=True, seed=3)
    grains, contacts, info = packing.packing_to_scene(pack, radius_px_small=R,
                                                      meters_per_pixel=MPP, fringe_value=FS,
                                                      mean_fringes=1.5)
    return grains, contacts, (info["height_px"], info["width_px"])


def solve_rendered(frame, contacts, scene=SCENE):
    """Solve a rendered frame on the true geometry: (grain table, median error, solved share)."""
    geometry = contacts.drop(columns=["f_n", "f_t"]).assign(valid=True)
    grains, found = solve.solve_frame(frame.fringe / 255.0, frame.grains, geometry, scene,
                                      saturated=frame.fringe == 255,
                                      options=solve.solve_options(scene, radius_range=0.0))
    table = truth.compare_forces(grains, found, frame.grains, contacts)
    loaded = table[table["load"] > 0.1]
    return grains, float(loaded.loc[loaded["solved"], "error"].median()), loaded["solved"].mean()


def test_no_term_where_the_image_has_no_departure(packed):
    """The solver's own renderer and camera noise: every term stays off, DESIGN.md §3's
    model is the answer (the outputs say so)."""
    grains, contacts, shape = packed
    frame = synth.render_frame(grains, contacts, SCENE, shape, camera=Camera(), seed=1)
    out, error, share = solve_rendered(frame, contacts)
    assert out.attrs["photometry"]["terms"] == [] and (out["model_terms"] == "").all()
    assert out["response_gamma"].iloc[0] == 1.0 and out["blur_px"].iloc[0] == SCENE.blur_px
    assert error < 0.005 and share == 1.0


@pytest.mark.parametrize("effects, term, value, fitted", [
    (Effects(gamma=2.2), "response", "response_gamma", (2.0, 2.6)),
    (Effects(bandwidth=0.05), "bandwidth", "bandwidth", (0.04, 0.055)),
    (Effects(leak=0.03), "leak", "leak", (0.02, 0.04)),
    (Effects(psf="defocus"), "blur", "blur_px", (0.75, 0.9)),
    (Effects(illumination=0.2), "illumination", None, None),
    (Effects(residual=0.2), "residual", "residual_fringes", (0.05, 1.0)),
])
def test_a_departure_switches_its_term_on_and_the_forces_hold(packed, effects, term, value,
                                                              fitted):
    """Gamma 2.2, a 5 % bandwidth (the renderer's ±2σ truncated spectrum has an effective
    width of 0.046), a 3 % leak, a defocus pillbox (σ 0.7 px as a Gaussian, wider in its
    fringe contrast), a ±10 % illumination gradient or a residual birefringence of 0.2
    fringe at the rim: the term is on, its value in range (the residual's per grain), the
    median force error ≤ 2 % with ≥ 80 % of the loaded contacts solved."""
    grains, contacts, shape = packed
    frame = render_mismatch(grains, contacts, SCENE, shape, effects, Camera(), seed=1)
    out, error, share = solve_rendered(frame, contacts)
    assert term in out.attrs["photometry"]["terms"]
    if value is not None:
        assert fitted[0] <= out.loc[out["solved"], value].median() <= fitted[1]
    assert error <= 0.02 and share >= 0.8


def test_a_term_switched_off_is_off_and_on_is_fitted(packed):
    """The switches from the scene: "off" leaves the γ-encoded image to the plain model,
    "on" fits the response whatever the evidence."""
    grains, contacts, shape = packed
    frame = render_mismatch(grains, contacts, SCENE, shape, Effects(gamma=2.2), Camera(),
                            seed=1)
    off = SCENE.replace(solve_settings={t: "off" for t in (
        "response", "blur", "bandwidth", "contact_width", "leak", "illumination", "residual")})
    out, *_ = solve_rendered(frame, contacts, off)
    assert out.attrs["photometry"]["terms"] == [] and out["response_gamma"].iloc[0] == 1.0
    given = SCENE.replace(solve_settings={"gamma": 2.2})
    out, error, _ = solve_rendered(frame, contacts, given)
    assert out["response_gamma"].iloc[0] == 2.2
    assert "response" not in out.attrs["photometry"]["terms"]
    assert error <= 0.02


def _render_plane(beta, f_n, f_t, polariscope, size=78, r_px=30.0):
    """A grain in a plane polariscope: the light at 2×2 sub-samples (the solver's sampling),
    no blur; outside the disk the polariscope's own field."""
    c = (size - 1) / 2 + 0.3
    off = np.array([-0.25, 0.25])
    yy, xx = np.mgrid[0:size, 0:size].astype(float)
    light = np.zeros((size, size))
    for dy in off:
        for dx in off:
            x, y = xx + dx - c, yy + dy - c
            inside = np.hypot(x, y) < r_px
            sub = np.full((size, size), pe.outside_light(polariscope))
            sub[inside] = pe.intensity(x[inside] * MPP, y[inside] * MPP, beta, f_n, f_t,
                                       r_px * MPP, FS, polariscope)
            light += sub / 4
    return light, c


@pytest.mark.parametrize("polariscope", ["plane-dark", "plane-bright"])
def test_plane_polariscope_forces_are_recovered(polariscope):
    """sin²(2φ) sin²(πN) (and its complement): noise-free forces back to 1e-3."""
    beta = np.array([0.3, 0.3 + 2.1, 0.3 + 4.2])
    f_1 = pe.force_from_fringes(1.0, 60 * MPP, FS)
    theta = pe.pack_forces(np.array([1.2, 1.0, 0.9]) * f_1, 0.0)
    bal = solve.balance_matrix(beta)
    theta -= bal.T @ np.linalg.lstsq(bal @ bal.T, bal @ theta, rcond=None)[0]
    f_n, f_t = theta[0::2], theta[1::2]
    image, c = _render_plane(beta, f_n, f_t, polariscope)
    scene = dataclasses.replace(SCENE, polariscope=polariscope, blur_px=0.0)
    fit = solve.solve_grain(image, c, c, 30.0, beta, scene, gain=1.0, background=0.0)
    err = np.hypot(fit.f_n - f_n, fit.f_t - f_t) / np.hypot(f_n, f_t)
    assert fit.solved and np.max(err) < 1e-3


@pytest.mark.parametrize("polariscope, photometry", [
    ("plane-dark", Photometry(bandwidth=0.04, leak=0.05)),
    ("dark", Photometry(contact_px=4.0, residual=True)),
    ("bright", Photometry(bandwidth=0.03, leak=0.02, residual=True)),
])
def test_grain_model_jacobian_of_every_term(polariscope, photometry):
    """GrainModel.light's Jacobian against finite steps, with each model term on (the
    residual-birefringence coefficients included)."""
    rng = np.random.default_rng(4)
    scene = dataclasses.replace(SCENE, polariscope=polariscope)
    beta = np.sort(rng.uniform(0, 2 * np.pi, 4))
    shape, cx, cy = (78, 78), 38.3, 37.8
    sample = sample_mask(shape, cx, cy, 30, beta, solve.solve_options(scene))
    model = solve.GrainModel(shape, cx, cy, 30, beta, sample, scene=scene, oversample=2,
                             frictionless=False, photometry=photometry)
    f_1 = pe.force_from_fringes(1.0, 60 * MPP, FS)
    q = np.concatenate((pe.pack_forces(rng.uniform(1, 3, 4) * f_1, 0.1 * f_1),
                        rng.normal(0, 0.2 * FS, model.n_basis - 8)))
    value, jac = model.light(q)
    np.testing.assert_allclose(model.light(q, jac=False)[0], value, atol=1e-12)
    for col in range(q.size):
        h = 1e-6 * (f_1 if col < 8 else FS)
        step = np.zeros_like(q)
        step[col] = h
        fd = (model.light(q + step, False)[0] - model.light(q - step, False)[0]) / (2 * h)
        np.testing.assert_allclose(jac[:, col], fd, atol=1e-5 * np.abs(jac[:, col]).max())


def test_light_many_takes_forces_alone_with_the_residual_term_on():
    """light_many of force vectors θ (the scale scan's, ``restarts`` > 1) on a model with
    the residual-birefringence columns: the light of q = (θ, 0), column by column."""
    rng = np.random.default_rng(5)
    beta = np.array([0.2, 1.8, 3.4, 4.9])
    shape, cx, cy = (78, 78), 38.3, 37.8
    sample = sample_mask(shape, cx, cy, 30, beta, solve.solve_options(SCENE))
    model = solve.GrainModel(shape, cx, cy, 30, beta, sample, scene=SCENE, oversample=2,
                             frictionless=False, photometry=Photometry(residual=True))
    f_1 = pe.force_from_fringes(1.0, 60 * MPP, FS)
    thetas = pe.pack_forces(rng.uniform(1, 3, 4) * f_1, 0.1 * f_1)[:, None] * [0.8, 1.0, 1.2]
    many = model.light_many(thetas)
    for col in range(thetas.shape[1]):
        q = np.concatenate((thetas[:, col], np.zeros(model.n_basis - model.n_forces)))
        np.testing.assert_allclose(many[:, col], model.light(q, jac=False)[0], atol=1e-12)
    with pytest.raises(ValueError, match="length"):
        model.light_many(np.zeros((model.n_basis + 1, 1)))


def test_the_scale_scan_runs_with_the_residual_term_on(packed):
    """restarts > 1 (the scale scan) with the residual term on: the frame solves (the
    accurate race once stopped here on a shape mismatch)."""
    grains, contacts, shape = packed
    frame = synth.render_frame(grains, contacts, SCENE, shape, camera=Camera(), seed=1)
    scene = SCENE.replace(solve_settings={"residual": "on", "restarts": 3})
    out, error, share = solve_rendered(frame, contacts, scene)
    assert share > 0.9 and error < 0.02


def test_a_frame_whose_fits_cannot_reach_their_limit_fails_fast(packed, monkeypatch):
    """An unreachable poor-fit limit: every fit fails, and the frame costs at most twice
    the model evaluations of the same frame solved (the rescue stops once a calibration
    grain's rescue found nothing better)."""
    grains, contacts, shape = packed
    frame = synth.render_frame(grains, contacts, SCENE, shape, camera=Camera(), seed=1)
    calls = [0]
    light = solve.GrainModel.light

    def counted(self, q, jac=True):
        calls[0] += 1
        return light(self, q, jac)

    monkeypatch.setattr(solve.GrainModel, "light", counted)
    work = []
    for settings in ({}, {"misfit": 1e-4, "misfit_floor": 0.0, "misfit_max": 1e-4}):
        calls[0] = 0
        out, _, share = solve_rendered(frame, contacts, SCENE.replace(solve_settings=settings))
        work.append(calls[0])
    assert share == 0.0 and out["flag"].str.contains("poor_fit").any()
    assert work[1] <= 2 * work[0]


def test_a_grains_gain_stays_positive():
    """A patch whose fringes the model cannot follow (noise only): the fitted gain is
    positive, at least half the patch's level range, never negative."""
    rng = np.random.default_rng(2)
    image = 0.3 + 0.05 * rng.standard_normal((80, 80))
    beta = np.array([0.0, np.pi])
    fit = solve.solve_grain(image, 39.5, 39.5, 30.0, beta, SCENE)
    levels = np.percentile(image[20:60, 20:60], (1, 99))
    assert fit.gain > 0.45 * (levels[1] - levels[0])


def test_kept_model_patches_are_in_the_grain_table():
    """keep_model: the grain table carries each fitted grain's model patch (its window in
    the image, its fitted pixels as the image records them)."""
    beta = np.array([0.4, 0.4 + np.pi])
    f = pe.force_from_fringes(1.0, 60 * MPP, FS)
    g = pd.DataFrame({"id": [0], "x": [40e-4], "y": [40e-4], "r": [30e-4]})
    c = pd.DataFrame({"contact_id": [0, 1], "i": 0, "j": WALL, "wall": ["left", "right"],
                      "beta": beta, "f_n": f, "f_t": 0.0})
    scene = dataclasses.replace(SCENE, blur_px=0.0)
    frame = synth.render_frame(g, c, scene, (81, 81), camera=NOISELESS)
    out, _ = solve.solve_frame(frame.fringe / NOISELESS.full_scale, frame.grains,
                               c.drop(columns=["f_n", "f_t"]), scene, gain=1.0, background=0.0,
                               keep_model=True)
    (r0, r1, c0, c1), patch = out.attrs["model_patches"][0]
    observed = frame.fringe[r0:r1, c0:c1] / NOISELESS.full_scale
    fitted = np.isfinite(patch)
    assert fitted.sum() > 1000
    np.testing.assert_allclose(patch[fitted], observed[fitted], atol=1e-3)


def test_a_linear_camera_frame_whose_calibration_grains_start_on_wrong_branches_stays_linear():
    """The frame of ``pipelines/bench_frame.py --sizes 100`` (walled, μ = 0.5, 8-bit linear
    camera): half its calibration grains first land on wrong fringe branches, and comparing
    responses on the median grain took the sRGB response and lost 80 % of the forces."""
    from photoforce.api import reduce_frame
    from photoforce.io import frame_from_arrays

    p = packing.jammed_packing(100, 1e-3, size_ratio=1.4, friction=0.5, walls=True, seed=11)
    radius = float(2240 / np.sqrt(1228) * np.sqrt(100) / p.box[0] / 2)
    scene = Scene(meters_per_pixel=MPP, fringe_value=FS, friction=0.5, walls=True,
                  blur_px=0.7, size_classes=(SizeClass("small", radius),
                                             SizeClass("large", 1.4 * radius)))
    grains, contacts, info = packing.packing_to_scene(
        p, radius_px_small=radius, meters_per_pixel=MPP, fringe_value=FS, mean_fringes=1.5)
    frame = synth.render_frame(grains, contacts, scene, (info["height_px"], info["width_px"]),
                               Camera(), seed=1, walls_px=info["walls_px"])
    result = reduce_frame(frame_from_arrays("f", frame.fringe, frame.particle), scene)
    assert result.grains.attrs["photometry"]["gamma"] == 1.0
    errors = truth.compare_forces(result.grains, result.contacts, frame.grains, frame.contacts)
    loaded = errors[errors["load"] > 0.1]
    assert loaded["solved"].mean() > 0.95
    assert loaded["error"].median() < 0.01


def test_the_shared_terms_fit_stops_after_two_trials_that_raise_the_misfit():
    """Each Gauss–Newton trial refits every calibration grain; where the misfit is not near
    its quadratic model (every trial worse) the fit gives up after GN_REJECTS trials and
    keeps the model it had, instead of spending all GN_ROUNDS refits (fail fast)."""
    from photoforce.solve import terms
    from photoforce.solve.job import FrameModel

    scene = Scene(meters_per_pixel=1e-4, fringe_value=200.0, size_classes=(SizeClass("s", 30),))
    model = FrameModel((0.9, 0.04), 0.0, Photometry())
    start = terms.Tally.of([terms.Evidence(1000, 10.0, np.array([-5.0]), np.array([[1.0]]), {})],
                           ["blur"], ())
    refits = []

    def refit(trial, fits):
        refits.append(trial.photometry.blur(scene))
        return fits

    def gather(trial, fits, shared, grain_terms):  # every trial misfits more than the start
        return [terms.Evidence(1000, 12.0, np.array([-5.0]), np.array([[1.0]]), {})]

    out, _ = terms.fit_shared(refit, gather, model, ["fit"], ["blur"], 30.0, scene, start)
    assert len(refits) == terms.GN_REJECTS < terms.GN_ROUNDS
    assert out is model  # nothing accepted: the model it had


def _residual_disk(load_fringes: float, residual_fringes: float):
    """A frictional disk (r = 30 px) squeezed diametrically to ``load_fringes`` at its
    centre, with a residual birefringence t(σxx − σyy) of ``residual_fringes`` (uniform
    and a gradient across the disk), rendered by the solver's model: (image, beta)."""
    beta = np.array([0.3, 0.3 + np.pi])
    shape, c, r = (78, 78), 38.4, 30.0
    disk = np.hypot(*np.mgrid[0:78, 0:78] - c) < r + 2
    model = solve.GrainModel(shape, c, c, r, beta, disk, scene=SCENE, oversample=4,
                             frictionless=False, photometry=Photometry(residual=True))
    f_1 = pe.force_from_fringes(1.0, 2 * r * MPP, FS)
    coef = np.zeros(model.n_basis - model.n_forces)
    coef[0], coef[1] = residual_fringes * FS, 0.3 * residual_fringes * FS
    q = np.concatenate((pe.pack_forces(np.full(2, load_fringes * f_1), np.zeros(2)), coef))
    image = np.zeros(shape)
    image[disk] = model.light(q, jac=False)[0]
    return image, c, r, beta


@pytest.mark.parametrize("load_fringes, flagged", [(0.0, True), (1.0, False)])
def test_a_fit_whose_residual_birefringence_outweighs_its_loads_is_not_trusted(load_fringes,
                                                                               flagged):
    """0.15 fringe of residual birefringence: on an unloaded disk with two declared
    contacts the fit explains the pattern by the residual field alone (its loads ≈ 0, its
    misfit ≈ 0) — flagged ``poor_fit,residual``, no forces, whatever the misfit; with a
    1-fringe load the loads dominate, the fit is trusted and right."""
    image, c, r, beta = _residual_disk(load_fringes, 0.15)
    fit = solve.solve_grain(image, c, c, r, beta, SCENE, gain=1.0, background=0.0,
                            photometry=Photometry(residual=True))
    assert 0.13 < fit.residual_fringes < 0.17
    assert ("residual" in fit.flag.split(",")) is flagged
    assert fit.solved is not flagged
    if flagged:
        assert fit.misfit < 0.01  # a perfect fit, not trusted all the same
    else:
        f_1 = pe.force_from_fringes(1.0, 2 * r * MPP, FS)
        np.testing.assert_allclose(fit.f_n, f_1, rtol=0.002)


def test_standard_errors_include_the_model_error_the_two_sides_of_a_contact_show():
    """30 walled disks, 3 fringes, the independent renderer and a realistic camera: the
    fits' own standard errors count the pixel noise alone and are ~2.7× too small (median
    |f − f_true|/σ over the solved contacts; 1.18 for honest errors, the median of χ₂);
    scaled by the frame's ``error_scale`` — measured on the contacts both grains fitted,
    no truth used — they are honest to within a factor 1.5."""
    pack = packing.jammed_packing(30, 1e-3, friction=0.5, walls=True, seed=3)
    grains, contacts, info = packing.packing_to_scene(pack, radius_px_small=R,
                                                      meters_per_pixel=MPP, fringe_value=FS,
                                                      mean_fringes=3.0)
    frame = render_mismatch(grains, contacts, SCENE, (info["height_px"], info["width_px"]),
                            Effects(), Camera(), seed=1)
    out, found = solve.solve_frame(frame.fringe / 255.0, frame.grains,
                                   contacts.drop(columns=["f_n", "f_t"]).assign(valid=True),
                                   SCENE, saturated=frame.fringe == 255,
                                   options=solve.solve_options(SCENE, radius_range=0.0))
    scale = out["error_scale"].iloc[0]
    assert (out["error_scale"] == scale).all() and scale > 2.0
    loaded = found["solved"].to_numpy() & (np.hypot(contacts["f_n"], contacts["f_t"])
                                           > 0.1 * contacts["f_n"].median()).to_numpy()
    z = np.hypot((found["f_n"] - contacts["f_n"]) / found["f_n_err"],
                 (found["f_t"] - contacts["f_t"]) / found["f_t_err"])[loaded]
    assert loaded.sum() > 50
    assert 1.18 / 1.5 < np.median(z) < 1.18 * 1.5 < np.median(z * scale)
