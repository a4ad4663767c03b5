"""Simulated packings: mechanical equilibrium, pressure, isostaticity, shear, scenes, configs."""

import functools
import json
import time

import numpy as np
import pandas as pd
import pytest

from photoforce import packing as pk
from photoforce.config import ConfigError
from photoforce.photoelastic import fringe_number
from photoforce.tables import WALL, check_contacts, check_grains, force_vectors


@functools.cache
def frictionless(n=128, pressure=1e-3, walls=False, seed=0):
    return pk.jammed_packing(n, pressure, walls=walls, seed=seed)


@functools.cache
def frictional(n=120, walls=True, seed=0):
    return pk.jammed_packing(n, 1e-3, size_ratio=1.2, large_fraction=0.2, friction=0.5,
                             walls=walls, seed=seed)


def balance(p: pk.Packing):
    """Per non-rattler grain |Σ f| and |Σ r×f|/r over ⟨f_n⟩, from the tables alone."""
    g, c = p.grains, p.contacts
    n = len(g)
    i = c["i"].to_numpy()
    f = force_vectors(c)
    arm = c[["x", "y"]].to_numpy() - g[["x", "y"]].to_numpy()[i]
    if p.periodic:
        arm -= np.asarray(p.box) * np.rint(arm / np.asarray(p.box))
    net = np.column_stack([np.bincount(i, f[:, k], n) for k in (0, 1)])
    torque = np.bincount(i, arm[:, 0] * f[:, 1] - arm[:, 1] * f[:, 0], n) / g["r"].to_numpy()
    live = ~g["rattler"].to_numpy()
    mean_f = c["f_n"].mean()
    return np.linalg.norm(net[live], axis=1).max() / mean_f, np.abs(torque[live]).max() / mean_f


def check_schema_and_reciprocity(p: pk.Packing):
    check_grains(p.grains)
    check_contacts(p.contacts, p.grains)
    c = p.contacts
    pairs = c[c["j"] != WALL].sort_values(["contact_id", "i"])
    a, b = pairs.iloc[0::2].reset_index(drop=True), pairs.iloc[1::2].reset_index(drop=True)
    assert (a["contact_id"].to_numpy() == b["contact_id"].to_numpy()).all()
    assert (a["i"].to_numpy() == b["j"].to_numpy()).all()
    assert (a["j"].to_numpy() == b["i"].to_numpy()).all()
    for col in ("f_n", "f_t", "x", "y", "overlap"):
        np.testing.assert_array_equal(a[col].to_numpy(), b[col].to_numpy())
    dbeta = np.angle(np.exp(1j * (a["beta"].to_numpy() - b["beta"].to_numpy() - np.pi)))
    assert np.abs(dbeta).max() < 1e-12
    # rattlers carry no contacts; z counts the rows of each grain
    assert not c["i"].isin(p.grains.loc[p.grains["rattler"], "id"]).any()
    z = np.bincount(c["i"], minlength=len(p.grains))
    np.testing.assert_array_equal(p.grains["z"].to_numpy(), z)
    assert (c["f_n"] > 0).all()
    lx, ly = p.box
    assert np.trace(p.stress) / (lx * ly) == pytest.approx(p.pressure, rel=1e-12)


def test_frictionless_periodic_packing_is_balanced_at_the_target_pressure():
    p = frictionless()
    check_schema_and_reciprocity(p)
    force, _ = balance(p)
    assert force < 1e-8 and p.residual < 1e-8
    assert p.pressure == pytest.approx(1e-3, rel=1e-2)
    assert p.stress[0, 0] == pytest.approx(p.stress[1, 1], rel=1e-3)  # isotropic target
    assert p.stress[0, 1] == pytest.approx(p.stress[1, 0], abs=1e-12)
    assert (p.contacts["f_t"] == 0).all()
    assert 4.0 <= p.z < 4.4
    xy = p.grains[["x", "y"]].to_numpy()
    assert (xy >= 0).all() and (xy < np.asarray(p.box)).all()
    assert set(p.grains["size_class"]) == {"small", "large"}
    assert (p.grains["size_class"] == "large").sum() == 64
    assert set(np.round(p.grains["r"], 12)) == {0.5, 0.7}


def test_low_pressure_packing_is_isostatic():
    p = frictionless(pressure=1e-5)
    force, _ = balance(p)
    assert force < 1e-8
    assert p.pressure == pytest.approx(1e-5, rel=1e-2)
    # isostatic: N_c = d(N' − 1) + 2 contacts for N' non-rattlers (translations fixed, Lx
    # and Ly free): z = 4 exactly
    assert abs(p.z - 4) < 0.02
    assert p.z < frictionless(pressure=1e-3).z


