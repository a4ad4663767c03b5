"""Forward model against analytic identities and independent reference values."""

import numpy as np
import pandas as pd
import pytest

from photoforce import photoelastic as pe

R, T, FS = 5e-3, 3e-3, 200.0


def balanced_load(rng, k):
    """k contacts with random angles and forces that balance force and torque."""
    beta = np.sort(rng.uniform(0, 2 * np.pi, k))
    n_out, tangent = pe.contact_vectors(beta)
    # Solve for forces: choose f_n freely, then fix 3 of the unknowns by balance.
    f_n = rng.uniform(0.5, 2.0, k)
    f_t = np.zeros(k)
    # Unknowns: f_t (k) -> torque balance Σ f_t = 0, force balance 2 equations.
    a = np.vstack([tangent[:, 0], tangent[:, 1], np.ones(k)])
    rhs = np.array([np.sum(f_n * n_out[:, 0]), np.sum(f_n * n_out[:, 1]), 0.0])
    f_t = np.linalg.lstsq(a, rhs, rcond=None)[0]
    net = (-f_n[:, None] * n_out + f_t[:, None] * tangent).sum(axis=0)
    assert np.allclose(net, 0, atol=1e-12) and abs(f_t.sum()) < 1e-12
    return beta, f_n, f_t


def test_brazilian_centre_stresses():
    p = 2.0
    s = pe.stress_field([0.0], [0.0], [np.pi / 2, -np.pi / 2], [p, p], [0, 0], R, T)[0]
    d = 2 * R
    assert s[0] == pytest.approx(2 * p / (np.pi * d * T), rel=1e-12)
    assert s[1] == pytest.approx(-6 * p / (np.pi * d * T), rel=1e-12)
    assert abs(s[2]) < 1e-9 * abs(s[1])
    order = pe.fringe_order([0.0], [0.0], [np.pi / 2, -np.pi / 2], [p, p], [0, 0], R, FS)[0]
    assert order == pytest.approx(pe.fringe_number(p, d, FS), rel=1e-12)
    assert pe.force_from_fringes(order, d, FS) == pytest.approx(p, rel=1e-12)


@pytest.mark.parametrize("k", [2, 3, 5])
def test_traction_free_rim_for_balanced_load(k):
    rng = np.random.default_rng(k)
    beta, f_n, f_t = balanced_load(rng, k) if k > 2 else ([0.4, 0.4 + np.pi], [1.0, 1.0], [0, 0])
    phi = np.linspace(0, 2 * np.pi, 721)
    gap = np.min(np.abs(np.angle(np.exp(1j * (phi[:, None] - np.asarray(beta)[None])))), axis=1)
    phi = phi[gap > 0.05]
    x, y = R * np.cos(phi), R * np.sin(phi)
    s = pe.stress_field(x, y, beta, f_n, f_t, R, T)
    tx = s[:, 0] * np.cos(phi) + s[:, 2] * np.sin(phi)
    ty = s[:, 2] * np.cos(phi) + s[:, 1] * np.sin(phi)
    scale = np.max(np.abs(f_n)) / (2 * R * T)
    assert np.max(np.hypot(tx, ty)) < 1e-9 * scale


def test_trace_integral_equals_minus_radius_times_normal_forces():
    """∫ Tr σ dA · t = −R Σ f_n, integrated per contact in contact-centred polar coordinates."""
    rng = np.random.default_rng(1)
    beta, f_n, f_t = balanced_load(rng, 4)
    # Gauss–Legendre in the angle φ from the inward normal and in ρ ∈ [0, 2R cos φ].
    gphi, wphi = np.polynomial.legendre.leggauss(200)
    grho, wrho = np.polynomial.legendre.leggauss(200)
    total = 0.0
    for bk, fnk, ftk in zip(beta, f_n, f_t, strict=True):
        phi = gphi * np.pi / 2
        rho_max = 2 * R * np.cos(phi)
        rho = (grho[None, :] + 1) / 2 * rho_max[:, None]
        w = (wphi[:, None] * np.pi / 2) * (wrho[None, :] * rho_max[:, None] / 2) * rho
        inward = bk + np.pi + phi[:, None]
        x = R * np.cos(bk) + rho * np.cos(inward)
        y = R * np.sin(bk) + rho * np.sin(inward)
        s = pe.stress_field(x.ravel(), y.ravel(), [bk], [fnk], [ftk], R, T)
        total += np.sum(w.ravel() * (s[:, 0] + s[:, 1]))
    assert total * T == pytest.approx(-R * np.sum(f_n), rel=1e-3)


