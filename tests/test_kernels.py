"""The fits' numeric kernels against slow reference implementations of their formulas.

The references below are the straightforward forms (``np.sin``/``np.cos``/``np.hypot``,
``einsum``, one basis call per shift); the package's kernels rearrange them for speed
(one tangent for sin² and sin 2φ, in-place products, one BLAS product for the contact
arcs). Each must agree to 1e-12 of the array's largest magnitude: an elementwise
relative bound is meaningless where a value crosses zero (sin 2πN at every fringe),
and both forms carry the rounding of the phase there.
"""

import cv2
import numpy as np
import pandas as pd
import pytest

from photoforce import photoelastic as pe
from photoforce import solve, synth
from photoforce.camera import Camera, gaussian_blur
from photoforce.config import Scene, SizeClass
from photoforce.solve.model import sample_mask
from photoforce.solve.start import MAP_STEP_PX, MAP_STRIDE, MAP_WIDEN_PX, GradientMap
from photoforce.tables import WALL

R, FS, MPP = 3e-3, 200.0, 1e-4
TOL = 1e-12


def close(new, ref, tol=TOL):
    """|new − ref| ≤ tol · max|ref| everywhere (same shapes)."""
    new, ref = np.asarray(new), np.asarray(ref)
    assert new.shape == ref.shape
    scale = np.abs(ref).max()
    assert np.abs(new - ref).max() <= tol * scale, np.abs(new - ref).max() / scale


# --- slow references: the formulas as first written -------------------------------------

def ref_difference_basis(x, y, beta, radius, half_angle=0.0):
    beta = np.atleast_1d(np.asarray(beta, dtype=float))
    if half_angle > 0:
        k = np.arange(1, pe.ARC_NODES + 1) * np.pi / (pe.ARC_NODES + 1)
        delta, weight = half_angle * np.cos(k), np.sin(k) ** 2
        weight = weight / weight.sum()
        nodes = (beta[:, None] + delta[None, :]).ravel()
        a, b = ref_difference_basis(x, y, nodes, radius)
        turn = np.stack((np.stack((np.cos(delta), np.sin(delta))),
                         np.stack((-np.sin(delta), np.cos(delta)))))
        n = a.shape[0]
        a = np.einsum("pksi,ois,s->pko", a.reshape(n, beta.size, pe.ARC_NODES, 2), turn, weight)
        b = np.einsum("pksi,ois,s->pko", b.reshape(n, beta.size, pe.ARC_NODES, 2), turn, weight)
        return a.reshape(n, 2 * beta.size), b.reshape(n, 2 * beta.size)
    x = np.asarray(x, dtype=float).reshape(-1, 1)
    y = np.asarray(y, dtype=float).reshape(-1, 1)
    rx = x - radius * np.cos(beta)
    ry = y - radius * np.sin(beta)
    rho2 = np.maximum(rx * rx + ry * ry, (1e-9 * radius) ** 2)
    g = (-2.0 / np.pi) / (rho2 * rho2)
    c, s = np.cos(beta), np.sin(beta)
    proj = np.stack((-(c * rx + s * ry), c * ry - s * rx), axis=2)
    n, k = rx.shape
    a = ((g * (rx * rx - ry * ry))[:, :, None] * proj).reshape(n, 2 * k)
    b = ((g * (rx * ry))[:, :, None] * proj).reshape(n, 2 * k)
    return a, b


def ref_visibility(order, bandwidth=0.0, derivative=True):
    order = np.asarray(order, dtype=float)
    if not bandwidth:
        return (np.sin(np.pi * order) ** 2,
                np.pi * np.sin(2.0 * np.pi * order) if derivative else None)
    damp = np.exp(-2.0 * (np.pi * bandwidth * order) ** 2)
    cos2, sin2 = np.cos(2.0 * np.pi * order), np.sin(2.0 * np.pi * order)
    value = 0.5 * (1.0 - cos2 * damp)
    slope = damp * (np.pi * sin2 + 2.0 * (np.pi * bandwidth) ** 2 * order * cos2)
    return value, (slope if derivative else None)


def ref_intensity_partials(a, b, fs, polariscope, bandwidth, leak):
    """I, ∂I/∂a, ∂I/∂b from Δ = hypot(a, 2b), V(Δ/f_σ), the isoclinic factor and the leak."""
    delta = np.hypot(a, 2.0 * b)
    value, slope = ref_visibility(delta / fs, bandwidth)
    safe = np.where(delta > 0, delta, 1.0)
    d_a, d_b = slope * a / (fs * safe), slope * 4.0 * b / (fs * safe)
    if polariscope.startswith("plane"):
        cos2, sin2 = a / safe, 2.0 * b / safe
        q = sin2 * sin2
        d_a = q * d_a - 2.0 * cos2 * q * value / safe
        d_b = q * d_b + 4.0 * cos2 * cos2 * sin2 * value / safe
        value = q * value
    depth = 1.0 - leak
    if polariscope.endswith("bright"):
        return 1.0 - depth * value, -depth * d_a, -depth * d_b
    return leak + depth * value, depth * d_a, depth * d_b


