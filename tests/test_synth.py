"""Synthetic scenes: the renderer against the forward model and the camera's statistics."""

import numpy as np
import pandas as pd
import pytest

from photoforce import photoelastic as pe
from photoforce import synth
from photoforce.camera import NOISELESS, Camera
from photoforce.config import Scene, SizeClass

MPP = 1e-4
SCENE = Scene(meters_per_pixel=MPP, fringe_value=200.0, size_classes=(SizeClass("s", 30.0),))


def one_disk(cx=50.3, cy=49.6, r_px=30.0, fringes=2.0, beta=0.3):
    grains = pd.DataFrame({"id": [0], "x": [cx * MPP], "y": [cy * MPP], "r": [r_px * MPP]})
    f = pe.force_from_fringes(fringes, 2 * r_px * MPP, SCENE.fringe_value)
    contacts = pd.DataFrame(
        {
            "contact_id": [0, 1],
            "i": [0, 0],
            "j": [-1, -1],
            "wall": ["left", "right"],
            "beta": [beta, beta + np.pi],
            "f_n": [f, f],
            "f_t": [0.0, 0.0],
        }
    )
    return grains, contacts


def test_light_matches_forward_model_inside_the_disk():
    grains, contacts = one_disk()
    fringe, particle = synth.render_light(grains, contacts, SCENE, (100, 100), oversample=4)
    rows, cols = np.mgrid[30:70, 30:70]
    inner = np.hypot(cols - 50.3, rows - 49.6) < 20
    # Reference: each pixel's exact average approximated by a 16×16 sub-pixel grid.
    sub = (np.arange(16) + 0.5) / 16 - 0.5
    sx = (cols[inner][:, None, None] + sub[None, None, :] - 50.3) * MPP
    sy = (rows[inner][:, None, None] + sub[None, :, None] - 49.6) * MPP
    sx, sy = np.broadcast_arrays(sx, sy)
    model = (
        pe.intensity(
            sx.ravel(),
            sy.ravel(),
            contacts["beta"],
            contacts["f_n"],
            contacts["f_t"],
            30 * MPP,
            SCENE.fringe_value,
        )
        .reshape(sx.shape)
        .mean(axis=(1, 2))
    )
    # 4×4 midpoint sampling: error ~ curvature/384 (≤ 5e-3 here); a half-pixel shift gives ~0.1.
    assert np.max(np.abs(fringe[30:70, 30:70][inner] - model)) < 5e-3
    assert fringe[0, 0] == 0.0 and particle[0, 0] == 0.0


def test_particle_coverage_is_antialiased_to_subpixel_accuracy():
    grains, contacts = one_disk(cx=50.37, cy=49.81)
    _, particle = synth.render_light(grains, contacts, SCENE, (100, 100))
    rows, cols = np.mgrid[:100, :100]
    mask = particle > 0
    weight = np.where(np.hypot(cols - 50.37, rows - 49.81) < 29, 1.0, particle)[mask]
    cx = np.sum(cols[mask] * weight) / weight.sum()
    cy = np.sum(rows[mask] * weight) / weight.sum()
    assert abs(cx - 50.37) < 0.01 and abs(cy - 49.81) < 0.01


def test_larger_force_gives_more_fringes():
    def gradient_energy(fringes):
        grains, contacts = one_disk(fringes=fringes)
        fringe, _ = synth.render_light(grains, contacts, SCENE, (100, 100))
        gy, gx = np.gradient(fringe)
        return np.mean(gx**2 + gy**2)

    energies = [gradient_energy(f) for f in (0.5, 2.0, 6.0)]
    assert energies[0] < energies[1] < energies[2]


def test_render_is_deterministic_for_a_seed():
    grains, contacts = one_disk()
    a = synth.render_frame(grains, contacts, SCENE, (100, 100), Camera(), seed=7)
    b = synth.render_frame(grains, contacts, SCENE, (100, 100), Camera(), seed=7)
    c = synth.render_frame(grains, contacts, SCENE, (100, 100), Camera(), seed=8)
    assert np.array_equal(a.fringe, b.fringe) and np.array_equal(a.particle, b.particle)
    assert not np.array_equal(a.fringe, c.fringe)
    assert a.fringe.dtype == np.uint8
    assert {"x_px", "y_px", "r_px"} <= set(a.grains.columns)