def test_rotation_invariance():
    rng = np.random.default_rng(2)
    beta, f_n, f_t = balanced_load(rng, 5)
    pts = rng.uniform(-0.7 * R, 0.7 * R, (200, 2))
    alpha = 0.83
    rot = np.array([[np.cos(alpha), -np.sin(alpha)], [np.sin(alpha), np.cos(alpha)]])
    moved = pts @ rot.T
    n0 = pe.fringe_order(pts[:, 0], pts[:, 1], beta, f_n, f_t, R, FS)
    n1 = pe.fringe_order(moved[:, 0], moved[:, 1], beta + alpha, f_n, f_t, R, FS)
    np.testing.assert_allclose(n1, n0, rtol=1e-10)
    s0 = pe.stress_field(pts[:, 0], pts[:, 1], beta, f_n, f_t, R, T)
    s1 = pe.stress_field(moved[:, 0], moved[:, 1], beta + alpha, f_n, f_t, R, T)
    tensor0 = np.stack([[s0[:, 0], s0[:, 2]], [s0[:, 2], s0[:, 1]]]).transpose(2, 0, 1)
    tensor1 = np.stack([[s1[:, 0], s1[:, 2]], [s1[:, 2], s1[:, 1]]]).transpose(2, 0, 1)
    np.testing.assert_allclose(tensor1, rot @ tensor0 @ rot.T, rtol=1e-9, atol=1e-9 * 1e5)


@pytest.mark.parametrize("polariscope", ["dark", "bright"])
def test_jacobian_against_finite_differences(polariscope):
    rng = np.random.default_rng(3)
    beta, f_n, f_t = balanced_load(rng, 4)
    pts = rng.uniform(-0.6 * R, 0.6 * R, (300, 2))
    a_mat, b_mat = pe.difference_basis(pts[:, 0], pts[:, 1], beta, R)
    theta = pe.pack_forces(f_n, f_t)
    value, jac = pe.intensity_jacobian(a_mat, b_mat, theta, FS, polariscope, i0=0.8)
    direct = pe.intensity(pts[:, 0], pts[:, 1], beta, f_n, f_t, R, FS, polariscope, i0=0.8)
    np.testing.assert_allclose(value, direct, rtol=1e-12, atol=1e-14)
    h = 1e-6
    for p in range(theta.size):
        step = np.zeros_like(theta)
        step[p] = h
        up = pe.intensity_jacobian(a_mat, b_mat, theta + step, FS, polariscope, 0.8)[0]
        down = pe.intensity_jacobian(a_mat, b_mat, theta - step, FS, polariscope, 0.8)[0]
        fd = (up - down) / (2 * h)
        scale = np.max(np.abs(jac[:, p]))
        assert np.max(np.abs(fd - jac[:, p])) <= 1e-6 * scale


