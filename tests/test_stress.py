import numpy as np
import pandas as pd
import pytest

from photoforce import stress
from photoforce.tables import WALL, TableError


def _contacts(rows):
    """Directed contact table from (contact_id, i, j, wall, beta, f_n, f_t) tuples."""
    return pd.DataFrame(rows, columns=["contact_id", "i", "j", "wall", "beta", "f_n", "f_t"])


def _random_network(seed=0, n=40):
    """Random grains with a random directed contact table (reciprocal pairs, some walls)."""
    rng = np.random.default_rng(seed)
    grains = pd.DataFrame({"id": np.arange(n) + 10, "x": rng.uniform(0, 10, n),
                           "y": rng.uniform(0, 10, n), "r": rng.uniform(0.4, 0.7, n)})
    rows, cid = [], 0
    for a in range(n):
        for b in rng.choice(n, 3, replace=False):
            if a == b:
                continue
            d = grains.loc[b, ["x", "y"]].to_numpy() - grains.loc[a, ["x", "y"]].to_numpy()
            beta = np.arctan2(d[1], d[0])
            fn, ft = rng.uniform(0.1, 2.0), rng.uniform(-0.5, 0.5)
            ia, ib = a + 10, b + 10
            rows += [(cid, ia, ib, "", beta, fn, ft), (cid, ib, ia, "", beta + np.pi, fn, ft)]
            cid += 1
    rows.append((cid, 10, WALL, "left", np.pi, 1.5, 0.2))
    return grains, _contacts(rows)


def test_brazilian_grain_between_two_walls():
    r, p = 0.01, 3.0
    grains = pd.DataFrame({"id": [0], "x": [0.0], "y": [0.0], "r": [r]})
    contacts = _contacts([(0, 0, WALL, "left", np.pi, p, 0.0), (1, 0, WALL, "right", 0.0, p, 0.0)])
    row = stress.grain_stress(grains, contacts).iloc[0]
    assert row["sxx"] == pytest.approx(2 * r * p)
    assert abs(row["syy"]) < 1e-15 and abs(row["sxy"]) < 1e-15
    assert row["gamma"] == pytest.approx(2 * r * p)
    assert row["tau"] == pytest.approx(2 * r * p)
    assert row["angle"] == pytest.approx(0.0)
    assert row["n_contacts"] == 2


def test_triangular_lattice_is_isotropic_with_six_contacts():
    a, f, nx, ny = 1.0, 0.7, 6, 6
    pts = [((i + 0.5 * (j % 2)) * a, j * a * np.sqrt(3) / 2) for j in range(ny) for i in range(nx)]
    grains = pd.DataFrame({"id": np.arange(len(pts)), "x": [p[0] for p in pts],
                           "y": [p[1] for p in pts], "r": a / 2})
    box = np.array([nx * a, ny * a * np.sqrt(3) / 2])
    xy = grains[["x", "y"]].to_numpy()
    rows = []
    for i in range(len(xy)):
        d = xy - xy[i]
        d -= box * np.round(d / box)
        for j in np.flatnonzero(np.abs(np.hypot(d[:, 0], d[:, 1]) - a) < 1e-9):
            rows.append((min(i, j) * 1000 + max(i, j), i, j, "", np.arctan2(d[j, 1], d[j, 0]),
                         f, 0.0))
    table = stress.grain_stress(grains, _contacts(rows), box=tuple(box))
    assert (table["n_contacts"] == 6).all()
    np.testing.assert_allclose(table["gamma"], 6 * (a / 2) * f, rtol=1e-12)
    assert np.abs(table["tau"]).max() < 1e-12
    total = stress.frame_stress(table).iloc[0]
    assert total["gamma_per_grain"] == pytest.approx(3 * a * f)
    assert abs(total["tau_over_gamma"]) < 1e-12


def test_contact_points_give_the_lever_arm_and_use_minimum_image():
    grains, contacts = _random_network()
    base = stress.grain_stress(grains, contacts)
    g = grains.set_index("id").loc[contacts["i"]]
    box = (10.0, 10.0)
    shrink = 0.9  # contact point nearer the centre than R: a different, checkable arm
    with_points = contacts.assign(
        x=np.mod(g["x"].to_numpy() + shrink * g["r"].to_numpy() * np.cos(contacts["beta"]), 10),
        y=np.mod(g["y"].to_numpy() + shrink * g["r"].to_numpy() * np.sin(contacts["beta"]), 10))
    table = stress.grain_stress(grains, with_points, box=box)
    np.testing.assert_allclose(table["gamma"], shrink * base["gamma"], rtol=1e-12)
    np.testing.assert_allclose(table["tau"], shrink * base["tau"], rtol=1e-12)


def test_invariants_unchanged_by_rotation_and_translation():
    grains, contacts = _random_network(seed=3)
    base = stress.grain_stress(grains, contacts)
    theta, shift = 0.7, np.array([3.2, -1.5])
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    xy = grains[["x", "y"]].to_numpy() @ rot.T + shift
    moved = grains.assign(x=xy[:, 0], y=xy[:, 1])
    turned = contacts.assign(beta=contacts["beta"] + theta)
    table = stress.grain_stress(moved, turned)
    for col in ("gamma", "tau", "s1", "s2"):
        np.testing.assert_allclose(table[col], base[col], rtol=1e-10, atol=1e-12)
    before, after = stress.frame_stress(base).iloc[0], stress.frame_stress(table).iloc[0]
    for col in ("gamma", "tau", "tau_over_gamma"):
        assert after[col] == pytest.approx(before[col], rel=1e-10)
    np.testing.assert_allclose(stress.stress_tensor(after),
                               rot @ stress.stress_tensor(before) @ rot.T, atol=1e-10)


