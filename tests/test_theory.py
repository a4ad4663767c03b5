import numpy as np
import pytest

from photoforce import correlation as co
from photoforce import theory as th

GAMMA, TAU = 1.0, 0.3


def test_pure_shear_reduces_to_isotropic_and_has_the_cut_limits():
    q = np.linspace(0.05, 3, 40)
    iso = th.s_isotropic(q, k=2.0, xi=1.5)
    np.testing.assert_allclose(th.s_pure_shear(q * 0.6, q * 0.8, k=2.0, gamma=GAMMA, tau=0.0,
                                               xi=1.5), iso, rtol=1e-12)
    along_x = th.s_pure_shear(q, 0 * q, k=2.0, gamma=GAMMA, tau=TAU, xi=1.5)
    along_y = th.s_pure_shear(0 * q, q, k=2.0, gamma=GAMMA, tau=TAU, xi=1.5)
    k_plus, k_minus = 2.0 / (GAMMA + TAU) ** 2, 2.0 / (GAMMA - TAU) ** 2
    np.testing.assert_allclose(along_x, 1 / (k_plus + 2.0 * 1.5 ** 2 * q ** 2), rtol=1e-12)
    np.testing.assert_allclose(along_y, 1 / (k_minus + 2.0 * 1.5 ** 2 * q ** 2), rtol=1e-12)
    assert along_x[0] / along_y[0] == pytest.approx(th.cut_ratio(GAMMA, TAU), rel=0.02)
    assert th.cut_ratio(GAMMA, TAU) == pytest.approx((1.3 / 0.7) ** 2)
    assert th.cut_ratio_linear(GAMMA, TAU) == pytest.approx(2.2)
    assert th.cut_ratio(1.0, 1e-3) == pytest.approx(th.cut_ratio_linear(1.0, 1e-3), rel=1e-5)
    with pytest.raises(ValueError, match="tau < gamma"):
        th.s_pure_shear(q, q, k=1.0, gamma=1.0, tau=1.0, xi=1.0)


def test_airy_field_gamma_is_the_laplacian_of_psi():
    f = th.airy_field((64, 64), spacing=0.5, seed=3, mean=2.0,
                      spectrum=lambda qx, qy: np.exp(-16.0 * (qx ** 2 + qy ** 2)))
    psi = f["psi"].to_numpy().reshape(64, 64)
    lap = sum(np.roll(psi, s, axis=a) for s in (1, -1) for a in (0, 1)) - 4 * psi
    gamma = f["gamma"].to_numpy().reshape(64, 64) - 2.0
    # smooth field (|q| a ≲ 0.3): the 5-point Laplacian agrees to O((q a)²)
    assert np.abs(lap / 0.25 - gamma).max() < 0.02 * np.abs(gamma).max()
    assert f["gamma"].mean() == pytest.approx(2.0)


def test_isotropic_airy_fields_give_back_k_and_xi():
    k, xi, n = 2.0, 1.0, 256
    spectrum = lambda qx, qy: th.s_isotropic(np.hypot(qx, qy), k=k, xi=xi)  # noqa: E731
    frames = [co.structure_factor(th.airy_field((n, n), spacing=1.0, spectrum=spectrum,
                                                seed=s, mean=5.0), box=(n, n), shape=(n, n))
              for s in (11, 12)]
    sf = co.average_frames(frames)
    qx, qy = sf.q_frame()
    fit = th.fit_isotropic(np.hypot(qx, qy), sf.s)
    assert fit["k"] == pytest.approx(k, rel=0.05)
    assert fit["xi"] == pytest.approx(xi, rel=0.10)
    assert th.fit_isotropic(np.hypot(qx, qy), sf.s, k=k)["xi"] == pytest.approx(xi, rel=0.10)


