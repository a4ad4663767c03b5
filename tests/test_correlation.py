import dataclasses
import warnings

import numpy as np
import pandas as pd
import pytest

from photoforce import correlation as co
from photoforce import known_fields as kf
from photoforce import theory as th
from photoforce import windows as wi


def _lattice(n, spacing=1.0, values=None, seed=0):
    x, y = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing, indexing="ij")
    if values is None:
        values = np.random.default_rng(seed).normal(5.0, 1.0, n * n)
    return pd.DataFrame({"id": np.arange(n * n), "x": x.ravel(), "y": y.ravel(),
                         "r": spacing / 2, "gamma": np.ravel(values)})


@pytest.mark.parametrize("shape", [(16, 16), (15, 22)])
def test_nufft_equals_direct_sum_on_random_inputs(shape):
    rng = np.random.default_rng(1)
    n, lengths = 700, (7.3, 4.1)
    x, y = rng.uniform(-3, 12, n), rng.uniform(-1, 5, n)  # some outside the box: periodic
    c = rng.normal(size=n) + 1j * rng.normal(size=n)
    fast = co.fourier_sum(x, y, c, lengths=lengths, shape=shape, method="nufft")
    slow = co.fourier_sum(x, y, c, lengths=lengths, shape=shape, method="direct")
    assert np.max(np.abs(fast - slow)) <= 1e-6 * np.max(np.abs(slow))
    qx = 2 * np.pi * co.mode_numbers(shape[0]) / lengths[0]
    qy = 2 * np.pi * co.mode_numbers(shape[1]) / lengths[1]
    one = np.sum(c * np.exp(-1j * (qx[2] * x + qy[-1] * y)))
    assert slow[2, -1] == pytest.approx(one, rel=1e-12)


