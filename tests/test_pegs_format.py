import numpy as np
import pandas as pd
import pytest

from photoforce import correlation, pegs_format, stress
from photoforce.tables import WALL, TableError

MPP = 2.0e-4  # m/px

# rows in PeGS's own layout (PeGS2 testdata style: tracked ids, edge flags ±1, ±2)
POSITIONS = """\
1,1,100.0,100.0,50,-2
1,2,200.0,100.0,50,1
1,3,150.0,186.6025403784439,50,0
2,1,100.5,100.0,50,-1
2,2,200.0,100.0,50,0
2,3,150.0,186.6025403784439,50,2
"""
ADJACENCY = """\
1,1,2,0.01,0.5
1,2,1,0.01,0.5
1,1,3,-0.02,0.3
1,3,1,-0.02,0.3
1,2,3,0,0.4
1,1,-1,0,0.25
1,2,-1,0.005,0.6
2,1,2,0,0.7
2,3,-1,0,0.9
"""


def _write(tmp_path, positions=POSITIONS, adjacency=ADJACENCY):
    (tmp_path / "particle_positions.txt").write_text(positions)
    (tmp_path / "Adjacency_list.txt").write_text(adjacency)
    return pegs_format.find_pegs_files(tmp_path)


def test_reads_pegs_rows_with_our_conventions(tmp_path):
    grains, contacts = pegs_format.read_pegs(*_write(tmp_path), meters_per_pixel=MPP)
    assert len(grains) == 6 and set(grains["frame"]) == {1, 2}
    g = grains[(grains["frame"] == 1) & (grains["id"] == 1)].iloc[0]
    assert g["x"] == pytest.approx(100 * MPP) and g["r"] == pytest.approx(50 * MPP)
    assert g["edge"] and g["pegs_edge"] == -2
    c = contacts.set_index(["frame", "i", "j"])
    assert c.loc[(1, 1, 2), "beta"] == pytest.approx(0.0)
    assert c.loc[(1, 2, 1), "beta"] == pytest.approx(np.pi)
    assert c.loc[(1, 1, 3), "beta"] == pytest.approx(np.pi / 3)  # y down: towards +y
    assert c.loc[(1, 1, 2), "contact_id"] == c.loc[(1, 2, 1), "contact_id"]
    assert c.loc[(1, 1, 2), "f_n"] == 0.5 and c.loc[(1, 1, 3), "f_t"] == -0.02
    # wall rows: the wall is named by the particle's edge flag
    assert c.loc[(1, 1, WALL), "wall"] == "top" and c.loc[(1, 1, WALL), "beta"] == -np.pi / 2
    assert c.loc[(1, 2, WALL), "wall"] == "right" and c.loc[(1, 2, WALL), "beta"] == 0.0
    assert c.loc[(2, 3, WALL), "wall"] == "bottom"
    flipped = pegs_format.read_pegs(*_write(tmp_path), meters_per_pixel=MPP,
                                    tangential_sign=-1.0)[1]
    np.testing.assert_allclose(flipped["f_t"], -contacts["f_t"])


def test_pegs_data_run_end_to_end_through_stress_and_correlation(tmp_path):
    grains, contacts = pegs_format.read_pegs(*_write(tmp_path), meters_per_pixel=MPP)
    table = stress.grain_stress(grains, contacts)
    one = table[(table["frame"] == 1) & (table["id"] == 1)].iloc[0]
    # Γ_1 = R (0.5 + 0.3 + 0.25)
    assert one["gamma"] == pytest.approx(50 * MPP * 1.05)
    totals = stress.frame_stress(table)
    assert totals["frame"].tolist() == [1, 2]
    sf = correlation.structure_factor(table[table["frame"] == 1], window=(0, 0, 0.06, 0.06),
                                      shape=(8, 8))
    assert np.isfinite(sf.s).sum() == 63


def test_round_trip_of_a_walled_packing(tmp_path):
    packing = pytest.importorskip("photoforce.packing")
    p = packing.jammed_packing(32, 1e-3, walls=True, seed=4)
    grains = p.grains.assign(x=p.grains["x"] * 0.01, y=p.grains["y"] * 0.01,
                             r=p.grains["r"] * 0.01)  # metres
    contacts = p.contacts.drop(columns=["x", "y", "overlap"])
    contacts = contacts[~contacts["i"].isin(contacts.loc[contacts["j"] == WALL, "i"]
                                            .value_counts().loc[lambda v: v > 1].index)]
    paths = pegs_format.write_pegs(tmp_path, grains, contacts, meters_per_pixel=MPP)
    back_g, back_c = pegs_format.read_pegs(*paths, meters_per_pixel=MPP)
    np.testing.assert_allclose(back_g[["x", "y", "r"]], grains[["x", "y", "r"]], rtol=1e-12)
    assert back_g["id"].tolist() == grains["id"].tolist()
    key = ["i", "j"]
    a = contacts.sort_values(key).reset_index(drop=True)
    b = back_c.sort_values(key).reset_index(drop=True)
    assert a[key + ["wall"]].equals(b[key + ["wall"]])
    np.testing.assert_allclose(b[["f_n", "f_t"]], a[["f_n", "f_t"]], rtol=0, atol=0)
    # β from the line of centres: the packing's contacts lie on it
    np.testing.assert_allclose(np.cos(b["beta"] - a["beta"]), 1.0, atol=1e-12)
    pairs = b[b["j"] != WALL]
    pair_key = [pairs[["i", "j"]].min(axis=1), pairs[["i", "j"]].max(axis=1)]
    assert (pairs.groupby(pair_key)["contact_id"].nunique() == 1).all()
    assert b["contact_id"].nunique() == a["contact_id"].nunique()
    before = stress.grain_stress(grains, contacts)
    after = stress.grain_stress(back_g, back_c)
    np.testing.assert_allclose(after["gamma"], before["gamma"], rtol=1e-12)
    np.testing.assert_allclose(after["tau"], before["tau"], rtol=1e-9, atol=1e-15)


