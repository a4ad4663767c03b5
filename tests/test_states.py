import numpy as np
import pandas as pd
import pytest

from photoforce import known_fields as kf
from photoforce import states as st
from photoforce import windows as wi
from photoforce.tables import WALL

MU = 0.5


@pytest.fixture(scope="module")
def ring():
    """Six frames of an annular cell (about 900 grains), frame 2 with negative forces."""
    grains, contacts, info = kf.annulus_tables(frames=6, grains=900, seed=4, negative_frame=2,
                                               failed_frame=None)
    frames = [(g.drop(columns="frame"), contacts[contacts["frame"] == f].drop(columns="frame"))
              for f, g in grains.groupby("frame")]
    return frames, info


def test_frame_qc_counts_the_faults_and_excludes_on_request(ring):
    (grains, contacts), _ = ring[0][0], ring[1]
    qc = st.frame_qc(grains, contacts, friction=MU, label="1", number=1)
    f_n, f_t = contacts["f_n"], contacts["f_t"]
    assert qc.qc["n_fn_nonpositive"] == int((f_n <= 0).sum()) > 0
    assert qc.qc["n_coulomb"] == int(((f_n > 0) & (f_t.abs() > MU * f_n * (1 + 1e-9))).sum()) > 0
    assert qc.qc["max_ft_over_fn"] == pytest.approx(2 * MU)
    assert qc.ok and qc.qc["n_excluded"] == 0
    # measured: every grain not at a wall (the edge grains' wall forces stop them)
    assert len(qc.table) == int((~grains["edge"]).sum())
    bad = contacts.loc[f_n <= 0, "i"]
    strict = st.frame_qc(grains, contacts, friction=MU, exclude=("nonpositive", "coulomb"))
    excluded = set(strict.table.loc[strict.table["excluded"], "id"])
    assert set(bad[~grains.set_index("id").loc[bad, "edge"].to_numpy()]) <= excluded
    assert strict.qc["gamma_total"] == pytest.approx(qc.qc["gamma_total"])  # all measured
    assert strict.table.loc[~strict.table["excluded"], "gamma"].sum() < qc.qc["gamma_total"]
    with pytest.raises(ValueError, match="unknown QC kind"):
        st.frame_qc(grains, contacts, friction=MU, exclude=("typo",))


def test_frames_that_fail_qc_are_named_with_the_reason(ring):
    frames, _ = ring
    negative = st.frame_qc(*frames[1], friction=MU, label="2")
    assert not negative.ok and negative.qc["reason"].startswith("total Γ = -")
    grains, contacts = frames[0]
    broken = contacts.assign(f_n=np.where(np.arange(len(contacts)) % 3 == 0,
                                          -0.01 * contacts["f_n"], contacts["f_n"]))
    failed = st.frame_qc(grains, broken, friction=MU, label="x")
    assert not failed.ok and failed.qc["reason"].startswith("failed QC: ")
    few = st.frame_qc(grains.iloc[:5], contacts[contacts["i"].isin(grains["id"].iloc[:5])
                                                & contacts["j"].isin([*grains["id"].iloc[:5],
                                                                      WALL])],
                      friction=MU)
    assert "need 10" in few.qc["reason"]


def _fake(numbers, gammas):
    return [st.PreparedFrame(str(n), n, pd.DataFrame(), pd.DataFrame(), pd.DataFrame(),
                             {"gamma_total": g, "n_measured": 1, "status": "ok"})
            for n, g in zip(numbers, gammas, strict=True)]


def test_frames_are_selected_by_number_and_grouped_into_states():
    frames = _fake([1, 2, 3, 5, 8, 9], [5.0, 1.0, 4.0, 2.0, 6.0, 3.0])
    assert [f.number for f in st.select_frames(frames, "1:3,8")] == [1, 2, 3, 8]
    assert st.select_frames(frames, None) == frames
    assert [(n, [f.number for f in g]) for n, g in st.group_states(frames, "step:4")] == [
        ("frames_1-5", [1, 2, 3, 5]), ("frames_8-9", [8, 9])]
    assert [n for n, _ in st.group_states(frames, "step")][:2] == ["frames_1", "frames_2"]
    by_gamma = st.group_states(frames, "gamma:2")
    assert [[f.number for f in g] for _, g in by_gamma] == [[2, 5, 9], [1, 3, 8]]
    for bad in ("steps", "gamma", "step:0", "all:2"):
        with pytest.raises(ValueError, match="states:"):
            st.group_states(frames, bad)
    with pytest.raises(ValueError, match="frames:"):
        st.parse_numbers("1-3")


