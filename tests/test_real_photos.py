"""Detection and contacts on the real photographs: framing, PeGS2's list, the lab photos.

The scene files are the ones in ``pipelines/real_scenes/``, written as a user would (radii
by eye, polariscope from the unloaded parts); the hand counts are in its ``expected.csv``.
"""

import functools
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from photoforce.api import reduce_frame
from photoforce.config import load_scene
from photoforce.contacts import find_contacts
from photoforce.detect import detect_frame
from photoforce.io import FrameRef, read_frame
from photoforce.tables import WALL

SCENES = Path(__file__).resolve().parents[1] / "pipelines" / "real_scenes"
CROP_ROW = 20  # pegs_step09-0001.jpg is rows 20–820 of the full frame


@functools.cache
def reduced(path: Path, scene_name: str):
    """(frame, grains, walls, contacts) of one photo with its scene file."""
    scene = load_scene(SCENES / f"{scene_name}.toml")
    frame = read_frame(FrameRef(path.stem, path, path), scene)
    grains, walls = detect_frame(frame.particle, scene)
    return frame, grains, walls, find_contacts(grains, frame.fringe, scene, walls=walls)


def undirected(contacts: pd.DataFrame) -> set:
    """Keys (min id, max id) of grain pairs and (id, wall name) of wall contacts."""
    return {(i, w) if j == WALL else tuple(sorted((i, j)))
            for i, j, w in contacts[["i", "j", "wall"]].itertuples(index=False)}


def test_crop_and_full_frame_give_the_same_answer(shared_data):
    """The full Step09 frame (a pure-black border above and below) and its crop: the same
    noise and levels, the same disks 20 rows apart, the same walls and valid contacts."""
    _, crop, crop_walls, crop_c = reduced(shared_data / "pegs_step09-0001.jpg", "pegs_step09")
    frame, full, full_walls, full_c = reduced(
        shared_data / "real" / "pegs2_step09-0001_full.tif", "pegs2_full")
    assert full.attrs["content_px"] == (CROP_ROW, 820, 0, 900)
    assert len(crop) == len(full) == 29 and (full.edge == crop.edge).all()
    assert np.allclose(full[["x_px", "r_px"]], crop[["x_px", "r_px"]], atol=1e-6)
    assert np.allclose(full.y_px, crop.y_px + CROP_ROW, atol=1e-6)
    assert full_walls.keys() == crop_walls.keys() == {"left", "right", "top", "bottom"}
    for name, face in crop_walls.items():
        assert full_walls[name] == pytest.approx(face + CROP_ROW * (name in ("top", "bottom")))
    for key in ("noise", "lit_threshold", "fringe_amplitude", "gap_limit_px"):
        assert full_c.attrs[key] == pytest.approx(crop_c.attrs[key]), key
    assert full_c.attrs["noise"] > 0.002  # ≈ 1 count: the black border is no data
    assert undirected(full_c[full_c.valid]) == undirected(crop_c[crop_c.valid])
    # not every candidate is valid: the fringe-free disks (top right, bottom middle) have none
    assert 0 < full_c.valid.mean() < 0.8
    for x, y in ((728, 225), (552, 735)):
        idle = full.id[np.hypot(full.x_px - x, full.y_px - y) < 10].item()
        assert not full_c[(full_c.i == idle) | (full_c.j == idle)].valid.any()