def test_walled_frictional_packing_balances_forces_and_torques_and_obeys_coulomb():
    start = time.perf_counter()
    p = frictional()
    elapsed = time.perf_counter() - start
    check_schema_and_reciprocity(p)
    force, torque = balance(p)
    assert force < 1e-6 and torque < 1e-6
    c = p.contacts
    assert (np.abs(c["f_t"]) <= 0.5 * c["f_n"] * (1 + 1e-9)).all()
    assert (np.abs(c["f_t"]) > 1e-3 * c["f_n"]).mean() > 0.5  # friction is really used
    assert p.pressure == pytest.approx(1e-3, rel=1e-2)
    walls = c[c["j"] == WALL]
    assert set(walls["wall"]) == {"left", "right", "top", "bottom"}
    lx, ly = p.box
    on_wall = {"left": walls["x"] == 0, "right": np.isclose(walls["x"], lx, atol=1e-12),
               "top": walls["y"] == 0, "bottom": np.isclose(walls["y"], ly, atol=1e-12)}
    for name, hit in on_wall.items():
        assert hit[walls["wall"] == name].all(), name
    assert ((p.grains[["x", "y"]] > 0).all(axis=None)
            and (p.grains["x"] < lx).all() and (p.grains["y"] < ly).all())
    assert 3.0 <= p.z < 4.0
    assert elapsed < 30  # a few seconds unloaded; the sample data are made from this


def test_frictional_periodic_packing():
    p = frictional(n=64, walls=False, seed=3)
    check_schema_and_reciprocity(p)
    assert max(balance(p)) < 1e-6
    assert not (p.contacts["j"] == WALL).any()


def test_walled_frictionless_packing():
    p = frictionless(n=96, walls=True, seed=4)
    check_schema_and_reciprocity(p)
    assert balance(p)[0] < 1e-8
    assert p.pressure == pytest.approx(1e-3, rel=1e-2)


def test_pure_shear_keeps_the_area_and_loads_the_compressed_axis():
    p = frictionless()
    s = pk.shear_packing(p, 1e-4)
    assert s.box[0] * s.box[1] == pytest.approx(p.box[0] * p.box[1], rel=1e-12)
    assert s.box[0] / s.box[1] == pytest.approx((1 + 1e-4) ** 2 * p.box[0] / p.box[1])
    assert s.strain == pytest.approx(1e-4)
    assert balance(s)[0] < 1e-8
    # from an isotropic state, compressing y loads y relative to x
    assert s.stress[1, 1] - s.stress[0, 0] > p.stress[1, 1] - p.stress[0, 0]
    assert s.tau > 0 and 0 < s.tau / s.gamma < 1
    twice = pk.shear_packing(s, 1e-4)
    assert twice.strain == pytest.approx((1 + 1e-4) ** 2 - 1)


def test_frictional_shear_keeps_balance_and_coulomb():
    s = pk.shear_packing(frictional(n=64, walls=False, seed=3), 1e-5)
    assert max(balance(s)) < 1e-6
    c = s.contacts
    assert (np.abs(c["f_t"]) <= 0.5 * c["f_n"] * (1 + 1e-9)).all()


def test_sheared_frictional_biax_builds_shear_stress_without_unjamming():
    # the sample-data recipe: the walled frictional packing, sheared twice by 5e-4
    p = frictional()
    for _ in range(2):
        p = pk.shear_packing(p, 5e-4)
        assert max(balance(p)) < 1e-6
    assert p.strain == pytest.approx((1 + 5e-4) ** 2 - 1)
    assert 0.5e-3 < p.pressure < 2e-3  # dense: no liquefaction
    assert 0.2 < p.tau / p.gamma < 0.6 and p.stress[1, 1] > p.stress[0, 0]