@pytest.mark.parametrize("friction", [0.0, 0.5])
def test_periodic_packing_sigma_matches_the_packing_virial(friction):
    packing_module = pytest.importorskip("photoforce.packing")
    p = packing_module.jammed_packing(64, 1e-3, friction=friction, seed=2)
    table = stress.grain_stress(p.grains, p.contacts, box=p.box)
    total = stress.frame_stress(table).iloc[0]
    symmetric = 0.5 * (p.stress + p.stress.T)  # frictional: torque balance to ~1e-7 only
    np.testing.assert_allclose(stress.stress_tensor(total), symmetric, rtol=1e-9, atol=1e-15)
    assert total["gamma"] / (p.box[0] * p.box[1]) == pytest.approx(p.pressure, rel=1e-9)
    assert total["tau"] == pytest.approx(p.tau, rel=1e-6, abs=1e-12)
    # torque balance of every grain makes each Σ_i symmetric
    assert np.abs(table["sxy"] - table["syx"]).max() < 1e-6 * table["gamma"].max()
    z = stress.mean_contact_number(p.grains, p.contacts, min_contacts=3 if friction == 0 else 2)
    assert z == pytest.approx(p.z)


def test_contact_numbers_remove_rattlers_iteratively():
    # 0 has three contacts, but two of them are with 1 and 2, which have only 2 each
    grains = pd.DataFrame({"id": range(4), "x": [0, 1, 0, 5.0], "y": [0, 0, 1, 5.0], "r": 0.5})
    rows = [(0, 0, 1, "", 0.0, 1.0, 0.0), (0, 1, 0, "", np.pi, 1.0, 0.0),
            (1, 0, 2, "", np.pi / 2, 1.0, 0.0), (1, 2, 0, "", -np.pi / 2, 1.0, 0.0),
            (2, 1, 2, "", 2.4, 1.0, 0.0), (2, 2, 1, "", -0.8, 1.0, 0.0),
            (3, 0, WALL, "left", np.pi, 1.0, 0.0)]
    z = stress.contact_numbers(grains, _contacts(rows), min_contacts=3)
    assert z["rattler"].tolist() == [True, True, True, True]
    z = stress.contact_numbers(grains, _contacts(rows), min_contacts=2)
    assert z["rattler"].tolist() == [False, False, False, True]
    assert z["z"].tolist() == [3, 2, 2, 0]
    with pytest.raises(ValueError, match="every grain is a rattler"):
        stress.mean_contact_number(grains, _contacts(rows), min_contacts=3)


def test_frames_are_handled_separately():
    grains, contacts = _random_network(seed=1)
    both_g = pd.concat([grains.assign(frame=1), grains.assign(frame=2)], ignore_index=True)
    both_c = pd.concat([contacts.assign(frame=1), contacts.assign(frame=2, f_n=2 * contacts.f_n,
                                                                  f_t=2 * contacts.f_t)])
    totals = stress.frame_stress(stress.grain_stress(both_g, both_c))
    assert totals["frame"].tolist() == [1, 2]
    assert totals["gamma"].iloc[1] == pytest.approx(2 * totals["gamma"].iloc[0])


def test_bad_input_is_a_one_line_error():
    grains, contacts = _random_network()
    none = stress.grain_stress(grains, contacts.iloc[:0])  # no contacts: no stress
    assert (none["gamma"] == 0).all() and (none["n_contacts"] == 0).all()
    with pytest.raises(TableError, match="lacks column"):
        stress.grain_stress(grains, contacts.drop(columns="f_t"))
    with pytest.raises(TableError, match="grain table is empty"):
        stress.grain_stress(grains.iloc[:0], contacts)
    with pytest.raises(TableError, match="unknown grain id"):
        stress.grain_stress(grains[grains["id"] != 12], contacts)
    bad = contacts.copy()
    bad.loc[3, "f_n"] = np.nan
    with pytest.raises(TableError, match="non-finite") as err:
        stress.grain_stress(grains, bad)
    assert "\n" not in str(err.value)
    with pytest.raises(TableError, match="frame column"):
        stress.grain_stress(grains.assign(frame=1), contacts)


def test_measured_stress_of_a_grain_whose_neighbour_is_unmeasured():
    """Grain 0 (all valid contacts solved) touches grain 1 (an unsolved wall contact)."""
    grains = pd.DataFrame({"id": [0, 1], "x": [0.0, 2.0], "y": [0.0, 0.0], "r": [1.0, 1.0]})
    contacts = pd.DataFrame({
        "contact_id": [0, 0, 1, 2], "i": [0, 1, 0, 1], "j": [1, 0, -1, -1],
        "wall": ["", "", "left", "right"], "beta": [0.0, np.pi, np.pi, 0.0],
        "f_n": [1.0, 1.0, 1.0, np.nan], "f_t": [0.0, 0.0, 0.0, np.nan],
        "valid": [True, True, True, True], "solved": [True, True, True, False],
    })
    out, whole = stress.measured_stress(grains, contacts)
    assert list(out["stress_valid"]) == [True, False]
    assert out.loc[0, "gamma"] == pytest.approx(2.0) and np.isnan(out.loc[1, "gamma"])
    assert whole["n_grains"].iloc[0] == 1 and whole["gamma"].iloc[0] == pytest.approx(2.0)
    # a rejected candidate is no contact: it does not make grain 1 unmeasured
    rejected = contacts.assign(valid=[True, True, True, False])
    out, whole = stress.measured_stress(grains, rejected)
    assert list(out["stress_valid"]) == [True, True]
    assert whole["gamma"].iloc[0] == pytest.approx(2.0 + 1.0)  # grain 1: its one valid contact
