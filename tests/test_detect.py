"""Disk and wall detection: synthetic jammed packings with known answers, and the real photo."""

import functools

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.detect import detect_disks, detect_walls
from photoforce.packing import jammed_packing, packing_to_scene
from photoforce.synth import render_frame
from photoforce.tables import CONTACT_COLUMNS

R_SMALL = 20.0
REAL_SCENE = Scene(meters_per_pixel=1e-4, fringe_value=200.0, expected_grains=29,
                   size_classes=(SizeClass("small", 52.0), SizeClass("large", 74.0)))


@functools.cache
def packed_scene(n=160, seed=1):
    """A walled bidisperse jammed packing rendered by a realistic 8-bit camera."""
    scene = Scene(meters_per_pixel=1e-4, fringe_value=200.0, blur_px=0.7,
                  size_classes=(SizeClass("small", R_SMALL), SizeClass("large", 1.4 * R_SMALL)))
    packing = jammed_packing(n, 1e-3, walls=True, seed=seed)
    grains, contacts, info = packing_to_scene(packing, radius_px_small=R_SMALL,
                                              meters_per_pixel=1e-4, fringe_value=200.0)
    frame = render_frame(grains, contacts, scene, (info["height_px"], info["width_px"]),
                         camera=Camera(), seed=seed, walls_px=info["walls_px"])
    return scene, frame


def match(found, truth, reach=3.0):
    """Nearest truth grain of each found grain within reach px: (hit mask, truth index)."""
    dist, k = cKDTree(truth[["x_px", "y_px"]].to_numpy()).query(
        found[["x_px", "y_px"]].to_numpy(), distance_upper_bound=reach)
    return np.isfinite(dist), k


def test_synthetic_packing_is_found_exactly():
    scene, frame = packed_scene()
    walls = detect_walls(frame.particle, scene)
    found = detect_disks(frame.particle, scene, walls=walls)
    truth = frame.grains
    hit, k = match(found, truth)
    assert hit.all() and len(found) == len(truth) and len(set(k)) == len(truth)
    err = np.hypot(found.x_px - truth.x_px.to_numpy()[k], found.y_px - truth.y_px.to_numpy()[k])
    dr = found.r_px - truth.r_px.to_numpy()[k]
    assert np.median(err) < 0.05 and err.max() < 0.2
    # the renderer's dark rim moves the half-level rim inward by ~0.42 px, the same for all
    assert np.abs(dr).max() < 0.5 and np.ptp(dr) < 0.15
    assert (found.size_class.to_numpy() == truth.size_class.to_numpy()[k]).all()
    assert np.allclose(found.x, found.x_px * scene.meters_per_pixel)
    assert {"rim_coverage", "rim_residual_px", "edge"} <= set(found.columns)
    assert not found.edge.any()  # all inside the walls, none cut by the border
    for name, pos in frame.walls_px.items():
        assert walls[name] == pytest.approx(pos, abs=0.5), name


def test_rim_is_the_half_level_crossing_of_a_blurred_step(monkeypatch):
    """Without a dark rim shading the rim estimator has no bias: the half level between
    disk and gap is where the disk's pixel coverage is one half. At a wide blur a small
    one remains (the blur's tail within 3 px beyond the rim lifts the measured gap level,
    and blurring a curved rim moves its half level in by about σ²/2r)."""
    import photoforce.synth as synth

    monkeypatch.setattr(synth, "RIM_SHADE_DEPTH", 0.0)
    rng = np.random.default_rng(5)
    col, row = np.meshgrid(np.arange(4), np.arange(4))
    x = 40 + 75 * col.ravel() + rng.uniform(-0.5, 0.5, 16)
    y = 40 + 75 * row.ravel() + rng.uniform(-0.5, 0.5, 16)
    r = np.where(rng.random(16) < 0.5, 20.0, 28.0) + rng.uniform(-0.5, 0.5, 16)
    contacts = pd.DataFrame({c: pd.Series(dtype=float) for c in CONTACT_COLUMNS}).astype(
        {"contact_id": int, "i": int, "j": int, "wall": str})
    for blur, bias in ((0.7, 0.04), (1.5, 0.2)):
        scene = Scene(meters_per_pixel=1e-4, fringe_value=200.0, blur_px=blur,
                      size_classes=(SizeClass("small", 20.0), SizeClass("large", 28.0)))
        grains = pd.DataFrame({"id": np.arange(16), "x": x * 1e-4, "y": y * 1e-4, "r": r * 1e-4})
        frame = render_frame(grains, contacts, scene, (310, 310),
                             camera=Camera(blur_px=blur, photons=None, read_noise=0.0,
                                           bit_depth=16))
        found = detect_disks(frame.particle, scene)
        dist, k = cKDTree(np.column_stack((x, y))).query(found[["x_px", "y_px"]].to_numpy())
        assert len(found) == 16 and len(set(k)) == 16
        assert dist.max() < 0.03 and np.abs(found.r_px - r[k]).max() < bias, blur


def test_disks_cut_by_the_border_are_flagged():
    scene, frame = packed_scene()
    cut = frame.particle[:, 150:]  # cuts disks at the left border, and the left wall off
    found = detect_disks(cut, scene)
    x_true = frame.grains.x_px.to_numpy() - 150
    r_true = frame.grains.r_px.to_numpy()
    crossing = (x_true > 0) & (x_true < r_true - 2)
    assert crossing.sum() >= 2
    near_border = found[found.x_px < found.r_px]
    assert near_border.edge.all() and len(near_border) >= crossing.sum()
    assert not found[found.x_px > 2 * found.r_px].edge.any()