def test_single_mode_field_has_its_peak_at_the_mode():
    n = 32
    table = _lattice(n)
    q0 = 2 * np.pi * np.array([3, -5]) / n
    table["gamma"] = 4.0 + np.cos(q0[0] * table["x"] + q0[1] * table["y"])
    sf = co.structure_factor(table, box=(n, n), shape=(n, n))
    a = np.flatnonzero(np.isclose(sf.qx, q0[0]))[0]
    b = np.flatnonzero(np.isclose(sf.qy, q0[1]))[0]
    assert sf.s[a, b] == pytest.approx(n * n / 4, rel=1e-9)
    s = sf.s.copy()
    s[a, b] = s[-a + n, -b + n] = 0  # the peak and its mirror −q0
    assert np.nanmax(s) < 1e-12 * n * n
    assert np.isnan(sf.s[n // 2, n // 2])  # q = 0 dropped
    assert sf.gamma == pytest.approx(4.0)


def test_white_noise_is_flat_and_translation_does_not_matter():
    n = 48
    table = _lattice(n, spacing=0.5, seed=4)
    sf = co.structure_factor(table, box=(n * 0.5, n * 0.5))
    assert sf.s.shape == (2 * n, 2 * n)  # default: 2·ceil(L/D) modes
    radial = co.radial_average(sf)
    assert np.average(radial["s"], weights=radial["count"]) == pytest.approx(1.0, rel=0.03)
    assert radial["qD"].to_numpy() == pytest.approx(radial["q"].to_numpy() * 0.5)
    moved = co.structure_factor(table.assign(x=table["x"] + 3.3, y=table["y"] - 17.1),
                                box=(n * 0.5, n * 0.5))
    np.testing.assert_allclose(moved.s, sf.s, rtol=1e-6, atol=1e-12)


def test_open_window_tapers_and_marks_small_q_untrusted():
    n, window = 128, (16, 16, 112, 112)
    frames = [co.structure_factor(_lattice(n, seed=s), window=window, shape=(64, 64))
              for s in range(3)]
    sf = co.average_frames(frames)
    assert sf.n_grains == 96 * 96
    assert sf.q_trust == pytest.approx(2 * np.pi / 96)
    radial = co.radial_average(sf)
    assert radial["q"].min() > sf.q_trust
    # white noise stays flat (taper normalised by Σ w²)
    assert np.average(radial["s"], weights=radial["count"]) == pytest.approx(1.0, rel=0.05)
    # a constant offset does not leak (weighted mean removed)
    table = _lattice(n, seed=0)
    shifted = co.structure_factor(table.assign(gamma=table["gamma"] + 100.0),
                                  window=window, shape=(64, 64))
    np.testing.assert_allclose(shifted.s, frames[0].s, rtol=1e-6)


def test_bad_windows_and_values_are_one_line_errors():
    table = _lattice(8)
    with pytest.raises(ValueError, match="1 grain"):
        co.structure_factor(table, window=(0, 0, 0.5, 0.5))
    with pytest.raises(ValueError, match="exactly one of box"):
        co.structure_factor(table, box=(8, 8), window=(0, 0, 8, 8))
    with pytest.raises(ValueError, match="non-finite"):
        co.structure_factor(table.assign(gamma=np.where(table["id"] == 3, np.nan, 1.0)),
                            box=(8, 8))
    with pytest.raises(ValueError, match="lacks column"):
        co.structure_factor(table.drop(columns="gamma"), box=(8, 8))
    a = co.structure_factor(table, box=(8, 8), shape=(8, 8))
    with pytest.raises(ValueError, match="shapes differ"):
        co.average_frames([a, co.structure_factor(table, box=(8, 8), shape=(6, 8))])
    with pytest.raises(ValueError, match="box sizes differ"):
        co.average_frames([a, co.structure_factor(table, box=(9, 8), shape=(8, 8))])


def test_average_of_frames_is_the_mean_and_scaled_uses_k():
    frames = [co.structure_factor(_lattice(16, seed=s), box=(16, 16)) for s in range(3)]
    mean = co.average_frames(frames)
    np.testing.assert_allclose(mean.s, np.mean([f.s for f in frames], axis=0))
    assert mean.n_frames == 3
    k = co.k_factor(mean.gamma, z=4.5, z_iso=4.0, c=2.8)
    assert k == pytest.approx((2.0 + 2.8 * 0.25) / mean.gamma ** 2)
    np.testing.assert_allclose(co.scaled(mean, z=4.5, z_iso=4.0, c=2.8).s, mean.s * k)
    assert co.z_iso(0.0) == 4.0 and co.z_iso(0.3) == 3.0


def test_principal_angle_is_the_dilated_axis():
    assert co.principal_angle(np.diag([1.0, 2.0])) == pytest.approx(0.0)
    assert co.principal_angle(np.diag([2.0, 1.0])) == pytest.approx(np.pi / 2)
    t = 0.3
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    assert co.principal_angle(rot @ np.diag([1.0, 3.0]) @ rot.T) == pytest.approx(t)


def test_cuts_select_the_axis_lines_and_follow_the_frame():
    rng = np.random.default_rng(2)
    s = rng.exponential(size=(16, 20))
    q = 2 * np.pi * co.mode_numbers(16) / 16.0, 2 * np.pi * co.mode_numbers(20) / 20.0
    s[8, 10] = np.nan
    sf = co.StructureFactor(qx=q[0], qy=q[1], s=s, n_grains=1.0, n_frames=1, gamma=1.0,
                            diameter=1.0)
    table = co.cuts(sf)
    assert table.attrs["width"] == pytest.approx(2 * np.pi / 20)
    along_qx = table[table["cut"] == "qy=0"]  # the cut qy = 0 runs along qx
    assert along_qx["s"].iloc[0] == pytest.approx(0.5 * (s[7, 10] + s[9, 10]))
    assert along_qx["s"].iloc[-1] == pytest.approx(s[0, 10])  # −qmax has no mirror
    along_qy = table[table["cut"] == "qx=0"]
    assert along_qy["q"].iloc[1] == pytest.approx(2 * q[1][11])
    # rotating the analysis frame by 90° swaps the cuts
    turned = co.cuts(dataclasses.replace(sf, angle=np.pi / 2))
    got = turned[turned["cut"] == "qx=0"].reset_index(drop=True)
    np.testing.assert_allclose(got["s"], along_qx["s"].to_numpy())


def test_real_space_correlation_of_noise_and_of_stripes():
    n = 40
    noise = _lattice(n, seed=7)
    c = co.real_space_correlation([noise], box=(n, n), r_max=6)
    assert c.loc[c["r"] == 0, "c"].to_numpy() == pytest.approx([1.0, 1.0])
    assert np.abs(c.loc[c["r"] > 0, "c"]).max() < 0.1
    wavelength = 10.0
    stripes = noise.assign(gamma=np.cos(2 * np.pi * noise["x"] / wavelength))
    c = co.real_space_correlation([stripes, stripes], box=(n, n), r_max=6, bin_width=1.0)
    along_x = c[c["axis"] == "x'"]
    np.testing.assert_allclose(along_x["c"], np.cos(2 * np.pi * along_x["r"] / wavelength),
                               atol=1e-9)
    assert c.loc[c["axis"] == "y'", "c"].to_numpy() == pytest.approx(1.0)
    turned = co.real_space_correlation([stripes], box=(n, n), r_max=6, bin_width=1.0,
                                       angle=np.pi / 2)
    np.testing.assert_allclose(turned.loc[turned["axis"] == "y'", "c"], along_x["c"], atol=1e-9)


def test_without_finufft_the_direct_sum_is_used_with_one_warning(monkeypatch):
    table = _lattice(12, seed=3)
    reference = co.structure_factor(table, box=(12, 12), method="nufft")
    monkeypatch.setattr(co, "_FINUFFT", False)
    monkeypatch.setattr(co, "_WARNED", False)
    with pytest.warns(RuntimeWarning, match="finufft is not installed"):
        first = co.structure_factor(table, box=(12, 12))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        co.structure_factor(table, box=(12, 12))
    np.testing.assert_allclose(first.s, reference.s, rtol=1e-7, atol=1e-20)
    with pytest.raises(ImportError, match="needs finufft"):
        co.structure_factor(table, box=(12, 12), method="nufft")


def test_radial_average_pools_frames_with_different_boxes():
    a = co.structure_factor(_lattice(20, seed=1), box=(20, 20), shape=(20, 20))
    b = co.structure_factor(_lattice(22, seed=2), box=(22, 22), shape=(22, 22))
    pooled = co.radial_average([a, b], bin_width=0.5)
    one, two = co.radial_average(a, bin_width=0.5), co.radial_average(b, bin_width=0.5)
    assert pooled["count"].sum() == one["count"].sum() + two["count"].sum()
    first = pooled.iloc[0]
    expect = (one["s"].iloc[0] * one["count"].iloc[0] + two["s"].iloc[0] * two["count"].iloc[0])
    assert first["s"] == pytest.approx(expect / (one["count"].iloc[0] + two["count"].iloc[0]))


def test_real_space_correlation_takes_one_box_per_frame():
    a, b = _lattice(20, seed=1), _lattice(24, seed=2)
    both = co.real_space_correlation([a, b], box=[(20, 20), (24, 24)], r_max=4)
    assert both.loc[both["r"] == 0, "c"].to_numpy() == pytest.approx([1.0, 1.0])
    assert both.loc[both["r"] == 1, "count"].iloc[0] == 20 * 20 + 24 * 24  # unordered pairs
    with pytest.raises(ValueError, match="2 boxes for 1 frames"):
        co.real_space_correlation([a], box=[(20, 20), (24, 24)])


# --- open regions: taper from the region's own boundary (photoforce.windows) ---------------

def _spectrum(qx, qy):
    return th.s_isotropic(np.hypot(qx, qy), k=1.0, xi=1.0)


REGIONS = {"annulus": wi.annulus((0.0, 0.0), 16.0, 30.0),  # 14 D wide, as the cell
           "disk": wi.annulus((0.0, 0.0), 0.0, 24.0)}


@pytest.fixture(scope="module")
def fields():
    """200 known-spectrum fields on the lattice sites (D = 1) inside each region."""
    return {name: [g for _, g in kf.field_in_region(region, spacing=1.0, spectrum=_spectrum,
                                                    seed=1, frames=200, mean=5.0,
                                                    margin=6.0).groupby("frame")]
            for name, region in REGIONS.items()}


def _against_truth(sf, q_lo=0.5, q_hi=2.5, bin_width=0.25):
    """Binned S over the binned true spectrum on the same trusted grid points, − 1."""
    qx, qy = np.meshgrid(sf.qx, sf.qy, indexing="ij")
    true = dataclasses.replace(sf, s=np.where(np.isfinite(sf.s), _spectrum(qx, qy), np.nan))
    got, want = (co.radial_average(f, bin_width=bin_width) for f in (sf, true))
    keep = (got["qD"] >= q_lo) & (got["qD"] <= q_hi)
    return (got["s"] / want["s"] - 1)[keep].to_numpy()


@pytest.mark.parametrize("name", list(REGIONS))
def test_known_spectrum_in_a_region_comes_back_within_5_percent(fields, name):
    region = REGIONS[name]
    sf = co.average_frames([co.structure_factor(g, region=region) for g in fields[name]])
    assert sf.q_trust == pytest.approx(2 * np.pi / region.width())
    assert sf.diameter == pytest.approx(1.0)
    error = _against_truth(sf)
    assert len(error) >= 7 and np.abs(error).max() < 0.05, error
    if name == "annulus":  # the bounding square's Hann taper is not good enough there
        x0, y0, x1, y1 = region.bounds()
        square = co.average_frames([co.structure_factor(g, window=(x0, y0, x1, y1))
                                    for g in fields[name]])
        assert _against_truth(square)[0] < -0.05


def test_mode_counted_error_bars_match_the_scatter_between_frames(fields):
    region = REGIONS["annulus"]
    radial = [co.radial_average(co.structure_factor(g, region=region), bin_width=0.25)
              for g in fields["annulus"]]
    keep = ((radial[0]["qD"] >= 0.5) & (radial[0]["qD"] <= 2.5)).to_numpy()
    scatter = np.std([r["s"] for r in radial], axis=0)[keep]
    claimed = np.median([r["s_err"] for r in radial], axis=0)[keep]
    # a taper correlates neighbouring modes: counting every ±q pair as one would claim
    # errors ~1.3× too small here; counting the taper's mode fraction does not
    assert np.all((scatter / claimed > 0.7) & (scatter / claimed < 1.15)), scatter / claimed
    assert 0.3 < co.structure_factor(fields["annulus"][0], region=region).mode_fraction < 0.6


def test_shuffled_gamma_gives_a_flat_sk(fields):
    region, rng = REGIONS["annulus"], np.random.default_rng(3)
    shuffled = [g.assign(gamma=rng.permutation(g["gamma"].to_numpy()))
                for g in fields["annulus"][:40]]
    sf = co.average_frames([co.structure_factor(g, region=region) for g in shuffled])
    k = co.k_factor(sf.gamma, z=4.2, z_iso=4.0)
    radial = co.radial_average(co.scaled(sf, z=4.2, z_iso=4.0), bin_width=0.25)
    part = radial[(radial["qD"] >= 0.5) & (radial["qD"] <= 3.0)]
    w = wi.taper(region, shuffled[0]["x"], shuffled[0]["y"], width=3.0)
    g = shuffled[0]["gamma"].to_numpy()
    variance = np.sum(w ** 2 * (g - np.sum(w * g) / np.sum(w)) ** 2) / np.sum(w ** 2)
    assert np.abs(part["s"] / (k * variance) - 1).max() < 0.08
    slope = np.polyfit(part["qD"], part["s"] / part["s"].mean(), 1)[0]
    assert abs(slope) < 0.03


def test_small_diameter_and_taper_weighted_gamma():
    rng = np.random.default_rng(0)
    bidisperse = np.where(rng.random(400) < 0.5, 0.5, 0.7) + rng.normal(0, 0.01, 400)
    assert co.small_diameter(bidisperse) == pytest.approx(1.0, abs=0.01)
    assert co.small_diameter(0.5 + rng.normal(0, 0.01, 400)) == pytest.approx(1.0, abs=0.01)
    table = _lattice(40, seed=5)
    table["gamma"] += 0.1 * table["x"]  # γ depends on where the weight is
    region = wi.annulus((20.0, 20.0), 5.0, 18.0)
    w = wi.taper(region, table["x"], table["y"], width=3.0)
    sf = co.structure_factor(table, region=region, taper_width=3.0)
    assert sf.gamma == pytest.approx(np.sum(w ** 2 * table["gamma"]) / np.sum(w ** 2))
    assert sf.n_grains == np.count_nonzero(w)


def test_real_space_correlation_in_local_polar_axes():
    x, y = (a.ravel() for a in np.meshgrid(np.arange(-40.0, 41.0), np.arange(-40.0, 41.0)))
    table = pd.DataFrame({"x": x, "y": y, "r": 0.5})
    rho = np.hypot(x, y)
    table["gamma"] = np.cos(2 * np.pi * rho / 8.0)  # rings: varies along ρ̂ only
    ring = wi.annulus((0.0, 0.0), 24.0, 38.0)
    c = co.real_space_correlation([table], region=ring, centre=(0.0, 0.0), r_max=4,
                                  bin_width=1.0, width=0.5)
    radial, azimuthal = (c[c["axis"] == a].set_index("r")["c"] for a in ("x'", "y'"))
    assert radial.loc[4.0] < -0.9 and radial.loc[1.0] > 0.5  # half and an eighth of a period
    assert azimuthal.loc[[1.0, 2.0, 4.0]].min() > 0.85  # along the rings: nearly constant
    image = co.real_space_correlation([table], region=ring, r_max=4, bin_width=1.0, width=0.5)
    assert image.set_index(["axis", "r"])["c"].loc[("x'", 4.0)] > -0.5  # x is radial only here