def test_camera_noise_statistics_and_saturation():
    rng = np.random.default_rng(0)
    light = np.full((200, 200), 0.5)
    cam = Camera(
        background=0.1, gain=0.8, blur_px=0.0, photons=1000.0, read_noise=0.0, bit_depth=16
    )
    img = cam.expose(light, rng) / cam.full_scale
    assert img.dtype == np.float64
    assert np.mean(img) == pytest.approx(0.5, abs=2e-3)
    assert np.var(img) == pytest.approx(0.5 / 1000.0, rel=0.05)  # Poisson: var = mean / photons
    hot = Camera(background=0.1, gain=1.5, photons=None, read_noise=0.0, bit_depth=8)
    img = hot.expose(np.full((10, 10), 0.8), rng)
    assert img.dtype == np.uint8 and np.all(img == 255)


def test_blur_softens_fringes():
    grains, contacts = one_disk(fringes=4.0)
    sharp = synth.render_frame(grains, contacts, SCENE, (100, 100), NOISELESS, seed=0)
    soft_cam = Camera(
        background=0.0, gain=1.0, blur_px=1.5, photons=None, read_noise=0, bit_depth=16
    )
    soft = synth.render_frame(grains, contacts, SCENE, (100, 100), soft_cam, seed=0)
    grad = [np.mean(np.abs(np.diff(f.fringe.astype(float), axis=1))) for f in (sharp, soft)]
    assert grad[1] < 0.8 * grad[0]


def test_bright_field_is_the_complement_of_dark_field():
    grains, contacts = one_disk()
    dark, _ = synth.render_light(grains, contacts, SCENE, (100, 100))
    bright, _ = synth.render_light(
        grains, contacts, SCENE.replace(polariscope="bright"), (100, 100)
    )
    np.testing.assert_allclose(dark + bright, 1.0, atol=1e-12)


@pytest.mark.parametrize("layout", ["rgb", "pair"])
def test_write_frame_layouts_and_truth(tmp_path, layout):
    import cv2

    scene = SCENE.replace(layout=layout)
    grains, contacts = one_disk()
    frame = synth.render_frame(
        grains, contacts, scene, (100, 120), Camera(), seed=1, walls_px={"left": 5.0}
    )
    paths = synth.write_frame(frame, tmp_path, "frame_0001", scene)
    if layout == "rgb":
        rgb = cv2.imread(str(tmp_path / "frame_0001.png"), cv2.IMREAD_UNCHANGED)[..., ::-1]
        assert rgb.shape == (100, 120, 3)
        assert np.array_equal(rgb[..., 0], frame.particle)
        assert np.array_equal(rgb[..., 1], frame.fringe)
        assert not rgb[..., 2].any()
    else:
        pol = cv2.imread(str(tmp_path / "frame_0001_pol.png"), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(pol, frame.fringe)
    truth = pd.read_csv(tmp_path / "truth" / "frame_0001_contacts.csv")
    np.testing.assert_allclose(truth["f_n"], contacts["f_n"], rtol=1e-9)
    assert all(p.exists() for p in paths)
    assert not list(tmp_path.rglob("*.part"))
    assert frame.particle[50, 2] > 100  # the wall bar left of x = 5


def test_bad_inputs_are_clear_errors():
    grains, contacts = one_disk()
    with pytest.raises(ValueError, match="unknown grain"):
        synth.render_light(grains, contacts.assign(i=5), SCENE, (10, 10))
    with pytest.raises(ValueError, match="non-finite"):
        synth.render_light(grains, contacts.assign(f_n=np.nan), SCENE, (10, 10))
    with pytest.raises(ValueError, match="bit_depth"):
        Camera(bit_depth=12)