def test_reference_points(shared_data):
    loads = pd.read_csv(shared_data / "forward_reference_loads.csv")
    points = pd.read_csv(shared_data / "forward_reference_points.csv")
    radius, thickness, fringe_value = 5e-3, 3e-3, 200.0
    for case, load in loads.groupby("case"):
        ref = points[points["case"] == case]
        assert len(ref) == 25
        args = (load["beta_rad"], load["f_n_N"], load["f_t_N"], radius)
        s = pe.stress_field(ref["x_m"], ref["y_m"], *args, thickness)
        want = ref[["sigma_xx_Pa", "sigma_yy_Pa", "sigma_xy_Pa"]].to_numpy()
        scale = np.abs(want).max()
        np.testing.assert_allclose(s, want, rtol=1e-9, atol=1e-9 * scale, err_msg=case)
        # N = t Δσ / f_σ from the stress array, as DESIGN.md §3 writes it
        from_stress = thickness * pe.principal_stress_difference(s) / fringe_value
        top = ref["fringe_order"].abs().max()
        np.testing.assert_allclose(from_stress, ref["fringe_order"], atol=1e-9 * top, err_msg=case)
        order = pe.fringe_order(ref["x_m"], ref["y_m"], *args, fringe_value)
        # The CSV prints 10 significant digits (inputs too): compare at 1e-9 of the case's scale.
        np.testing.assert_allclose(
            order, ref["fringe_order"], rtol=1e-9, atol=1e-9 * top, err_msg=case
        )
        # |dI/dN| ≤ π: a 1e-9 relative error of N (the CSV's precision) moves I by ≤ π·N·1e-9.
        dark = pe.intensity(ref["x_m"], ref["y_m"], *args, fringe_value, "dark")
        bound = 1e-9 * (1 + np.pi * ref["fringe_order"].to_numpy())
        assert np.all(np.abs(dark - ref["dark_field_I"].to_numpy()) <= bound), case


def test_bad_polariscope_is_a_clear_error():
    with pytest.raises(ValueError, match="polariscope"):
        pe.intensity_from_order([0.1], "crossed")


def test_visibility_is_the_spectrum_average_of_sin2():
    """½(1 − cos 2πN e^{−2(πNw)²}) is the Gaussian average of sin²(πN(1 − w s)) (exact for
    the linearised phase), and within O(N w²) of the average of sin²(πN λ0/λ)."""
    s, ws = np.polynomial.hermite_e.hermegauss(80)
    ws = ws / ws.sum()
    order, w = np.linspace(0.0, 6.0, 61), 0.05
    value, slope = pe.visibility(order, w)
    linear = (np.sin(np.pi * order[:, None] * (1 - w * s[None, :])) ** 2) @ ws
    np.testing.assert_allclose(value, linear, atol=1e-12)
    keep = np.abs(s) < 5  # λ/λ0 = 1 + w s stays positive
    true = (np.sin(np.pi * order[:, None] / (1 + w * s[None, keep])) ** 2) @ ws[keep]
    assert np.max(np.abs(value - true)) < 2 * np.pi * order.max() * w**2
    h = 1e-6
    fd = (pe.visibility(order + h, w)[0] - pe.visibility(order - h, w)[0]) / (2 * h)
    np.testing.assert_allclose(slope, fd, atol=1e-7)
    plain, plain_slope = pe.visibility(order)
    np.testing.assert_allclose(plain, np.sin(np.pi * order) ** 2, atol=1e-15)
    np.testing.assert_allclose(plain_slope, np.pi * np.sin(2 * np.pi * order), atol=1e-12)


def test_plane_polariscope_follows_the_isoclinic_formula():
    """Plane dark field sin²(2φ) sin²(πN) with tan 2φ = 2σxy/(σxx − σyy), bright its
    complement; outside the disks dark and bright as the polarizers are crossed or parallel."""
    rng = np.random.default_rng(4)
    beta, f_n, f_t = balanced_load(rng, 4)
    pts = rng.uniform(-0.6 * R, 0.6 * R, (200, 2))
    s = pe.stress_field(pts[:, 0], pts[:, 1], beta, f_n, f_t, R, T)
    phi = 0.5 * np.arctan2(2 * s[:, 2], s[:, 0] - s[:, 1])
    order = T * pe.principal_stress_difference(s) / FS
    want = np.sin(2 * phi) ** 2 * np.sin(np.pi * order) ** 2
    dark = pe.intensity(pts[:, 0], pts[:, 1], beta, f_n, f_t, R, FS, "plane-dark")
    bright = pe.intensity(pts[:, 0], pts[:, 1], beta, f_n, f_t, R, FS, "plane-bright")
    np.testing.assert_allclose(dark, want, atol=1e-12)
    np.testing.assert_allclose(bright, 1 - want, atol=1e-12)
    assert [pe.outside_light(p) for p in pe.POLARISCOPES] == [0.0, 1.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="stress direction"):
        pe.intensity_from_order([0.1], "plane-dark")


