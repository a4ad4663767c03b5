"""Forward model: stress, fringe order and polariscope intensity of a loaded disk.

DESIGN.md §3. A disk of radius R (diameter D = 2R), thickness t, loaded by
forces F_k at rim points x_k = R (cos β_k, sin β_k) (relative to its centre),
inward normals n̂_k; ρ_k = x − x_k; tension positive::

    σ(x) = −(2/(π t)) Σ_k (F_k·ρ_k) ρ_k⊗ρ_k / |ρ_k|⁴ + (Σ_k F_k·n̂_k)/(π D t) 𝟙

Each contact's force is F_k = −f_n n̂_out + f_t t̂ with n̂_out = (cos β, sin β),
t̂ = (−sin β, cos β) (DESIGN.md §2), so σ is linear in the parameter vector
θ = (f_n,0, f_t,0, f_n,1, f_t,1, …) (N). The fringe order N = t Δσ / f_σ does
not depend on t, and

    dark field:   I = I0 sin²(π N)        bright field: I = I0 cos²(π N)

Points are given relative to the disk centre in metres, image frame
(x = column, y = row, y down). The principal stress difference only needs
a = σxx − σyy and b = σxy, both linear in θ: :func:`difference_basis` returns
their design matrices once per geometry, so that a fit evaluates the model
and its analytic Jacobian with two matrix products per iteration.
"""

from __future__ import annotations

import numpy as np

POLARISCOPES = ("dark", "bright")


def fringe_number(force, diameter, fringe_value):
    """Fringe order at the centre of a disk squeezed diametrically by ``force``.

    N = 8 f / (π D f_σ) (from the Brazilian-test centre stresses ±2P/(πDt),
    −6P/(πDt)); f in N, D in m, f_σ in N/m. The scale used to say how many
    fringes a contact force makes.
    """
    return 8.0 * np.asarray(force, dtype=float) / (np.pi * diameter * fringe_value)


def force_from_fringes(fringes, diameter, fringe_value):
    """Inverse of :func:`fringe_number`: the force (N) that gives ``fringes`` at the centre."""
    return np.asarray(fringes, dtype=float) * np.pi * diameter * fringe_value / 8.0


def contact_vectors(beta):
    """Contact points' unit outward normals n̂_out and tangents t̂, each (K, 2)."""
    beta = np.atleast_1d(np.asarray(beta, dtype=float))
    c, s = np.cos(beta), np.sin(beta)
    return np.column_stack((c, s)), np.column_stack((-s, c))


def _flamant_terms(x, y, beta, radius):
    """ρ components and 1/|ρ|⁴ for points (P,) and contacts (K,), shapes (P, K)."""
    x = np.asarray(x, dtype=float).reshape(-1, 1)
    y = np.asarray(y, dtype=float).reshape(-1, 1)
    beta = np.atleast_1d(np.asarray(beta, dtype=float)).reshape(1, -1)
    rx = x - radius * np.cos(beta)
    ry = y - radius * np.sin(beta)
    rho2 = np.maximum(rx * rx + ry * ry, (1e-9 * radius) ** 2)
    return rx, ry, 1.0 / (rho2 * rho2)


def stress_field(x, y, beta, f_n, f_t, radius, thickness):
    """Stress (Pa, tension positive) at points (x, y) (m, relative to the centre).

    ``beta`` (rad), ``f_n``, ``f_t`` (N) per contact; returns (P, 3) columns
    σxx, σyy, σxy. Includes the isotropic term (which the image does not see).
    """
    beta = np.atleast_1d(np.asarray(beta, dtype=float))
    f_n = np.broadcast_to(np.asarray(f_n, dtype=float), beta.shape)
    f_t = np.broadcast_to(np.asarray(f_t, dtype=float), beta.shape)
    rx, ry, inv4 = _flamant_terms(x, y, beta, radius)
    n_out, tangent = contact_vectors(beta)
    fx = -f_n * n_out[:, 0] + f_t * tangent[:, 0]
    fy = -f_n * n_out[:, 1] + f_t * tangent[:, 1]
    w = -(2.0 / (np.pi * thickness)) * (fx * rx + fy * ry) * inv4
    iso = f_n.sum() / (np.pi * 2.0 * radius * thickness)
    sxx = (w * rx * rx).sum(axis=1) + iso
    syy = (w * ry * ry).sum(axis=1) + iso
    sxy = (w * rx * ry).sum(axis=1)
    return np.column_stack((sxx, syy, sxy))