def test_writer_refuses_what_pegs_cannot_hold(tmp_path):
    grains = pd.DataFrame({"id": [0], "x": [0.01], "y": [0.01], "r": [0.005]})
    contacts = pd.DataFrame({"contact_id": [0, 1], "i": [0, 0], "j": [WALL, WALL],
                             "wall": ["left", "top"], "beta": [np.pi, -np.pi / 2],
                             "f_n": [1.0, 1.0], "f_t": [0.0, 0.0]})
    with pytest.raises(ValueError, match="more than one wall contact"):
        pegs_format.write_pegs(tmp_path, grains, contacts, meters_per_pixel=MPP)


@pytest.mark.parametrize("which, text, message", [
    ("adjacency", ADJACENCY + "1,3,2,0.1\n", "Adjacency_list.txt:10: expected 5"),
    ("adjacency", ADJACENCY.replace("0.4", "abc"), "Adjacency_list.txt:5: not a number"),
    ("adjacency", ADJACENCY.replace("0.4", "NaN"), "Adjacency_list.txt:5: non-finite"),
    ("adjacency", ADJACENCY + "1,3,9,0,0.1\n", "Adjacency_list.txt:10: particle 9 is not"),
    ("adjacency", ADJACENCY + "1,3,-1,0,0.1\n", "Adjacency_list.txt:10: wall contact on "
                                                "particle 3, whose edge flag is 0"),
    ("adjacency", ADJACENCY + "1,1,2,0,0.1\n", "Adjacency_list.txt:10: contact 1-2 repeats "
                                               "line 1"),
    ("adjacency", "", "Adjacency_list.txt: no data rows"),
    ("positions", POSITIONS.replace("1,2,200.0", "1,2.5,200.0"),
     "particle_positions.txt:2: column 2 must be an integer"),
    ("positions", POSITIONS.replace(",50,0\n", ",-5,0\n", 1),
     "particle_positions.txt:3: radius must be > 0"),
    ("positions", POSITIONS.replace(",50,1", ",50,3"), "particle_positions.txt:2: edge flag"),
    ("positions", POSITIONS + "2,3,1,1,50,0\n", "particle_positions.txt:7: particle 3 appears "
                                                "twice"),
])
def test_malformed_rows_name_file_and_line(tmp_path, which, text, message):
    if which == "adjacency":
        paths = _write(tmp_path, adjacency=text)
    else:
        paths = _write(tmp_path, positions=text)
    with pytest.raises(TableError) as err:
        pegs_format.read_pegs(*paths, meters_per_pixel=MPP)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_files_are_named(tmp_path):
    with pytest.raises(TableError, match="particle_positions.txt, centers_tracked.txt"):
        pegs_format.find_pegs_files(tmp_path)
    (tmp_path / "centers_tracked.txt").write_text(POSITIONS)
    with pytest.raises(TableError, match="Adjacency_list.txt not found"):
        pegs_format.find_pegs_files(tmp_path)


def test_blank_lines_and_windows_line_ends_read_the_same(tmp_path):
    plain = pegs_format.read_pegs(*_write(tmp_path), meters_per_pixel=MPP)
    odd = tmp_path / "odd"
    odd.mkdir()
    (odd / "particle_positions.txt").write_bytes(
        ("\n  \n" + POSITIONS.replace("\n", "\r\n")).encode())
    (odd / "Adjacency_list.txt").write_text(ADJACENCY.replace("1,2,3,0,0.4\n",
                                                              "1,2,3,0,0.4\n\n\t\n"))
    again = pegs_format.read_pegs(*pegs_format.find_pegs_files(odd), meters_per_pixel=MPP)
    for a, b in zip(plain, again, strict=True):
        pd.testing.assert_frame_equal(a, b)
    (odd / "Adjacency_list.txt").write_text(ADJACENCY + "\n\n1,3,2,0.1\n")
    with pytest.raises(TableError, match="Adjacency_list.txt:12: expected 5"):
        pegs_format.read_pegs(*pegs_format.find_pegs_files(odd), meters_per_pixel=MPP)