def ref_power(fx, fy, phase, blur_px):
    """GradientMap's squared-gradient model and its derivatives, from sin/cos of πf."""
    sx, cx1 = np.sin(np.pi * fx), np.cos(np.pi * fx)
    sy, cy1 = np.sin(np.pi * fy), np.cos(np.pi * fy)
    cx, cy = 0.5 * (1.0 + cx1), 0.5 * (1.0 + cy1)
    s2x, s2y = 2.0 * sx * cx1, 2.0 * sy * cy1
    ax, ay = fx - np.round(fx), fy - np.round(fy)
    k = 4.0 * np.pi**2 * blur_px**2
    e0 = 0.125 * np.exp(-k * (ax * ax + ay * ay))
    q = s2x * s2x + s2y * s2y
    e = e0 * cx * cy
    hx = 4 * np.pi * s2x * (cx1 * cx1 - sx * sx)
    hy = 4 * np.pi * s2y * (cy1 * cy1 - sy * sy)
    gx = e0 * cy * (-0.5 * np.pi * sx * q) + e * (hx - 2 * k * ax * q)
    gy = e0 * cx * (-0.5 * np.pi * sy * q) + e * (hy - 2 * k * ay * q)
    u = 0.25 * (phase - 1.0)
    return 2 * e * q + u * q, 2 * gx + u * hx, 2 * gy + u * hy


def ref_map_call(stack, data, phase, fs, blur_px, theta):
    a, b, ax, ay, bx, by = np.einsum("knm,m->kn", stack, theta)
    n = np.maximum(np.hypot(a, 2.0 * b), 1e-300)
    gx, gy = (a * ax + 4.0 * b * bx) / n, (a * ay + 4.0 * b * by) / n
    power, px, py = ref_power(gx / fs, gy / fs, phase, blur_px)
    s = (px * gx + py * gy) / n
    coef = np.stack((px * ax + py * ay - s * a, 4.0 * (px * bx + py * by - s * b),
                     px * a, py * a, 4.0 * px * b, 4.0 * py * b)) / (n * fs)
    return power - data, np.einsum("kn,knm->nm", coef, stack)


def ref_map(patch, cx, cy, r_px, beta, scene, opts, levels, frictionless):
    """(data, phase, stack) of a GradientMap: the six bases by one basis call per shift."""
    gain, background = levels
    h, w = patch.shape
    rows, cols = np.mgrid[0:h, 0:w]
    gy, gx = np.gradient((patch - background) / gain)
    mask = sample_mask(patch.shape, cx, cy, r_px, beta, opts, every_pixel=True,
                       widen_px=MAP_WIDEN_PX)
    light = np.clip((patch - background) / gain, 0.0, 1.0)
    sel = mask & (rows % MAP_STRIDE == 0) & (cols % MAP_STRIDE == 0)
    mpp, step = scene.meters_per_pixel, MAP_STEP_PX
    x, y = (cols[sel] - cx) * mpp, (rows[sel] - cy) * mpp

    def basis(dx, dy):
        a, b = ref_difference_basis(x + dx * mpp, y + dy * mpp, beta, r_px * mpp)
        return (a[:, 0::2], b[:, 0::2]) if frictionless else (a, b)

    a, b = basis(0.0, 0.0)
    (a1, b1), (a0, b0) = basis(step, 0.0), basis(-step, 0.0)
    ax, bx = (a1 - a0) / (2 * step), (b1 - b0) / (2 * step)
    (a1, b1), (a0, b0) = basis(0.0, step), basis(0.0, -step)
    ay, by = (a1 - a0) / (2 * step), (b1 - b0) / (2 * step)
    return ((gx * gx + gy * gy)[sel], 4.0 * light[sel] * (1.0 - light[sel]),
            np.stack((a, b, ax, ay, bx, by)))


# --- inputs -------------------------------------------------------------------------------

def disk_points(rng, n):
    """n points uniform in the disk of radius 0.97 R (m)."""
    r, phi = 0.97 * R * np.sqrt(rng.uniform(0, 1, n)), rng.uniform(0, 2 * np.pi, n)
    return r * np.cos(phi), r * np.sin(phi)


def loaded_difference(rng, n, k=4, fringes=8.0):
    """a, b (N/m) at n disk points of a k-contact load of up to ``fringes`` fringes."""
    x, y = disk_points(rng, n)
    beta = np.sort(rng.uniform(0, 2 * np.pi, k))
    f_n = pe.force_from_fringes(rng.uniform(0.1, fringes, k), 2 * R, FS)
    theta = pe.pack_forces(f_n, rng.uniform(-0.5, 0.5, k) * f_n)
    a_mat, b_mat = ref_difference_basis(x, y, beta, R)
    return a_mat @ theta, b_mat @ theta