def test_crop_and_full_frame_give_the_same_forces(shared_data):
    """Through the whole solve: the same calibration, model terms and forces. A disk
    near the crop's border is fitted as in the full frame (its blur's reach past the disk
    is modelled, not cut), so the crop's calibration does not lose it."""
    crop = reduce_frame(shared_data / "pegs_step09-0001.jpg",
                        load_scene(SCENES / "pegs_step09.toml"), executor="serial")
    full = reduce_frame(shared_data / "real" / "pegs2_step09-0001_full.tif",
                        load_scene(SCENES / "pegs2_full.toml"), executor="serial")
    terms = {name: dict(result.grains.attrs["photometry"]) for name, result in
             (("crop", crop), ("full", full))}
    assert terms["crop"].pop("terms") == terms["full"].pop("terms")
    assert terms["crop"] == pytest.approx(terms["full"])
    assert (crop.grains.flag == full.grains.flag).all()
    assert crop.summary()["solved_share"] >= 0.9
    keys = ["i", "j", "wall"]
    f_crop = crop.contacts.set_index(keys).sort_index()
    f_full = full.contacts.set_index(keys).sort_index()
    assert f_crop.index.equals(f_full.index)
    assert np.allclose(f_crop[["f_n", "f_t"]], f_full[["f_n", "f_t"]], rtol=1e-6,
                       atol=1e-9, equal_nan=True)


def test_contacts_agree_with_pegs2s_list(shared_data):
    """PeGS2's own detection of the full frame: every grain is found within 3 px; every
    contact but one that is valid here is on PeGS2's list (48 of 49: precision 0.98,
    recall 0.75), and those of its list rejected here are its weakest (PeGS2's own G² at
    most 1.64, median 1.3, against a median 2.7 for those kept)."""
    _, grains, _, contacts = reduced(shared_data / "real" / "pegs2_step09-0001_full.tif",
                                     "pegs2_full")
    theirs = pd.read_csv(shared_data / "real" / "pegs2_step09-0001_grains.csv")
    listed = pd.read_csv(shared_data / "real" / "pegs2_step09-0001_contacts.csv")
    dist, near = cKDTree(grains[["x_px", "y_px"]]).query(theirs[["x_px", "y_px"]])
    assert dist.max() < 3.0 and len(set(near)) == 29
    ours = dict(zip(theirs.id, grains.id.to_numpy()[near], strict=True))
    wall_of = {0: "right", 1: "bottom", 2: "left", -1: "top", -2: "left"}
    listed["key"] = [(ours[i], wall_of[int(round(beta / (np.pi / 2)))]) if j < 0
                     else tuple(sorted((ours[i], ours[j])))
                     for i, j, beta in listed[["id", "neighbour", "beta_rad"]].itertuples(
                         index=False)]
    pegs2 = set(listed.key)
    valid = undirected(contacts[contacts.valid])
    precision, recall = len(valid & pegs2) / len(valid), len(valid & pegs2) / len(pegs2)
    assert len(pegs2) == 64 and len(pegs2 & undirected(contacts)) >= 60
    assert precision >= 0.95 and recall >= 0.7, (precision, recall)
    strength = listed.groupby("key").g2.min()
    accepted = np.array([k in valid for k in strength.index])
    assert strength[~accepted].median() < strength[accepted].median() - 1.0


@pytest.mark.parametrize("photo, scene_name, at_least", [
    ("lab_calibration/DSC_0014.jpg", "lab_calibration", 1),
    ("lab_column/DSC_0001.jpg", "lab_column", 4),
    ("lab_column/DSC_0002.jpg", "lab_column", 5),
    ("lab_packing/DSC_0021.jpg", "lab_packing", 18),
])
def test_lab_photos_in_the_single_layout(shared_data, photo, scene_name, at_least):
    """Disks and fringes in one green channel: the disks found against the hand counts
    (``expected.csv``), none twice, and loaded contacts among the candidates."""
    expected = pd.read_csv(SCENES / "expected.csv").set_index("photo")
    count = expected.loc[f"real/{photo}", ["inside", "cut"]].sum()
    frame, grains, _, contacts = reduced(shared_data / "real" / photo, scene_name)
    assert frame.particle is frame.fringe
    assert at_least <= len(grains) <= count + 1
    pairs = cKDTree(grains[["x_px", "y_px"]]).query_pairs(grains.r_px.min())
    assert not pairs  # no disk found twice
    if scene_name == "lab_calibration":  # the jaws press the disk at the top and bottom
        assert set(contacts[contacts.valid].wall) == {"top", "bottom"}
    else:
        assert contacts[contacts.j != WALL].valid.sum() >= 2