def test_frictional_pure_shear_at_fixed_pressure_reaches_the_papers_stress_ratio():
    # the paper's sheared states: μ = 0.5, τ/γ ≈ 0.3 (Figs. 2–3); quasi-static steps of 1e-4
    p = frictional(n=64, walls=False, seed=3)
    assert p.tau / p.gamma < 0.1  # starts nearly isotropic
    s = pk.shear_to_stress_ratio(p, 0.3, pressure=1e-3)
    # stops at the first step past 0.3: one step adds ≲ 0.05 near there
    assert 0.3 <= s.tau / s.gamma < 0.35
    steps = round(np.log1p(s.strain) / np.log1p(pk.protocols.SHEAR_STEP))
    assert 1 <= steps <= 20 and s.strain == pytest.approx((1 + 1e-4) ** steps - 1)
    # the box: aspect ratio imposed, area free, Γ/A held (fixed-pressure barostat)
    assert s.box[0] / s.box[1] == pytest.approx((1 + s.strain) ** 2 * p.box[0] / p.box[1])
    assert s.pressure == pytest.approx(1e-3, rel=1e-3)
    assert s.box[0] * s.box[1] != pytest.approx(p.box[0] * p.box[1], rel=1e-6)
    # compressing y loads y: the major axis is y, the shear stress along the principal axes
    assert s.stress[1, 1] - s.stress[0, 0] > 0.9 * s.tau
    assert max(balance(s)) < 1e-6
    c = s.contacts
    assert (np.abs(c["f_t"]) <= 0.5 * c["f_n"] * (1 + 1e-9)).all()


def test_frictionless_pure_shear_at_fixed_pressure_holds_the_pressure_not_the_area():
    p = frictionless()
    s = pk.shear_packing(p, 2e-3, steps=4, pressure=1e-3)
    assert s.pressure == pytest.approx(1e-3, rel=1e-3)
    assert s.box[0] / s.box[1] == pytest.approx((1 + 2e-3) ** 2 * p.box[0] / p.box[1])
    assert balance(s)[0] < 1e-8
    assert s.stress[1, 1] > s.stress[0, 0] and 0 < s.tau / s.gamma < 0.15


def test_frictionless_packing_yields_below_the_stress_ratio_and_says_so():
    with pytest.raises(pk.PackingError, match=r"τ/γ reached only 0\.0\d+ < 0\.3 by strain"):
        pk.shear_to_stress_ratio(frictionless(), 0.3, step=2e-4, max_strain=1e-3)


def test_same_seed_same_packing():
    a, b = pk.jammed_packing(32, 1e-3, seed=5), pk.jammed_packing(32, 1e-3, seed=5)
    pd.testing.assert_frame_equal(a.grains, b.grains)
    pd.testing.assert_frame_equal(a.contacts, b.contacts)


def test_packing_to_scene_scales_units_and_fringes():
    p = frictional()
    g, c, info = pk.packing_to_scene(p, radius_px_small=20.0, meters_per_pixel=1e-4,
                                     fringe_value=200.0, mean_fringes=1.5, margin_px=8.0)
    check_grains(g)
    check_contacts(c, g)
    np.testing.assert_allclose(g["x_px"], 8.0 + 40.0 * p.grains["x"])
    np.testing.assert_allclose(g["r_px"], 40.0 * p.grains["r"])
    np.testing.assert_allclose(g["y"], g["y_px"] * 1e-4)
    assert set(np.round(g.loc[g["size_class"] == "small", "r_px"], 9)) == {20.0}
    np.testing.assert_allclose(c["x"], c["x_px"] * 1e-4)
    diameter = 2 * g.set_index("id").loc[c["i"], "r"].to_numpy()
    assert fringe_number(c["f_n"], diameter, 200.0).mean() == pytest.approx(1.5)
    np.testing.assert_allclose(c["f_n"], p.contacts["f_n"] * info["force_scale"])
    np.testing.assert_allclose(c["f_t"], p.contacts["f_t"] * info["force_scale"])
    np.testing.assert_array_equal(c["beta"], p.contacts["beta"])
    walls = info["walls_px"]
    assert walls["left"] == walls["top"] == 8.0
    assert walls["right"] == pytest.approx(8.0 + 40.0 * p.box[0])
    assert info["width_px"] >= walls["right"] + 8.0 - 1 and info["height_px"] > walls["bottom"]
    right = c[c["wall"] == "right"]
    np.testing.assert_allclose(right["x_px"], walls["right"])
    assert "walls_px" not in pk.packing_to_scene(
        frictionless(), radius_px_small=10, meters_per_pixel=1e-4, fringe_value=100.0)[2]