# --- tests --------------------------------------------------------------------------------

@pytest.mark.parametrize("half_angle", [0.0, 0.02, 0.1])
@pytest.mark.parametrize("k", [1, 4, 9])
def test_difference_basis_matches_reference(k, half_angle):
    rng = np.random.default_rng(k)
    x, y = disk_points(rng, 3000)
    x[:3], y[:3] = R, 0.0  # on a contact point (β = 0 below): the |ρ| floor
    beta = np.r_[0.0, rng.uniform(0, 2 * np.pi, k - 1)]
    new, ref = pe.difference_basis(x, y, beta, R, half_angle), \
        ref_difference_basis(x, y, beta, R, half_angle)
    for n, r in zip(new, ref, strict=True):
        for col in range(2 * k):  # each column on its own scale
            close(n[:, col], r[:, col])
    # a scalar point and a scalar angle
    for n, r in zip(pe.difference_basis(1e-3, -2e-3, 0.4, R),
                    ref_difference_basis(1e-3, -2e-3, 0.4, R), strict=True):
        close(n, r)


@pytest.mark.parametrize("polariscope", pe.POLARISCOPES)
@pytest.mark.parametrize("bandwidth,leak", [(0.0, 0.0), (0.06, 0.0), (0.0, 0.03), (0.06, 0.03)])
def test_intensity_partials_match_reference(polariscope, bandwidth, leak):
    rng = np.random.default_rng(3)
    a, b = loaded_difference(rng, 20000)
    a[:2], b[:2] = 0.0, 0.0  # Δ = 0: derivatives taken as 0
    ref = ref_intensity_partials(a, b, FS, polariscope, bandwidth, leak)
    new = pe.intensity_partials(a, b, FS, polariscope, bandwidth, leak)
    for n, r in zip(new, ref, strict=True):
        close(n, r)
    assert np.all(new[1][:2] == 0) and np.all(new[2][:2] == 0)
    value, d_a, d_b = pe.intensity_partials(a, b, FS, polariscope, bandwidth, leak, False)
    assert d_a is None and d_b is None
    close(value, ref[0])
    # scalars in, scalars out
    one = pe.intensity_partials(a[5], b[5], FS, polariscope, bandwidth, leak)
    assert all(np.ndim(v) == 0 for v in one)
    for n, r in zip(one, ref, strict=True):
        assert abs(n - r[5]) <= TOL * np.abs(r).max()


@pytest.mark.parametrize("bandwidth", [0.0, 0.04])
def test_visibility_matches_reference(bandwidth):
    order = np.r_[0.0, 0.5, 1.0, 1.5, np.linspace(0.0, 25.0, 10001)]  # peaks, zeros, poles of tan
    for derivative in (True, False):
        new, ref = pe.visibility(order, bandwidth, derivative), \
            ref_visibility(order, bandwidth, derivative)
        close(new[0], ref[0])
        if derivative:
            close(new[1], ref[1])
        else:
            assert new[1] is None
    value, slope = pe.visibility(0.3, bandwidth)
    ref = ref_visibility(0.3, bandwidth)
    assert value == pytest.approx(ref[0], rel=TOL) and slope == pytest.approx(ref[1], rel=TOL)
    assert pe.stress_difference(3.0, 2.0) == pytest.approx(5.0, rel=1e-15)


def rendered_grain(seed, fringes, frictionless):
    """A 4-contact r = 30 px grain through the default camera, its scene and levels."""
    rng = np.random.default_rng(seed)
    camera = Camera()
    scene = Scene(meters_per_pixel=MPP, fringe_value=FS, size_classes=(SizeClass("s", 30.0),),
                  friction=0.0 if frictionless else 0.5, blur_px=camera.blur_px)
    beta = np.sort(rng.uniform(0, 2 * np.pi, 4)) + 0.01 * np.arange(4)
    f_n = pe.force_from_fringes(rng.uniform(0.5, 1.0, 4) * fringes, 60 * MPP, FS)
    f_t = 0.0 if frictionless else rng.uniform(-0.3, 0.3, 4) * f_n
    size, c = 76, 37.8
    grains = pd.DataFrame({"id": [0], "x": [c * MPP], "y": [c * MPP], "r": [30 * MPP]})
    contacts = pd.DataFrame({"contact_id": range(4), "i": 0, "j": WALL, "wall": "left",
                             "beta": beta, "f_n": f_n, "f_t": f_t})
    frame = synth.render_frame(grains, contacts, scene, (size, size), camera=camera, seed=seed)
    theta = f_n if frictionless else pe.pack_forces(f_n, f_t)
    return frame.fringe / camera.full_scale, c, beta, scene, (camera.gain, camera.background), theta