def principal_stress_difference(stress):
    """Δσ = sqrt((σxx − σyy)² + 4σxy²) of a (P, 3) stress array (Pa)."""
    stress = np.asarray(stress, dtype=float)
    return np.hypot(stress[:, 0] - stress[:, 1], 2.0 * stress[:, 2])


def difference_basis(x, y, beta, radius):
    """Design matrices of a = t(σxx − σyy) and b = t σxy per unit force.

    Returns ``(A, B)``, each (P, 2K) in 1/m, columns ordered
    (f_n,0, f_t,0, f_n,1, f_t,1, …): for parameters θ (N), ``A @ θ`` and
    ``B @ θ`` are t·(σxx − σyy) and t·σxy (N/m), so the fringe order is
    N = sqrt((Aθ)² + 4(Bθ)²) / f_σ, whatever the thickness.
    """
    beta = np.atleast_1d(np.asarray(beta, dtype=float))
    rx, ry, inv4 = _flamant_terms(x, y, beta, radius)
    c, s = np.cos(beta), np.sin(beta)
    g = (-2.0 / np.pi) * inv4
    g_diff = g * (rx * rx - ry * ry)
    g_xy = g * (rx * ry)
    # F·ρ for unit f_n (F = −n̂_out) and unit f_t (F = t̂), stacked as (P, K, 2).
    proj = np.stack((-(c * rx + s * ry), c * ry - s * rx), axis=2)
    n_pts, n_con = rx.shape
    a = (g_diff[:, :, None] * proj).reshape(n_pts, 2 * n_con)
    b = (g_xy[:, :, None] * proj).reshape(n_pts, 2 * n_con)
    return a, b


def pack_forces(f_n, f_t):
    """Parameter vector θ = (f_n,0, f_t,0, f_n,1, …) from per-contact arrays (N)."""
    f_n = np.atleast_1d(np.asarray(f_n, dtype=float))
    theta = np.empty(2 * f_n.size)
    theta[0::2] = f_n
    theta[1::2] = np.broadcast_to(np.asarray(f_t, dtype=float), f_n.shape)
    return theta


def fringe_order(x, y, beta, f_n, f_t, radius, fringe_value):
    """Fringe order N = t Δσ / f_σ at points (x, y) (m); forces in N, f_σ in N/m."""
    a_mat, b_mat = difference_basis(x, y, beta, radius)
    theta = pack_forces(f_n, f_t)
    return np.hypot(a_mat @ theta, 2.0 * (b_mat @ theta)) / fringe_value


def intensity_from_order(order, polariscope="dark", i0=1.0):
    """Polariscope intensity of fringe order N: I0 sin²(πN) (dark) or I0 cos²(πN) (bright)."""
    if polariscope not in POLARISCOPES:
        raise ValueError(f"polariscope must be one of {POLARISCOPES}, got {polariscope!r}")
    phase = np.sin(np.pi * np.asarray(order)) ** 2
    return i0 * (phase if polariscope == "dark" else 1.0 - phase)


def intensity(x, y, beta, f_n, f_t, radius, fringe_value, polariscope="dark", i0=1.0):
    """Polariscope intensity at points (x, y) (m) of a disk under the given contact forces."""
    order = fringe_order(x, y, beta, f_n, f_t, radius, fringe_value)
    return intensity_from_order(order, polariscope, i0)


def intensity_jacobian(a_mat, b_mat, theta, fringe_value, polariscope="dark", i0=1.0):
    """Intensity and its analytic derivatives with respect to θ.

    ``a_mat``, ``b_mat`` from :func:`difference_basis`; ``theta`` (N).
    Returns ``(I, J)``: I (P,), J = ∂I/∂θ (P, 2K) in 1/N. Where Δσ = 0 the
    derivative of |·| is taken as 0 (the intensity is stationary there).
    """
    if polariscope not in POLARISCOPES:
        raise ValueError(f"polariscope must be one of {POLARISCOPES}, got {polariscope!r}")
    a = a_mat @ theta
    b = b_mat @ theta
    delta = np.hypot(a, 2.0 * b)
    order = delta / fringe_value
    phase = np.sin(np.pi * order) ** 2
    value = i0 * (phase if polariscope == "dark" else 1.0 - phase)
    safe = np.where(delta > 0, delta, 1.0)
    d_order = (a[:, None] * a_mat + 4.0 * b[:, None] * b_mat) / (safe * fringe_value)[:, None]
    d_order[delta == 0] = 0.0
    sign = 1.0 if polariscope == "dark" else -1.0
    jac = (sign * i0 * np.pi * np.sin(2.0 * np.pi * order))[:, None] * d_order
    return value, jac