def test_expected_count_is_a_check_not_a_knob(caplog):
    scene, frame = packed_scene()
    found = detect_disks(frame.particle, scene.replace(expected_grains=len(frame.grains) + 5))
    assert len(found) == len(frame.grains)
    assert found.attrs["expected_grains_ok"] is False
    assert "expects" in caplog.text


def test_blank_image_has_no_disks():
    scene, _ = packed_scene()
    found = detect_disks(np.full((200, 200), 10, np.uint8), scene)
    assert len(found) == 0 and {"x_px", "r_px", "size_class", "edge"} <= set(found.columns)


def test_scene_without_walls_has_none():
    scene, frame = packed_scene()
    assert detect_walls(frame.particle, scene.replace(walls=False)) == {}
    given = {"left": 20.0, "top": 20.0}
    assert detect_walls(frame.particle, scene.replace(wall_positions_px=given)) == given


def real_frame(shared_data):
    from photoforce.io import FrameRef, read_frame

    path = shared_data / "pegs_step09-0001.jpg"
    return read_frame(FrameRef(path.stem, path, path), REAL_SCENE)


def test_real_photo_29_disks_and_walls(shared_data):
    frame = real_frame(shared_data)
    walls = detect_walls(frame.particle, REAL_SCENE)
    found = detect_disks(frame.particle, REAL_SCENE, walls=walls)
    assert len(found) == 29 and found.attrs["expected_grains_ok"]
    counts = found.size_class.value_counts()
    assert counts["large"] == 14 and counts["small"] == 15
    for name, r0 in (("small", 52.0), ("large", 74.0)):
        assert np.abs(found.r_px[found.size_class == name] - r0).max() < 3.0
    # the box: left ≈ 62, right ≈ 805, top ≈ 114 px (faces the disks press against; on the
    # right a dim bar begins at ≈ 810, a soft rim's half-level edge ≈ 4.5 px from it)
    assert 50 < walls["left"] < 66 and 798 < walls["right"] < 812 and 100 < walls["top"] < 118
    assert (found.rim_residual_px < 2.0).all()


@functools.cache
def mismatch_scene(radius, n=120, seed=2):
    """A walled packing drawn by the independent renderer (walls known), r_small = radius."""
    from photoforce.mismatch import Effects, render_mismatch
    scene = Scene(meters_per_pixel=1e-4, fringe_value=200.0, blur_px=0.7, walls=True,
                  size_classes=(SizeClass("small", radius), SizeClass("large", 1.4 * radius)))
    packing = jammed_packing(n, 1e-3, walls=True, seed=seed)
    grains, contacts, info = packing_to_scene(packing, radius_px_small=radius,
                                              meters_per_pixel=1e-4, fringe_value=200.0)
    frame = render_mismatch(grains, contacts, scene, (info["height_px"], info["width_px"]),
                            Effects(), Camera(blur_px=0.7), seed=seed,
                            walls_px=info["walls_px"])
    return scene, frame


@pytest.mark.parametrize("noise", [0.04, 0.08, 0.12])
def test_recall_holds_under_read_noise_in_the_particle_image(noise):
    # the edge threshold was 5 σ of the raw pixels against a smoothed gradient whose noise
    # is 0.14 σ: no disk at all was found at σ ≥ 0.04 of full scale
    from photoforce.detect import detect_frame
    scene, frame = mismatch_scene(30.0)
    rng = np.random.default_rng(3)
    light = frame.particle / 255.0 + rng.normal(0.0, noise, frame.particle.shape)
    particle = np.rint(np.clip(light, 0, 1) * 255).astype(np.uint8)
    found, _ = detect_frame(particle, scene)
    hit, k = match(found, frame.grains)
    assert len(set(k[hit])) >= 0.98 * len(frame.grains)
    assert hit.mean() >= 0.98


@pytest.mark.parametrize("radius", [12.0, 30.0])
def test_wall_faces_sub_pixel_on_known_walls(radius):
    # at r = 12 px a wall corner read as a disk hid two walls, and the faces came out
    # 0.1-0.35 px into the wall (the disks pressed against it pulled the step inward)
    from photoforce.detect import detect_frame
    scene, frame = mismatch_scene(radius)
    found, walls = detect_frame(frame.particle, scene)
    assert set(walls) == set(frame.walls_px)
    for name, pos in frame.walls_px.items():
        assert walls[name] == pytest.approx(pos, abs=0.15), name
    hit, k = match(found, frame.grains)
    assert hit.all() and len(set(k)) == len(frame.grains) == len(found)
    # every loaded wall contact is found valid against those faces
    from photoforce.contacts import find_contacts
    from photoforce.photoelastic import fringe_number
    from photoforce.tables import WALL
    contacts = find_contacts(found, frame.fringe, scene, walls=walls)
    to_found = dict(zip(frame.grains.id.to_numpy()[k], found.id, strict=True))
    t = frame.contacts
    radius = frame.grains.set_index("id").r.loc[t.i].to_numpy()
    strong = t[(t.j == WALL) & (fringe_number(t.f_n, 2 * radius, scene.fringe_value) > 0.1)]
    valid = contacts[contacts.valid & (contacts.j == WALL)]
    assert len(strong) > 20
    assert {(to_found[i], w) for i, w in strong[["i", "wall"]].itertuples(index=False)} <= set(
        zip(valid.i, valid.wall, strict=True))


def test_frame_without_disks_is_a_one_line_error_naming_the_file():
    from photoforce.detect import detect_frame
    from photoforce.errors import InputError
    scene, _ = mismatch_scene(30.0)
    noise = np.random.default_rng(0).integers(0, 40, (300, 400)).astype(np.uint8)
    with pytest.raises(InputError) as err:
        detect_frame(noise, scene, source="frames/empty_0001.png")
    message = str(err.value)
    assert "\n" not in message and message.startswith("frames/empty_0001.png: no disks")