@pytest.mark.parametrize("call, message", [
    (lambda: pk.jammed_packing(-4, 1e-3), "n must be an integer >= 2"),
    (lambda: pk.jammed_packing(64, 0.0), "pressure must be a number > 0"),
    (lambda: pk.jammed_packing(64, -1e-3), "pressure must be a number > 0"),
    (lambda: pk.jammed_packing(64, 1e-3, friction=-0.1), "friction must be a number >= 0"),
    (lambda: pk.jammed_packing(64, 1e-3, initial_fraction=0.95), "impossible packing fraction"),
    (lambda: pk.jammed_packing(64, 1e-3, large_fraction=1.5), "large_fraction"),
    (lambda: pk.jammed_packing(64, 1e-3, stepsize=1), "unknown minimiser option 'stepsize'"),
    (lambda: pk.jammed_packing(64, 1e-3, compression_friction=-1), "compression_friction"),
    (lambda: pk.shear_packing(frictionless(), 0.5), "strain must be"),
    (lambda: pk.shear_packing(frictionless(), 1e-4, pressure=-1e-3), "pressure must be"),
    (lambda: pk.shear_to_stress_ratio(frictionless(), 1.5), "ratio must be a number in"),
    (lambda: pk.shear_to_stress_ratio(frictionless(), 0.3, step=0.0), "step must be"),
    (lambda: pk.shear_to_stress_ratio(frictionless(), 0.3, max_strain=0), "max_strain must"),
])
def test_bad_input_is_a_one_line_value_error(call, message):
    with pytest.raises(ValueError, match=message) as info:
        call()
    assert "\n" not in str(info.value)


CONFIG = """
[simulation]
n = 48
pressure = 1e-3
friction = 0.3
walls = true
seed = 2
shear_strain = 1e-5
"""


def test_simulation_config_writes_tables_and_summary(tmp_path):
    path = tmp_path / "sim.toml"
    path.write_text(CONFIG)
    written = pk.run_simulation_config(path, tmp_path / "out")
    assert [w.name for w in written] == ["grains.csv", "contacts.csv", "packing.json"]
    grains = pd.read_csv(written[0])
    contacts = pd.read_csv(written[1], keep_default_na=False)
    check_contacts(contacts, check_grains(grains))
    summary = json.loads(written[2].read_text())
    assert summary["pressure"] == pytest.approx(1e-3, rel=0.2)  # after shear at fixed box
    assert summary["strain"] == pytest.approx(1e-5)
    assert summary["friction"] == 0.3 and not summary["periodic"]
    assert {"box", "stress", "gamma", "tau", "z", "n_rattlers", "units"} <= set(summary)
    assert not list((tmp_path / "out").glob(".*part"))


def test_simulation_config_runs_the_papers_shear_protocol(tmp_path):
    """``shear_to_stress_ratio``: quasi-static pure shear at the jamming pressure until
    τ/γ reaches the ratio (the paper's sheared states, τ/γ ≈ 0.3)."""
    path = tmp_path / "sim.toml"
    path.write_text("[simulation]\nn = 48\npressure = 1e-3\nfriction = 0.5\nwalls = true\n"
                    "seed = 2\nshear_to_stress_ratio = 0.3\nshear_step = 2e-4\n")
    summary = json.loads(pk.run_simulation_config(path, tmp_path / "out")[2].read_text())
    assert 0.3 <= summary["tau"] / summary["gamma"] < 0.45
    assert summary["strain"] > 0 and summary["pressure"] == pytest.approx(1e-3, rel=0.05)
    assert summary["simulation"]["shear_ratio"] == 0.3


@pytest.mark.parametrize("text, message", [
    ("[simulation]\nn = -3\npressure = 1e-3\n", "simulation.n must be an integer >= 2"),
    ("[simulation]\nn = 30\npressure = 0\n", "simulation.pressure must be > 0"),
    ("[simulation]\nn = 30\npressure = 1e-3\nfriction = -1\n", "simulation.friction"),
    ("[simulation]\nn = 30\npressure = 1e-3\nwall = true\n", "simulation.wall is not a known"),
    ("[simulation]\nn = 30\n", "simulation.pressure is missing"),
    ("[simulation]\nn = 30\npressure = 1e-3\n[minimiser]\ninitial_fraction = 0.99\n",
     "impossible packing fraction"),
    ("[simulaton]\nn = 30\n", r"\[simulaton\] is not a known table"),
    ("[simulation]\nn = 30\npressure = 1e-3\nshear_to_stress_ratio = 1.5\n",
     r"simulation.shear_to_stress_ratio must be in \(0, 1\)"),
    ("[simulation]\nn = 30\npressure = 1e-3\nshear_step = 1e-4\n",
     "simulation.shear_step needs shear_to_stress_ratio"),
    ("[simulation]\nn = 30\npressure = 1e-3\nshear_strain = 1e-4\n"
     "shear_to_stress_ratio = 0.3\n", "two shear protocols"),
])
def test_bad_config_names_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as info:
        pk.run_simulation_config(path, tmp_path / "out")
    assert str(path) in str(info.value) and "\n" not in str(info.value)