@pytest.mark.parametrize("frictionless", [False, True])
@pytest.mark.parametrize("fringes", [0.5, 3.0, 9.0])
def test_gradient_map_matches_reference(fringes, frictionless):
    """The map's bases, residual, Jacobian and line scans against the sin/cos form."""
    image, c, beta, scene, levels, theta = rendered_grain(int(10 * fringes), fringes,
                                                          frictionless)
    opts = solve.solve_options(scene)
    gmap = GradientMap(image, c, c, 30.0, beta, scene, opts, levels, frictionless)
    data, phase, stack = ref_map(image, c, c, 30.0, beta, scene, opts, levels, frictionless)
    np.testing.assert_array_equal(gmap.data, data)
    np.testing.assert_array_equal(gmap.phase, phase)
    for new, ref in zip(gmap._stack, stack, strict=True):
        close(new, ref)
    rng = np.random.default_rng(1)
    for trial in (theta, theta * rng.uniform(0.5, 2.0, theta.size), 0.05 * theta):
        r_ref, j_ref = ref_map_call(gmap._stack, data, phase, FS, scene.blur_px, trial)
        r_new, j_new = gmap(trial)
        close(r_new, r_ref)
        close(j_new, j_ref)
        close(gmap(trial, jac=False)[0], r_ref)
    steps = np.geomspace(0.05, 12.0, 30)
    unit = theta / np.abs(theta).max() * pe.force_from_fringes(1.0, 60 * MPP, FS)
    ref = [(ref_map_call(gmap._stack, data, phase, FS, scene.blur_px, 0.3 * theta + t * unit)[0]
            ** 2).sum() for t in steps]
    close(gmap.line_cost(0.3 * theta, unit, steps), np.array(ref))


@pytest.mark.parametrize("shape", [(40, 37), (40, 37, 1), (52, 50, 9), (9, 11, 3)])
@pytest.mark.parametrize("sigma", [0.3, 0.7, 1.6])
def test_gaussian_blur_is_cv2_gaussian_blur(shape, sigma):
    """Bit for bit the ±ceil(3.5σ) cv2.GaussianBlur with reflecting borders."""
    image = np.random.default_rng(0).random(shape)
    size = 2 * int(np.ceil(3.5 * sigma)) + 1
    ref = cv2.GaussianBlur(image, (size, size), sigma, borderType=cv2.BORDER_REFLECT)
    np.testing.assert_array_equal(gaussian_blur(image, sigma), ref)
    np.testing.assert_array_equal(gaussian_blur(image, 0.0), image)


def ref_stress_field(x, y, beta, f_n, f_t, radius, thickness):
    """Flamant's point-load stresses summed over the contacts plus the isotropic term."""
    x, y = np.asarray(x, float).reshape(-1, 1), np.asarray(y, float).reshape(-1, 1)
    beta = np.atleast_1d(np.asarray(beta, float))
    f_n = np.broadcast_to(np.asarray(f_n, float), beta.shape)
    f_t = np.broadcast_to(np.asarray(f_t, float), beta.shape)
    rx, ry = x - radius * np.cos(beta), y - radius * np.sin(beta)
    rho2 = np.maximum(rx * rx + ry * ry, (1e-9 * radius) ** 2)
    fx = -f_n * np.cos(beta) - f_t * np.sin(beta)
    fy = -f_n * np.sin(beta) + f_t * np.cos(beta)
    w = -(2.0 / (np.pi * thickness)) * (fx * rx + fy * ry) / (rho2 * rho2)
    iso = f_n.sum() / (np.pi * 2.0 * radius * thickness)
    return np.column_stack(((w * rx * rx).sum(1) + iso, (w * ry * ry).sum(1) + iso,
                            (w * rx * ry).sum(1)))


@pytest.mark.parametrize("k", [1, 3, 12])
def test_stress_field_matches_reference(k):
    rng = np.random.default_rng(k)
    x, y = disk_points(rng, 2000)
    beta = rng.uniform(0, 2 * np.pi, k)
    f_n, f_t = rng.uniform(0.1, 2.0, k), rng.uniform(-0.5, 0.5, k)
    new = pe.stress_field(x, y, beta, f_n, f_t, R, 3e-3)
    ref = ref_stress_field(x, y, beta, f_n, f_t, R, 3e-3)
    for col in range(3):
        close(new[:, col], ref[:, col])
    close(pe.stress_field(1e-3, 0.0, 0.3, 1.0, 0.0, R, 3e-3),
          ref_stress_field(1e-3, 0.0, 0.3, 1.0, 0.0, R, 3e-3))