def test_pure_shear_airy_fields_give_back_the_small_q_cut_ratio():
    # 3000 independent 16×16 fields at the same lattice points: one batched NUFFT
    n, frames, k, xi = 16, 3000, 1.0, 0.5
    f = th.airy_field((n, n), spacing=1.0, seed=5, frames=frames,
                      spectrum=lambda qx, qy: th.s_pure_shear(qx, qy, k=k, gamma=GAMMA,
                                                              tau=TAU, xi=xi))
    one = f[f["frame"] == 0]
    values = f["gamma"].to_numpy().reshape(frames, -1)
    fourier = co.fourier_sum(one["x"].to_numpy(), one["y"].to_numpy(),
                             values - values.mean(axis=1, keepdims=True),
                             lengths=(n, n), shape=(n, n))
    s = np.mean(np.abs(fourier) ** 2, axis=0) / (n * n)
    s[n // 2, n // 2] = np.nan
    q = 2 * np.pi * co.mode_numbers(n) / n
    sf = co.StructureFactor(qx=q, qy=q, s=s, n_grains=n * n, n_frames=frames, gamma=GAMMA,
                            diameter=1.0)
    measured = th.small_q_cut_ratio(co.cuts(sf), q_max=np.pi)
    assert measured["ratio"] == pytest.approx(th.cut_ratio(GAMMA, TAU), rel=0.05)
    assert abs(measured["ratio"] - th.cut_ratio_linear(GAMMA, TAU)) > 0.5
    # ξ and K′ from the whole grid
    qx, qy = sf.q_frame()
    fit = th.fit_pure_shear(qx, qy, s, k=k, gamma=GAMMA, tau=TAU, fit_k_prime=True)
    assert fit["xi"] == pytest.approx(xi, rel=0.05)
    assert fit["k_prime"] == pytest.approx(k / ((GAMMA + TAU) * (GAMMA - TAU)), rel=0.05)
    grid = th.fit_pure_shear(qx, qy, s, k=k, gamma=GAMMA, tau=TAU, fit_k_pm=True)
    assert grid["ratio"] == pytest.approx(th.cut_ratio(GAMMA, TAU), rel=0.02)


def test_fits_refuse_too_few_points():
    with pytest.raises(ValueError, match="finite S"):
        th.fit_isotropic(np.array([1.0, 2.0, np.nan]), np.array([1.0, 0.5, 0.2]))
    sf = co.StructureFactor(qx=np.array([-1.0, 0.0]), qy=np.array([-1.0, 0.0]),
                            s=np.array([[1.0, 1.0], [1.0, np.nan]]), n_grains=4, n_frames=1,
                            gamma=1.0, diameter=1.0)
    with pytest.raises(ValueError, match="need at least 2"):
        th.small_q_cut_ratio(co.cuts(sf), q_max=5.0)


def test_fits_over_a_stated_range_give_calibrated_errors():
    k, xi, n = 2.0, 1.0, 64
    spectrum = lambda qx, qy: th.s_isotropic(np.hypot(qx, qy), k=k, xi=xi)  # noqa: E731
    fits = []
    for seed in range(24):
        sf = co.structure_factor(th.airy_field((n, n), spacing=1.0, spectrum=spectrum,
                                               seed=seed, mean=5.0), box=(n, n), shape=(n, n))
        qx, qy = sf.q_frame()
        fits.append(th.fit_isotropic(np.hypot(qx, qy), sf.s, q_range=(None, 2.0),
                                     modes_per_point=sf.modes_per_point()))
    assert {f["status"] for f in fits} == {"ok"}
    assert fits[0]["q_range"][1] <= 2.0 and fits[0]["n"] < n * n / 2
    for name, true in (("k", k), ("xi", xi)):
        values = np.array([f[name] for f in fits])
        claimed = np.median([f[f"{name}_err"] for f in fits])
        assert np.mean(values) == pytest.approx(true, abs=3 * claimed / np.sqrt(len(fits)) + 0.03)
        assert 0.7 < np.std(values) / claimed < 1.4


def test_a_fit_that_runs_into_a_bound_says_so():
    rng = np.random.default_rng(2)
    q = np.linspace(0.1, 2.0, 400)
    # flat S above 1/K everywhere (K too large for these data): the fit can only
    # shrink ξ towards 0 — the silent ξ = 7e-11 collapse, now stated
    s = rng.exponential(1.2, q.size)
    fit = th.fit_isotropic(q, s, k=1.0, q_range=(0.1, 2.0))
    assert fit["status"] == "at_bound" and "ran into its lower bound" in fit["message"]
    assert fit["bounds"]["xi"][0] == pytest.approx(0.05 / 2.0)  # 0.05 / q_max
    assert fit["xi"] < 2 * fit["bounds"]["xi"][0]
    sure = th.fit_isotropic(q, th.s_isotropic(q, k=1.0, xi=1.5), k=1.0)
    assert sure["status"] == "ok" and sure["xi"] == pytest.approx(1.5, rel=1e-4)


def test_cut_ratio_band_from_resampled_cuts():
    q = 2 * np.pi * co.mode_numbers(32) / 32.0
    qx, qy = np.meshgrid(q, q, indexing="ij")
    s = th.s_pure_shear(qx, qy, k=1.0, gamma=GAMMA, tau=TAU, xi=0.5)
    sf = co.StructureFactor(qx=q, qy=q, s=s, n_grains=1024, n_frames=1, gamma=GAMMA,
                            diameter=1.0)
    cut = co.cuts(sf)
    rng = np.random.default_rng(0)
    noisy = cut["s"].to_numpy() * rng.gamma(50, 1 / 50, (400, len(cut)))  # 2 % scatter
    ratio = th.small_q_cut_ratio(cut, q_max=1.0, resampled=noisy)
    assert ratio["ratio"] == pytest.approx(th.cut_ratio(GAMMA, TAU), rel=0.02)
    assert 0.01 < ratio["ratio_err"] / ratio["ratio"] < 0.2
    lo, hi = ratio["ratio_band"]
    assert lo < ratio["ratio"] < hi and 0.5 * (hi - lo) == pytest.approx(ratio["ratio_err"])


def test_flat_cut_ratio_is_exact_for_flat_cuts_and_biased_by_a_slope():
    q = 2 * np.pi * co.mode_numbers(32) / 32.0
    qx, qy = np.meshgrid(q, q, indexing="ij")
    expected = th.cut_ratio(GAMMA, TAU)
    for xi, rel in ((0.0, 1e-9), (0.5, None)):
        s = th.s_pure_shear(qx, qy, k=1.0, gamma=GAMMA, tau=TAU, xi=xi)
        sf = co.StructureFactor(qx=q, qy=q, s=s, n_grains=1024, n_frames=1, gamma=GAMMA,
                                diameter=1.0)
        flat = th.small_q_cut_ratio(co.cuts(sf), q_max=1.0, form="flat")
        quadratic = th.small_q_cut_ratio(co.cuts(sf), q_max=1.0)
        assert flat["form"] == "flat" and quadratic["ratio"] == pytest.approx(expected, rel=1e-9)
        if rel:
            assert flat["ratio"] == pytest.approx(expected, rel=rel)
        else:  # a slope ξ²q² on both cuts pulls the flat levels towards each other
            assert 1 < flat["ratio"] < 0.99 * expected
    with pytest.raises(ValueError, match="form must be one of quadratic, flat"):
        th.small_q_cut_ratio(co.cuts(sf), q_max=1.0, form="linear")
