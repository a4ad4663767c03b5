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

Beyond DESIGN.md §3, for real polariscopes (:func:`intensity_partials`): a plane
polariscope (crossed or parallel polarizers along the image axes) multiplies
sin²(πN) by the isoclinic term sin²(2φ) = 4σxy²/Δσ², φ the principal-stress angle
(tan 2φ = 2σxy/(σxx − σyy)); a source of relative spectral width w (Gaussian)
replaces sin²(πN) by its average over the spectrum,
⟨sin²(πN λ0/λ)⟩ = ½(1 − cos(2πN) e^{−2(πNw)²}) (:func:`visibility`, to first
order in w); an imperfect extinction (leak ℓ) keeps a share ℓ of the light in
the dark field, I = ℓ + (1 − ℓ) S, and takes it off the bright field's
modulation, I = 1 − (1 − ℓ) S. A contact of finite width spreads its force over
an arc of the rim (:func:`difference_basis`, ``half_angle``).

Points are given relative to the disk centre in metres, image frame
(x = column, y = row, y down). The principal stress difference only needs
a = σxx − σyy and b = σxy, both linear in θ: :func:`difference_basis` returns
their design matrices once per geometry, so that a fit evaluates the model
and its analytic Jacobian with two matrix products per iteration.
"""

from __future__ import annotations

import numpy as np

POLARISCOPES = ("dark", "bright", "plane-dark", "plane-bright")
ARC_NODES = 7  # quadrature nodes of a finite contact's semi-elliptic (Hertz) load
BASIS_BLOCK = 8192  # points × contacts per block of difference_basis: its temporaries stay in cache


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
    """ρ components and 1/|ρ|⁴ for points (P,) and contacts (K,), shapes (K, P).

    Contacts first: each product runs along the points (numpy's broadcasting is slow
    over an inner axis of a few contacts).
    """
    x = np.asarray(x, dtype=float).reshape(1, -1)
    y = np.asarray(y, dtype=float).reshape(1, -1)
    beta = np.atleast_1d(np.asarray(beta, dtype=float)).reshape(-1, 1)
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
    fx = (-f_n * n_out[:, 0] + f_t * tangent[:, 0])[:, None]
    fy = (-f_n * n_out[:, 1] + f_t * tangent[:, 1])[:, None]
    w = -(2.0 / (np.pi * thickness)) * (fx * rx + fy * ry) * inv4
    iso = f_n.sum() / (np.pi * 2.0 * radius * thickness)
    out = np.empty((rx.shape[1], 3))
    np.sum(w * rx * rx, axis=0, out=out[:, 0])
    np.sum(w * ry * ry, axis=0, out=out[:, 1])
    np.sum(w * rx * ry, axis=0, out=out[:, 2])
    out[:, :2] += iso
    return out


def principal_stress_difference(stress):
    """Δσ = sqrt((σxx − σyy)² + 4σxy²) of a (P, 3) stress array (Pa)."""
    stress = np.asarray(stress, dtype=float)
    return np.hypot(stress[:, 0] - stress[:, 1], 2.0 * stress[:, 2])


def difference_basis(x, y, beta, radius, half_angle=0.0):
    """Design matrices of a = t(σxx − σyy) and b = t σxy per unit force.

    Returns ``(A, B)``, each (P, 2K) in 1/m, columns ordered
    (f_n,0, f_t,0, f_n,1, f_t,1, …): for parameters θ (N), ``A @ θ`` and
    ``B @ θ`` are t·(σxx − σyy) and t·σxy (N/m), so the fringe order is
    N = sqrt((Aθ)² + 4(Bθ)²) / f_σ, whatever the thickness.

    ``half_angle`` (rad) > 0: each contact's force *vector* is spread over the rim
    arc β ± half_angle with a semi-elliptic (Hertz) weight √(1 − u²), u = δ/half_angle,
    integrated by Gauss–Chebyshev quadrature of the second kind (:data:`ARC_NODES`
    nodes): a node at β + δ carries (f_n cos δ − f_t sin δ, f_n sin δ + f_t cos δ) in
    its own frame, so the resultant force is the point load's. Columns stay per contact.
    """
    beta = np.atleast_1d(np.asarray(beta, dtype=float))
    x = np.asarray(x, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    nodes, spread = beta, None
    if half_angle > 0:
        k = np.arange(1, ARC_NODES + 1) * np.pi / (ARC_NODES + 1)
        delta, weight = half_angle * np.cos(k), np.sin(k) ** 2
        weight = weight / weight.sum()
        nodes = (beta[:, None] + delta[None, :]).ravel()
        # (P, K, S, 2) node columns → per contact: Σ_s w_s R(δ_s) applied to (f_n, f_t),
        # one (S·2, 2) matrix applied to each contact's node columns (a BLAS product)
        cos_d, sin_d = np.cos(delta), np.sin(delta)
        turn = np.stack((np.stack((cos_d, sin_d)), np.stack((-sin_d, cos_d))))  # (out, in, S)
        spread = (turn * weight).transpose(2, 1, 0).reshape(2 * ARC_NODES, 2)  # (S·in, out)
    a, b = np.empty((x.size, 2 * beta.size)), np.empty((x.size, 2 * beta.size))
    step = max(BASIS_BLOCK // nodes.size, 64)
    for start in range(0, x.size, step):
        rows = slice(start, start + step)
        if spread is None:
            _point_basis(x[rows], y[rows], nodes, radius, a[rows], b[rows])
            continue
        node_a, node_b = _point_basis(x[rows], y[rows], nodes, radius)
        n_rows = node_a.shape[0] * beta.size
        np.matmul(node_a.reshape(n_rows, 2 * ARC_NODES), spread, out=a[rows].reshape(n_rows, 2))
        np.matmul(node_b.reshape(n_rows, 2 * ARC_NODES), spread, out=b[rows].reshape(n_rows, 2))
    return a, b


def _point_basis(x, y, beta, radius, a=None, b=None):
    """:func:`difference_basis` of point loads for points x, y (P,), into ``a``, ``b``
    (P, 2K; new arrays if None).

    The products run over (K, P) arrays, contacts first, so that each runs along the
    points (numpy's broadcasting is slow over an inner axis of a few contacts), and
    are written into strided views of the (P, 2K) results.
    """
    c, s = np.cos(beta)[:, None], np.sin(beta)[:, None]
    rx, ry = x[None, :] - radius * c, y[None, :] - radius * s  # ρ = x − x_k, (K, P)
    rx2, ry2 = rx * rx, ry * ry
    g = np.add(rx2, ry2)
    np.maximum(g, (1e-9 * radius) ** 2, out=g)
    np.multiply(g, g, out=g)
    np.divide(2.0 / np.pi, g, out=g)  # 2/(π|ρ|⁴)
    g_diff = np.subtract(rx2, ry2, out=rx2)
    g_diff *= g
    g_xy = np.multiply(rx, ry, out=ry2)
    g_xy *= g
    # −F·ρ for unit f_n (F = −n̂_out) and unit f_t (F = t̂): the minus is in g's sign
    proj_n = c * rx
    proj_n += s * ry
    proj_t = np.multiply(s, rx, out=rx)
    proj_t -= c * ry
    if a is None:
        a, b = np.empty((x.size, 2 * beta.size)), np.empty((x.size, 2 * beta.size))
    np.multiply(g_diff, proj_n, out=a[:, 0::2].T)
    np.multiply(g_diff, proj_t, out=a[:, 1::2].T)
    np.multiply(g_xy, proj_n, out=b[:, 0::2].T)
    np.multiply(g_xy, proj_t, out=b[:, 1::2].T)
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


def check_polariscope(polariscope: str) -> None:
    """A ValueError naming :data:`POLARISCOPES` for any other value."""
    if polariscope not in POLARISCOPES:
        raise ValueError(f"polariscope must be one of {POLARISCOPES}, got {polariscope!r}")


def outside_light(polariscope: str) -> float:
    """Light (I0 = 1) where no disk is: 0 between crossed polarizers, 1 between parallel."""
    check_polariscope(polariscope)
    return 1.0 if polariscope.endswith("bright") else 0.0


def visibility(order, bandwidth=0.0, derivative=True):
    """Spectrum-averaged dark-field light ⟨sin²(πN λ0/λ)⟩ and its derivative in N.

    A Gaussian source of relative width w = ``bandwidth`` (standard deviation of
    λ/λ0): to first order in w the phase 2πN λ0/λ is Gaussian with standard deviation
    2πNw, so ⟨sin²⟩ = ½(1 − cos(2πN) e^{−2(πNw)²}); w = 0 gives sin²(πN).

    Returns
    -------
    value, derivative : numpy.ndarray
        V(N) and dV/dN = e^{−2(πNw)²} (π sin 2πN + 2π²w²N cos 2πN) (None when
        ``derivative`` is False).
    """
    order = np.asarray(order, dtype=float)
    sin_sq, sin2, cos2 = _double_angle(np.pi * order, derivative, bool(bandwidth))
    if not bandwidth:
        return sin_sq, (np.pi * sin2 if derivative else None)
    damp = np.exp(-2.0 * (np.pi * bandwidth * order) ** 2)
    value = 0.5 * (1.0 - cos2 * damp)
    if not derivative:
        return value, None
    return value, damp * (np.pi * sin2 + 2.0 * (np.pi * bandwidth) ** 2 * order * cos2)


def _double_angle(phase, sin2=True, cos2=True):
    """sin²φ, sin 2φ and cos 2φ of ``phase`` φ (rad) from one tangent t = tan φ.

    sin²φ = t²/(1 + t²), sin 2φ = 2t/(1 + t²), cos 2φ = (1 − t²)/(1 + t²): one
    transcendental instead of two (``tan`` is also vectorised where ``sin`` is not).
    t stays finite: no double is an odd multiple of π/2. ``sin2``, ``cos2`` False:
    None in their place.
    """
    t = np.tan(phase)
    t_sq = t * t
    cos_sq = 1.0 / (1.0 + t_sq)
    return (t_sq * cos_sq, (2.0 * t) * cos_sq if sin2 else None,
            (1.0 - t_sq) * cos_sq if cos2 else None)


def stress_difference(a, b):
    """Δ = sqrt(a² + 4b²) of a = t(σxx − σyy), b = t σxy (N/m): t times the principal
    stress difference, as ``hypot(a, 2b)`` without its overflow guard (|a|, |b| ≪ 1e150)."""
    a = np.asarray(a, dtype=float)
    b2 = 2.0 * np.asarray(b, dtype=float)
    b2 *= b2
    b2 += a * a
    return np.sqrt(b2)


def intensity_partials(a, b, fringe_value, polariscope="dark", bandwidth=0.0, leak=0.0,
                       derivatives=True):
    """Polariscope light I (I0 = 1) of a = t(σxx − σyy), b = t σxy (N/m), and ∂I/∂a, ∂I/∂b.

    Circular: S = V(N); plane: S = sin²(2φ) V(N), sin²(2φ) = 4b²/(a² + 4b²)
    (polarizers along the image axes); V = :func:`visibility` with ``bandwidth``.
    Dark field (``"dark"``, ``"plane-dark"``): I = ℓ + (1 − ℓ) S; bright field:
    I = 1 − (1 − ℓ) S, ℓ = ``leak``. Where Δ = 0 the derivatives are taken as 0.

    Returns
    -------
    value, d_a, d_b : numpy.ndarray
        I, ∂I/∂a and ∂I/∂b (m/N); the derivatives are None when ``derivatives`` is False.
    """
    check_polariscope(polariscope)
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    delta = stress_difference(a, b)
    plane = polariscope.startswith("plane")
    if not (plane or bandwidth or leak):  # DESIGN.md §3's circular polariscope, fewest steps
        value, sin2, _ = _double_angle((np.pi / fringe_value) * delta, derivatives, False)
        sign = -1.0 if outside_light(polariscope) else 1.0
        if sign < 0:
            value = 1.0 - value
        if not derivatives:
            return value, None, None
        # ∂I/∂a = ±π sin 2πN · a/(Δ f_σ), ∂I/∂b = ±π sin 2πN · 4b/(Δ f_σ)
        w = (sign * np.pi / fringe_value) * sin2 / np.maximum(delta, 1e-300)
        return value, w * a, (4.0 * w) * b
    value, slope = visibility(delta / fringe_value, bandwidth, derivatives)
    d_a = d_b = None
    if plane or derivatives:
        safe = np.where(delta > 0, delta, 1.0)
    if derivatives:  # ∂Δ/∂a = a/Δ, ∂Δ/∂b = 4b/Δ
        w = slope / (fringe_value * safe)
        d_a, d_b = w * a, 4.0 * w * b
    if plane:
        cos2, sin2 = a / safe, 2.0 * b / safe  # cos 2φ, sin 2φ
        q = sin2 * sin2
        if derivatives:
            v_over = value / safe
            # ∂q/∂a = −2 cos2φ sin²2φ / Δ, ∂q/∂b = 4 cos²2φ sin2φ / Δ
            d_a = q * d_a - 2.0 * cos2 * q * v_over
            d_b = q * d_b + 4.0 * cos2 * cos2 * sin2 * v_over
        value = q * value
    depth = 1.0 - leak
    if outside_light(polariscope):
        value = 1.0 - depth * value
        depth = -depth
    elif leak:
        value = leak + depth * value
    if derivatives and depth != 1.0:
        d_a, d_b = depth * d_a, depth * d_b
    return value, d_a, d_b


def intensity_from_order(order, polariscope="dark", i0=1.0, bandwidth=0.0, leak=0.0):
    """Circular-polariscope light of fringe order N: I0 ℓ + I0 (1 − ℓ) V(N) (dark) or
    I0 (1 − (1 − ℓ) V(N)) (bright), V = :func:`visibility` (sin²(πN) for no bandwidth).

    A plane polariscope also needs the principal direction: :func:`intensity_partials`.
    """
    check_polariscope(polariscope)
    if polariscope.startswith("plane"):
        raise ValueError(f"polariscope {polariscope!r} needs the stress direction, not only "
                         "the fringe order: use intensity_partials")
    value = visibility(order, bandwidth)[0]
    depth = 1.0 - leak
    return i0 * (1.0 - depth * value if outside_light(polariscope) else leak + depth * value)


def intensity(x, y, beta, f_n, f_t, radius, fringe_value, polariscope="dark", i0=1.0,
              bandwidth=0.0, leak=0.0):
    """Polariscope intensity at points (x, y) (m) of a disk under the given contact forces."""
    a_mat, b_mat = difference_basis(x, y, beta, radius)
    theta = pack_forces(f_n, f_t)
    value = intensity_partials(a_mat @ theta, b_mat @ theta, fringe_value, polariscope,
                               bandwidth, leak)[0]
    return i0 * value


def intensity_jacobian(a_mat, b_mat, theta, fringe_value, polariscope="dark", i0=1.0,
                       bandwidth=0.0, leak=0.0):
    """Intensity and its analytic derivatives with respect to θ.

    ``a_mat``, ``b_mat`` from :func:`difference_basis`; ``theta`` (N).
    Returns ``(I, J)``: I (P,), J = ∂I/∂θ (P, 2K) in 1/N
    (:func:`intensity_partials` through a = Aθ, b = Bθ). Where Δσ = 0 the
    derivative of |·| is taken as 0 (the intensity is stationary there).
    """
    value, d_a, d_b = intensity_partials(a_mat @ theta, b_mat @ theta, fringe_value,
                                         polariscope, bandwidth, leak)
    return i0 * value, i0 * (d_a[:, None] * a_mat + d_b[:, None] * b_mat)
