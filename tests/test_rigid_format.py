import numpy as np
import pytest

from photoforce import known_fields as kf
from photoforce import rigid_format as rf
from photoforce import stress
from photoforce.tables import WALL, TableError

MPP = 2.0e-4  # m/px
PREFIX = "DSC05412_solved_Tracke_"


@pytest.fixture(scope="module")
def frame():
    """One frame of the annular test packing, walls dropped (this format has none)."""
    grains, contacts, _ = kf.annulus_tables(frames=1, grains=600, seed=2, negative_frame=None,
                                            failed_frame=None)
    contacts = contacts[contacts["j"] != WALL].drop(columns="frame")
    return grains.drop(columns="frame").assign(id=grains["id"] + 1), contacts.assign(
        i=contacts["i"] + 1, j=contacts["j"] + 1)  # ids 1…N, as RigidLibrary's files


def _matrix(grains, contacts, column):
    index = {g: k for k, g in enumerate(grains["id"])}
    m = np.zeros((len(grains), len(grains)))
    m[[index[i] for i in contacts["i"]], [index[j] for j in contacts["j"]]] = contacts[column]
    return m


def _write(folder, grains, contacts, *, extra=True, abs_matrix=True, prefix=PREFIX):
    cols = grains[["id", "x", "y", "r"]].assign(extra=7.5) if extra else grains[
        ["id", "x", "y", "r"]]
    (folder / f"{prefix}{rf.PARTICLES}").write_text(cols.to_csv(header=False, index=False))
    for name, column in ((rf.NORMAL, "f_n"), (rf.TANGENTIAL, "f_t")):
        np.savetxt(folder / f"{prefix}{name}", _matrix(grains, contacts, column), delimiter=",",
                   fmt="%.10g")
    if abs_matrix:
        np.savetxt(folder / f"{prefix}{rf.ABSOLUTE}",
                   np.hypot(_matrix(grains, contacts, "f_n"), _matrix(grains, contacts, "f_t")),
                   delimiter=",", fmt="%.10g")


def test_matrix_sets_read_back_as_directed_contacts_with_their_stress(tmp_path, frame):
    grains, contacts = frame
    _write(tmp_path, grains, contacts)
    _write(tmp_path, grains.iloc[:10], contacts[contacts["i"].isin(grains["id"][:10])
                                                & contacts["j"].isin(grains["id"][:10])],
           extra=False, abs_matrix=False, prefix="DSC05410_solved_Tracke_")
    frames, labels = rf.read_rigid(tmp_path, meters_per_pixel=MPP)
    assert labels == ["DSC05410_solved_Tracke", "DSC05412_solved_Tracke"]  # natural order
    g, c = frames[1]
    assert g["x"].to_numpy() == pytest.approx(grains["x"].to_numpy() * MPP)
    assert (g["extra"] == 7.5).all() and "extra" not in frames[0][0]
    key = ["i", "j"]
    a = contacts.sort_values(key).reset_index(drop=True)
    b = c.sort_values(key).reset_index(drop=True)
    assert a[key].equals(b[key])
    np.testing.assert_allclose(b[["f_n", "f_t"]], a[["f_n", "f_t"]], rtol=1e-9)
    np.testing.assert_allclose(b["f_abs"], np.hypot(a["f_n"], a["f_t"]), rtol=1e-9)
    assert frames[0][1]["f_abs"].isna().all()
    # β from the line of centres; both rows of a pair share contact_id
    np.testing.assert_allclose(np.cos(b["beta"] - a["beta"]), 1.0, atol=1e-3)
    assert (b.groupby(b[key].min(axis=1) * 10_000 + b[key].max(axis=1))["contact_id"]
            .nunique() == 1).all()
    before = stress.grain_stress(grains.assign(x=grains["x"] * MPP, y=grains["y"] * MPP,
                                               r=grains["r"] * MPP), contacts)
    after = stress.grain_stress(g, c)
    np.testing.assert_allclose(after["gamma"], before["gamma"], rtol=1e-9)


def test_bonds_files_give_both_directions_with_the_same_forces(tmp_path, frame):
    grains, _ = frame
    g = grains.iloc[:4][["id", "x", "y", "r"]]
    (tmp_path / f"{PREFIX}{rf.PARTICLES}").write_text(g.to_csv(header=False, index=False))
    (tmp_path / f"{PREFIX}{rf.BONDS}").write_text(
        "1.0 0.0 0.0 -2.5e-03 9.0e-02\n3 2 1 1e-3   4e-2\n")
    (frames, _) = rf.read_rigid(tmp_path, meters_per_pixel=MPP)
    c = frames[0][1].set_index(["i", "j"])
    first, second = g["id"].iloc[1], g["id"].iloc[0]
    assert c.loc[(first, second), "f_n"] == c.loc[(second, first), "f_n"] == 0.09
    assert c.loc[(first, second), "f_t"] == c.loc[(second, first), "f_t"] == -0.0025
    assert c.loc[(g["id"].iloc[3], g["id"].iloc[2]), "bond_flag"] == 1
    assert len(c) == 4


@pytest.mark.parametrize("what, change, message", [
    ("normal", lambda m: m[:, :-1], "expected 5 comma-separated values, got 4"),
    ("normal", lambda m: m[:-1], "4 rows of 5 values, expected 5 × 5"),
    ("tangential", lambda m: m + np.eye(len(m)), "particle row 1 in contact with itself"),
])
def test_malformed_matrices_are_one_line_errors(tmp_path, frame, what, change, message):
    grains, contacts = frame
    small = grains.iloc[:5]
    _write(tmp_path, small, contacts.iloc[:0])
    name = {"normal": rf.NORMAL, "tangential": rf.TANGENTIAL}[what]
    path = tmp_path / f"{PREFIX}{name}"
    np.savetxt(path, change(np.loadtxt(path, delimiter=",", ndmin=2)), delimiter=",")
    with pytest.raises(TableError) as err:
        rf.read_rigid(tmp_path, meters_per_pixel=MPP)
    assert message in str(err.value) and name in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("bonds, message", [
    ("0 7 0 0 1\n", "particle row out of range 0..3"),
    ("1 1 0 0 1\n", "in contact with itself"),
    ("0 1 0 0 1\n1 0 0 0 1\n", ":2: contact listed twice"),
    ("0 1 0 x 1\n", ":1: not a number"),
    ("0 1 0 1\n", ":1: expected 5 values, got 4"),
])
def test_malformed_bonds_name_the_line(tmp_path, frame, bonds, message):
    g = frame[0].iloc[:4][["id", "x", "y", "r"]]
    (tmp_path / f"{PREFIX}{rf.PARTICLES}").write_text(g.to_csv(header=False, index=False))
    (tmp_path / f"{PREFIX}{rf.BONDS}").write_text(bonds)
    with pytest.raises(TableError, match=message):
        rf.read_rigid(tmp_path, meters_per_pixel=MPP)


def test_missing_and_odd_files_are_named(tmp_path):
    with pytest.raises(TableError, match="no \\*ParticleData.dlm files"):
        rf.read_rigid(tmp_path, meters_per_pixel=MPP)
    (tmp_path / f"{PREFIX}{rf.PARTICLES}").write_text("1,2,3\n")
    with pytest.raises(TableError, match="no forces beside it"):
        rf.find_rigid_sets(tmp_path)
    (tmp_path / f"{PREFIX}{rf.BONDS}").write_text("")
    with pytest.raises(TableError, match="expected 4 or 5 comma-separated values"):
        rf.read_rigid(tmp_path, meters_per_pixel=MPP)
