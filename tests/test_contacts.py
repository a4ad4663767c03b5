"""Contacts: geometry candidates validated by G², against the true contacts of a packing."""

import shutil

import cv2
import numpy as np
import pandas as pd
from test_detect import REAL_SCENE, match, packed_scene, real_frame

from photoforce.contacts import find_contacts
from photoforce.detect import detect_disks, detect_walls
from photoforce.photoelastic import fringe_number
from photoforce.tables import WALL, check_contacts

DOCS = __import__("pathlib").Path(__file__).resolve().parents[1] / "docs"


def contact_keys(table, id_map=None):
    """Undirected keys of a contact table: (min id, max id) or (grain id, wall name)."""
    ids = (lambda g: id_map.get(g, -2)) if id_map is not None else (lambda g: g)
    keys = set()
    for i, j, wall in table[["i", "j", "wall"]].itertuples(index=False):
        keys.add((ids(i), wall) if j == WALL else tuple(sorted((ids(i), ids(j)))))
    return keys


def test_contacts_of_a_packing_f1():
    scene, frame = packed_scene()
    walls = detect_walls(frame.particle, scene)
    grains = detect_disks(frame.particle, scene, walls=walls)
    found = find_contacts(grains, frame.fringe, scene, walls=walls)
    check_contacts(found, grains, forces=False)
    assert {"g2_i", "g2_j", "valid", "x_px", "y_px", "x", "y"} <= set(found.columns)
    pairs = found[found.j != WALL]
    assert (pairs.groupby("contact_id").size() == 2).all()
    hit, k = match(grains, frame.grains)
    id_map = dict(zip(grains.id, frame.grains.id.to_numpy()[k], strict=True))
    truth = frame.contacts
    radius = frame.grains.set_index("id").r.loc[truth.i].to_numpy()
    strong = contact_keys(truth[fringe_number(truth.f_n, 2 * radius, scene.fringe_value) > 0.1])
    valid = contact_keys(found[found.valid], id_map)
    tp = len(strong & valid)
    fp = len(valid - contact_keys(truth))
    precision, recall = tp / (tp + fp), tp / len(strong)
    # issue target F1 >= 0.98; this scene gives 0.993 (296 found of 296, 4 false: pairs
    # whose fitted rims are as close as touching ones), the 1228-disk benchmark 0.998
    assert recall == 1.0 and 2 * precision * recall / (precision + recall) >= 0.99
    assert strong <= contact_keys(found, id_map)  # every real contact is a candidate
    assert found.attrs["g2_threshold"] > found.attrs["g2_noise"] > 0
    # near misses stay in the table, invalid, with their evidence
    limit = found.attrs["gap_limit_px"]
    assert found.attrs["gap_touching_px"] < limit < found.attrs["gap_touching_px"] + 0.5
    far = pairs[pairs.gap_px > limit]
    assert len(far) > 0 and not far.valid.any() and far[["g2_i", "g2_j"]].notna().all().all()
    assert (pairs[pairs.valid].gap_px <= limit).all()
    # angles: both rows of a grain pair point at each other
    both = pairs.sort_values(["contact_id", "i"]).beta.to_numpy().reshape(-1, 2)
    assert np.allclose(np.cos(both[:, 0] - both[:, 1]), -1)


def test_unloaded_scene_has_no_valid_contact():
    scene, frame = packed_scene()
    grains = detect_disks(frame.particle, scene)
    dark = np.full_like(frame.fringe, 10)  # no fringes: only the camera's offset and noise
    dark = dark + np.random.default_rng(0).integers(0, 3, dark.shape).astype(dark.dtype)
    found = find_contacts(grains, dark, scene)
    assert len(found) > 0 and not found.valid.any()


def draw_overlay(rgb: np.ndarray, grains: pd.DataFrame, contacts: pd.DataFrame, walls):
    """Disks (green small / red large), valid contacts (yellow dots, lines) and walls (cyan)."""
    image = np.ascontiguousarray(rgb[..., ::-1])
    for g in grains.itertuples():
        colour = (0, 220, 0) if g.size_class == "small" else (0, 0, 255)
        cv2.circle(image, (round(g.x_px), round(g.y_px)), round(g.r_px), colour, 2)
        cv2.putText(image, str(g.id), (round(g.x_px) - 8, round(g.y_px) + 5),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    xy = grains.set_index("id")[["x_px", "y_px"]]
    for c in contacts[contacts.valid].itertuples():
        centre = xy.loc[c.i]
        cv2.line(image, (round(centre.x_px), round(centre.y_px)), (round(c.x_px), round(c.y_px)),
                 (0, 255, 255), 1)
        cv2.circle(image, (round(c.x_px), round(c.y_px)), 4, (0, 255, 255), -1)
    for name, pos in walls.items():
        h, w = image.shape[:2]
        a, b = ((round(pos), 0), (round(pos), h)) if name in ("left", "right") else \
            ((0, round(pos)), (w, round(pos)))
        cv2.line(image, a, b, (255, 255, 0), 1)
    return image


def test_real_photo_contacts_overlay(shared_data, artifacts):
    frame = real_frame(shared_data)
    walls = detect_walls(frame.particle, REAL_SCENE)
    grains = detect_disks(frame.particle, REAL_SCENE, walls=walls)
    found = find_contacts(grains, frame.fringe, REAL_SCENE, walls=walls)
    n_pairs = found[(found.j != WALL) & found.valid].contact_id.nunique()
    n_walls = int(((found.j == WALL) & found.valid).sum())
    # 29 disks in a box: most touch 3–5 neighbours, not every contact is loaded
    assert 20 <= n_pairs <= 60 and n_walls >= 4
    rgb = cv2.imread(str(shared_data / "pegs_step09-0001.jpg"))[..., ::-1]
    out = artifacts / "pegs_contacts_overlay.png"
    cv2.imwrite(str(out), draw_overlay(rgb, grains, found, walls))
    DOCS.mkdir(exist_ok=True)
    shutil.copyfile(out, DOCS / "pegs_contacts_overlay.png")
    assert out.stat().st_size > 10_000
