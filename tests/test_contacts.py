"""Contacts: geometry candidates validated by G², against the true contacts of a packing."""


import cv2
import numpy as np
import pandas as pd
from test_detect import REAL_SCENE, match, packed_scene, real_frame

from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.contacts import find_contacts
from photoforce.detect import detect_disks, detect_walls
from photoforce.mismatch import Effects, render_mismatch
from photoforce.photoelastic import force_from_fringes, fringe_number
from photoforce.synth import render_frame
from photoforce.tables import WALL, check_contacts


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
    assert found.attrs["lit_threshold"] > found.attrs["noise"] > 0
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


def chain_scene(fringes, polariscope, radius=40.0):
    """Disks 0–1–2 in a row squeezed by walls with a force of ``fringes`` fringes (each
    contact), and disk 3 resting on disk 1 with no force: scene, grains, contacts, shape."""
    scene = Scene(meters_per_pixel=1e-4, fringe_value=200.0, blur_px=0.7, walls=False,
                  polariscope=polariscope, size_classes=(SizeClass("disk", radius),))
    m = 1.5 * radius
    x = np.array([m, m + 2 * radius, m + 4 * radius, m + 2 * radius])
    y = np.array([m + 2 * radius] * 3 + [m])
    grains = pd.DataFrame({"id": range(4), "x": x * 1e-4, "y": y * 1e-4, "r": radius * 1e-4})
    f = float(force_from_fringes(fringes, 2 * radius * 1e-4, 200.0))
    rows = [(0, 0, -1, "left", np.pi, f), (1, 0, 1, "", 0.0, f), (1, 1, 0, "", np.pi, f),
            (2, 1, 2, "", 0.0, f), (2, 2, 1, "", np.pi, f), (3, 2, -1, "right", 0.0, f),
            (4, 1, 3, "", -np.pi / 2, 0.0), (4, 3, 1, "", np.pi / 2, 0.0)]
    contacts = pd.DataFrame(rows, columns=["contact_id", "i", "j", "wall", "beta", "f_n"])
    return scene, grains, contacts.assign(f_t=0.0), (int(m + 3.5 * radius), int(2 * m + 4 * radius))


def test_contact_evidence_does_not_fall_with_load():
    """0.1 to 20 fringes at a contact, dark and bright field, rendered by synth (the solver's
    model) and by the mismatch renderer (gamma, source bandwidth, JPEG, wider blur): the lit
    share of the evidence square never falls with load and keeps the contact valid, where
    G² peaks near one fringe and then falls (dense fringes wash out to I0/2)."""
    loads = [0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 20.0]
    for polariscope in ("dark", "bright"):
        for render in ("synth", "mismatch"):
            lit, g2 = [], []
            for load in loads:
                scene, grains, contacts, shape = chain_scene(load, polariscope)
                if render == "synth":
                    frame = render_frame(grains, contacts, scene, shape, camera=Camera(), seed=1)
                else:
                    frame = render_mismatch(grains, contacts, scene, shape,
                                            Effects(gamma=2.2, bandwidth=0.05, jpeg=90),
                                            camera=Camera(blur_px=1.0), seed=1)
                found = find_contacts(frame.grains, frame.fringe, scene)
                loaded = found[(found.i == 1) & (found.j == 2)].iloc[0]
                idle = found[(found.i == 1) & (found.j == 3)].iloc[0]  # no force: never valid
                assert loaded.valid == (load > 0) and not idle.valid, (polariscope, render, load)
                assert idle.lit_j < 0.5 * scene.detect.contact_share  # the idle side: dark
                lit.append(loaded.lit_i)
                g2.append(loaded.g2_i)
            lit = np.array(lit)
            assert lit[0] == 0.0 and (lit[1:] >= scene.detect.contact_share).all()
            assert (np.diff(lit) >= -0.05).all(), (polariscope, render, lit)
            assert g2[-1] < np.max(g2) / 3, (polariscope, render, g2)  # why G² is not the test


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
    assert out.stat().st_size > 10_000