def test_states_of_an_annulus_have_error_bars_fits_and_named_exclusions(ring):
    frames, info = ring
    labels = [f"step{n}" for n in range(1, 7)]
    results, table = st.correlate_frames(frames, labels, friction=MU, states="step:3",
                                         select="1:6", bootstrap=100,
                                         qc={"exclude": ("nonpositive",)})
    assert table.set_index("frame").loc["step2", "status"] == "excluded"
    assert [r.name for r in results] == ["frames_1-4", "frames_5-6"]
    first = results[0]
    n = first.numbers
    assert n["frame_labels"] == ["step1", "step3", "step4"]
    assert n["excluded_frames"] == [{"frame": "step2",
                                     "reason": table.set_index("frame").loc["step2", "reason"]}]
    assert n["region"]["kind"] == "annulus" and n["geometry"] == "polar"
    assert n["profile"] == "radial" and n["c"] == 2.8
    assert n["D"] == pytest.approx(info["small_diameter_px"])
    # the wall, to within the lattice's steps along a curved wall
    assert n["region"]["r_in"] == pytest.approx(info["r_in_px"], abs=0.5 * info["spacing_px"])
    radial, cuts = first.tables["radial"], first.tables["cuts"]
    assert radial["qD"].min() > n["qD_trust"]
    assert (radial["s_err_frames"] > 0).all() and (cuts["s_err"] > 0).all()
    assert np.allclose(radial["sk"], radial["s"] * first.k)
    fit = n["isotropic_fit_at_K_gamma"]
    assert fit["status"] == "ok" and fit["q_range"][1] * n["D"] <= 2.0
    assert 0.9 < fit["xi"] / info["xi_px"] < 1.05  # the drawn field's ξ
    assert fit["xi_err"] < 0.05 * fit["xi"]
    # grains with an f_n <= 0 row left in: their wrong Γ is white noise, ξ comes out low
    (noisy, _) = st.correlate_frames(frames, labels, friction=MU, select="1,3:4",
                                     bootstrap=0)
    assert noisy[0].numbers["isotropic_fit_at_K_gamma"]["xi"] < 0.9 * fit["xi"]
    assert results[1].numbers["frames"] == 2  # two frames: no bootstrap, mode errors
    assert results[1].tables["radial"]["s_err_frames"].isna().all()


def test_boundary_grains_without_wall_forces_are_left_out(ring):
    frames, _ = ring
    grains, contacts = frames[0]
    no_walls = (grains.assign(edge=False), contacts[contacts["j"] != WALL])
    with_walls = st.correlate_state([frames[0]], friction=MU, bootstrap=0)
    without = st.correlate_state([no_walls], friction=MU, bootstrap=0)
    used = without.tables["frames"]["grains_used"].iloc[0]
    # the wall grains now look measured, but they lack a contact's force: left out
    assert used == pytest.approx(with_walls.tables["frames"]["grains_used"].iloc[0], abs=5)
    kept = st.correlate_state([no_walls], friction=MU, bootstrap=0, boundary_imbalance=1.0)
    assert kept.tables["frames"]["grains_used"].iloc[0] > used + 50


def test_a_given_rectangle_is_analysed_in_the_principal_frame_of_sigma(ring):
    frames, info = ring
    c = info["centre_px"][0]
    half = 0.55 * (info["r_out_px"] - info["r_in_px"])
    box = wi.rectangle(c + info["r_in_px"] + 0.1 * half, c - half,
                       c + info["r_out_px"] - 0.1 * half, c + half)
    result = st.correlate_state(frames[:1], friction=MU, region=box)
    n = result.numbers
    assert n["geometry"] == "cartesian" and n["profile"] == "none"
    assert n["principal_angle_from"] == "+x" and n["region"]["kind"] == "polygon"
    with pytest.raises(ValueError, match="polar for an annulus"):
        st.correlate_state(frames[:1], friction=MU, region=box, geometry="polar")