@pytest.mark.parametrize("polariscope", pe.POLARISCOPES)
def test_partials_with_bandwidth_and_leak_against_finite_differences(polariscope):
    rng = np.random.default_rng(6)
    beta, f_n, f_t = balanced_load(rng, 3)
    pts = rng.uniform(-0.6 * R, 0.6 * R, (300, 2))
    a_mat, b_mat = pe.difference_basis(pts[:, 0], pts[:, 1], beta, R)
    theta = 3 * pe.pack_forces(f_n, f_t)
    kw = dict(polariscope=polariscope, bandwidth=0.04, leak=0.05)
    value, jac = pe.intensity_jacobian(a_mat, b_mat, theta, FS, i0=0.8, **kw)
    leak_free = pe.intensity_jacobian(a_mat, b_mat, theta, FS, polariscope, 0.8, 0.04)[0]
    dark = pe.outside_light(polariscope) == 0
    expect = 0.8 * 0.05 + 0.95 * leak_free if dark else 0.8 - 0.95 * (0.8 - leak_free)
    np.testing.assert_allclose(value, expect, atol=1e-12)
    h = 1e-6
    for p in range(theta.size):
        step = np.zeros_like(theta)
        step[p] = h
        fd = (pe.intensity_jacobian(a_mat, b_mat, theta + step, FS, i0=0.8, **kw)[0]
              - pe.intensity_jacobian(a_mat, b_mat, theta - step, FS, i0=0.8, **kw)[0]) / (2 * h)
        assert np.max(np.abs(fd - jac[:, p])) <= 1e-6 * np.max(np.abs(jac[:, p]))


def test_finite_contact_spreads_the_force_vector_over_an_arc():
    """The spread basis is the sum of its quadrature nodes' point loads (each node's force
    in its own frame), tends to the point load far from the contact and as the arc shrinks."""
    rng = np.random.default_rng(9)
    beta, f_n, f_t = balanced_load(rng, 3)
    theta = pe.pack_forces(f_n, f_t)
    pts = rng.uniform(-0.5 * R, 0.5 * R, (100, 2))
    half = 0.08
    a_mat, b_mat = pe.difference_basis(pts[:, 0], pts[:, 1], beta, R, half_angle=half)
    k = np.arange(1, pe.ARC_NODES + 1) * np.pi / (pe.ARC_NODES + 1)
    delta, w = half * np.cos(k), np.sin(k) ** 2 / np.sum(np.sin(k) ** 2)
    nodes = (beta[:, None] + delta).ravel()
    node_fn = (w * (f_n[:, None] * np.cos(delta) - f_t[:, None] * np.sin(delta))).ravel()
    node_ft = (w * (f_n[:, None] * np.sin(delta) + f_t[:, None] * np.cos(delta))).ravel()
    s = pe.stress_field(pts[:, 0], pts[:, 1], nodes, node_fn, node_ft, R, T)
    np.testing.assert_allclose(a_mat @ theta, T * (s[:, 0] - s[:, 1]), rtol=1e-9,
                               atol=1e-9 * np.abs(a_mat @ theta).max())
    np.testing.assert_allclose(b_mat @ theta, T * s[:, 2], rtol=1e-9,
                               atol=1e-9 * np.abs(b_mat @ theta).max())
    point_a = pe.difference_basis(pts[:, 0], pts[:, 1], beta, R)[0] @ theta
    # far field: the arc is a small correction, O((R·half/ρ)²) with ρ ≥ R/2
    assert np.max(np.abs(a_mat @ theta - point_a)) < 0.05 * np.abs(point_a).max()
    tiny = pe.difference_basis(pts[:, 0], pts[:, 1], beta, R, half_angle=1e-6)[0] @ theta
    np.testing.assert_allclose(tiny, point_a, rtol=1e-6, atol=1e-9 * np.abs(point_a).max())
