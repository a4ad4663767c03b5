"""Where a grain's intensity fit starts: the gradient map, its scans and the rescue.

No search over fringe orders of the intensity: the squared image gradient is fitted
first (:class:`GradientMap`). Demodulated by the pixel's own phase, 4I(1 − I), it is
a smooth function of the local fringe density |∇N| instead of oscillating with every
fringe: a scan of uniform loads, then LM in f_n alone, then in (f_n, f_t), give each
contact's load to a few tenths of a fringe (:func:`gradient_start`). When the
intensity fit from there fails, :func:`rescue_starts` offers other minima of the map
(one-contact scans and per-contact rescalings); :func:`scale_scan` gives further
starts along the ray of the first; :func:`pair_starts` joint moves of two contacts
from a stiff fit.
"""

from __future__ import annotations

import copy
from functools import cache

import numpy as np

from photoforce import photoelastic as pe
from photoforce.camera import gaussian_blur
from photoforce.solve.model import one_fringe_force, sample_mask
from photoforce.solve.network import balance_matrix
from photoforce.solve.optimise import LMResult, levenberg_marquardt, project_cone

MAP_STRIDE = 2  # the map uses every 2nd pixel row and column: it is smooth, a quarter suffices
MAP_STEP_PX = 0.25  # half step (px) of the central differences of the bases (∇a, ∇b)
MAP_WIDEN_PX = 1.0  # rim band and contact discs widened by a pixel: the gradient reaches one more
MAP_NOISE = 0.04  # pixel noise (× gain) up to which the map of the patch as recorded starts well
# (independent-renderer sweep, noise 0.04: median error 0.16 %; at 0.12 the map's start missed 4
# of a frame's 5 calibration grains by ~30 %, from the true start all 5 fit): a noisier patch
# is smoothed first, so that its map's gradient noise is no larger than at this noise
MAP_SMOOTHING_PX = tuple(0.25 * k for k in range(13))  # the smoothing widths tried: 0 … 3 px
MAP_SMOOTHING_FRACTION = 0.1  # … and at most this share of the radius
RESCUE_FACTORS = (0.3, 0.6, 1.5)  # a contact's load rescaled by these: weaker and stiffer minima
DISTINCT_FRINGES = 0.25  # minima closer than this (fringes, any entry) are the same start
SCALE_SCAN_RANGE = (0.8, 1.25)  # the ray scan's scale s spans ±25 %, geometrically
SCALE_SCAN_SELF = 0.03  # minima with |ln s| below this are the start itself
PAIR_STEP_FRINGES = 0.5  # the pair search moves two contacts' normal loads by half a fringe each


class GradientMap:
    """The squared image gradient near a grain as a smooth function of θ (the start's model).

    Locally the fringe pattern is a plane wave I = ½ − ½A cos 2πN of f = ∇N
    fringes/px and contrast A (sampled at 2×2 points per pixel, blurred: A < 1 at
    high f, aliased above 0.5/px); its squared central-difference gradient is
    ¼ q(f) A² sin² 2πN, q = sin² 2πf_x + sin² 2πf_y (:meth:`_power`). The pixel's
    own phase is read off the image, A² sin² 2πN = A² − 1 + 4I(1 − I), so the
    model is a smooth function of |∇N| that does not oscillate with each fringe:
    fitting it gives each contact's load to a few tenths of a fringe without a
    search over fringe orders.

    Parameters
    ----------
    patch : numpy.ndarray
        The grain's patch of the fringe image (fractions of full scale).
    cx, cy, r_px : float
        Disk in patch pixel coordinates (px).
    beta : numpy.ndarray
        Contact angles (rad).
    scene : Scene
        Pixel size, fringe value and blur.
    opts : SolveOptions
        The rim band and contact discs (widened by :data:`MAP_WIDEN_PX`).
    levels : tuple of float
        (gain, background) taken off the patch (fractions of full scale).
    frictionless : bool
        θ holds f_n only.
    stride : int
        Every ``stride``-th pixel row and column is used.

    Attributes
    ----------
    data : numpy.ndarray
        The image's squared central-difference gradient (levels removed).
    phase : numpy.ndarray
        4I(1 − I) at the same pixels.
    m : int
        Length of θ; a map is an LM problem (:mod:`photoforce.solve.optimise`).
    """

    def __init__(self, patch, cx, cy, r_px, beta, scene, opts, levels, frictionless,
                 stride=MAP_STRIDE):
        gain, background = levels
        h, w = patch.shape
        rows, cols = np.mgrid[0:h, 0:w]
        gy, gx = np.gradient((patch - background) / gain)
        mask = sample_mask(patch.shape, cx, cy, r_px, beta, opts, every_pixel=True,
                           widen_px=MAP_WIDEN_PX)
        light = np.clip((patch - background) / gain, 0.0, 1.0)
        sel = mask & (rows % stride == 0) & (cols % stride == 0)
        self.data = (gx * gx + gy * gy)[sel]
        self.phase = 4.0 * light[sel] * (1.0 - light[sel])  # A² sin²(2πN) at full contrast
        mpp, radius, step = scene.meters_per_pixel, r_px * scene.meters_per_pixel, MAP_STEP_PX
        x, y = (cols[sel] - cx) * mpp, (rows[sel] - cy) * mpp

        # the bases at the pixels and at the four half-steps, in one call
        shifts = ((0.0, 0.0), (step, 0.0), (-step, 0.0), (0.0, step), (0.0, -step))
        a, b = pe.difference_basis(np.concatenate([x + dx * mpp for dx, _ in shifts]),
                                   np.concatenate([y + dy * mpp for _, dy in shifts]),
                                   beta, radius)
        if frictionless:
            a, b = a[:, 0::2], b[:, 0::2]
        a, ax1, ax0, ay1, ay0 = np.split(a, len(shifts))
        b, bx1, bx0, by1, by0 = np.split(b, len(shifts))
        ax, bx = (ax1 - ax0) / (2 * step), (bx1 - bx0) / (2 * step)
        ay, by = (ay1 - ay0) / (2 * step), (by1 - by0) / (2 * step)
        self.fringe_value, self.blur_px = scene.fringe_value, scene.blur_px
        # All six bases in one (6, n, m) stack: one product per evaluation.
        self._set_stack(np.stack((a, b, ax, ay, bx, by)))

    def _set_stack(self, stack):
        self._stack = np.ascontiguousarray(stack)
        self.m = self._stack.shape[2]
        self._flat = self._stack.reshape(-1, self.m)

    def normal(self) -> GradientMap:
        """The same map in f_n alone (the even columns of a frictional map's bases)."""
        view = copy.copy(self)
        view._set_stack(self._stack[:, :, 0::2])
        return view

    def _power(self, freq, phase, derivatives=True):
        """Squared central-difference gradient of a plane fringe wave at each pixel's phase.

        ``freq``: (fx, fy) stacked on the first axis (fringes/px). The wave is sampled
        at 2×2 points per pixel (amplitude cos(πf/2) per axis; above 0.5/px it aliases
        to f − round(f)), blurred (at the aliased frequency) and central-differenced
        ((f sinc 2f)² = sin²(2πf)/(4π²)); ``phase`` (4I(1 − I) of the data, broadcast
        against f) sets sin² 2πN. Returns G and (∂G/∂fx, ∂G/∂fy) stacked like ``freq``
        (None if ``derivatives`` is False).
        """
        # cos²(πf/2), sin πf and sin 2πf of both axes from t = tan(πf/2): one transcendental
        t = np.tan((0.5 * np.pi) * freq)
        c = 1.0 / (1.0 + t * t)  # cos²(πf/2)
        s1 = (2.0 * t) * c  # sin πf
        s2 = (2.0 * s1) * (2.0 * c - 1.0)  # sin 2πf = 2 sin πf cos πf
        alias = freq - np.rint(freq)
        k = 4.0 * np.pi**2 * self.blur_px**2
        e0 = 0.125 * np.exp(-k * (alias * alias).sum(axis=0))  # 0.5π²/(4π²) = 1/8
        q = (s2 * s2).sum(axis=0)  # sin² 2πfx + sin² 2πfy
        e = e0 * c[0] * c[1]
        # At the pixel's phase: G = ¼ q (A² − 1 + 4I(1 − I)) = 2e q + ¼ q (4I(1 − I) − 1).
        v = 2.0 * e + 0.25 * (phase - 1.0)
        if not derivatives:
            return v * q, None
        # ∂G/∂fx = v ∂qx/∂fx − q (π e0 cy sin πfx + 4k e ax), d cos²(πf/2)/df = −(π/2) sin πf,
        # ∂qx/∂fx = 4π sin 2πf cos 2πf, cos 2πf = 1 − 2 sin²πf (and x ↔ y)
        h = (4.0 * np.pi) * s2 * (1.0 - 2.0 * s1 * s1)
        return v * q, v * h - q * ((np.pi * e0) * c[::-1] * s1 + (4.0 * k) * e * alias)

    def line_cost(self, theta, direction, steps):
        """Misfit Σr² at θ + t·direction (N) for each t of ``steps`` (two basis products)."""
        base = (self._flat @ theta).reshape(6, 1, -1)
        slope = (self._flat @ direction).reshape(6, 1, -1)
        a, b, ax, ay, bx, by = base + np.asarray(steps, float)[None, :, None] * slope
        n = np.maximum(pe.stress_difference(a, b), 1e-300) * self.fringe_value
        freq = np.stack((a * ax + 4.0 * b * bx, a * ay + 4.0 * b * by)) / n
        power = self._power(freq, self.phase, derivatives=False)[0]
        return ((power - self.data) ** 2).sum(axis=1)

    def __call__(self, theta, jac=True):
        """(residual, Jacobian) of the modelled minus the measured squared gradient at θ (N)."""
        basis = (self._flat @ theta).reshape(6, -1)  # a, b, ax, ay, bx, by
        a, b = basis[0], basis[1]
        n = np.maximum(pe.stress_difference(a, b), 1e-300)
        b4 = 4.0 * b
        grad = (a * basis[2:4] + b4 * basis[4:6]) / n  # (gx, gy)
        power, slope = self._power(grad / self.fringe_value, self.phase, jac)
        r = power - self.data
        if not jac:
            return r, None
        # ∂G/∂θ = (px ∂gx + py ∂gy)/f_σ with ∂g = (∂(a a' + 4 b b') − g ∂n)/n, ∂n = (a A + 4 b B)/n,
        # collected as one weighted sum of the six bases.
        s = (slope * grad).sum(axis=0) / n
        coef = np.empty_like(basis)
        coef[0] = (slope * basis[2:4]).sum(axis=0) - s * a
        coef[1] = 4.0 * ((slope * basis[4:6]).sum(axis=0) - s * b)
        np.multiply(slope, a, out=coef[2:4])
        np.multiply(slope, b4, out=coef[4:6])
        coef *= 1.0 / (n * self.fringe_value)
        return r, np.einsum("kn,knm->nm", coef, self._stack, optimize=False)


def admitted_balance(beta, frictionless) -> np.ndarray:
    """The balance rows (ΣFx, ΣFy[, Σf_t]) that a grain's loads can meet without vanishing.

    :func:`~photoforce.solve.network.balance_matrix`, except where it admits no load
    but zero: a frictionless grain of two contacts that are not exactly opposite (two
    radial forces balance only if they are collinear). A body under two forces is in
    equilibrium when they are equal, opposite and along the line joining their points;
    the frictionless model holds the normal parts of that pair, equal at both contacts
    (their tangential parts, ± F sin(δ/2) for contacts δ from opposite, are what the
    model leaves out). So the balance's weakest direction, the equal pair, is dropped:
    the rows keep f_n,0 = f_n,1 and the pixels fit the common load. For contacts
    exactly opposite this is the balance itself.

    Parameters
    ----------
    beta : array_like
        Contact angles (rad).
    frictionless : bool
        θ holds f_n only.

    Returns
    -------
    numpy.ndarray
        (2 or 3, len θ): rows in the units of ``balance_matrix`` (N per N).
    """
    bal = balance_matrix(beta, frictionless)
    if bal.shape[1] > bal.shape[0]:  # a null space of nonzero loads
        return bal
    u, s, vt = np.linalg.svd(bal, full_matrices=False)
    return (u[:, :-1] * s[:-1]) @ vt[:-1]


def balanced_start(theta, beta, mu, frictionless) -> np.ndarray:
    """The load nearest to θ (N) that meets :func:`admitted_balance`, projected onto the cone."""
    bal = admitted_balance(beta, frictionless)
    theta = theta - bal.T @ np.linalg.lstsq(bal @ bal.T, bal @ theta, rcond=None)[0]
    return project_cone(theta, mu, frictionless)


def start_scales(opts) -> np.ndarray:
    """Loads (fringes at the diameter) of the scans: ``start_levels`` over ``start_fringes``."""
    return np.geomspace(opts.start_fringes[0], opts.start_fringes[1], opts.start_levels)


def fit_map(gmap: GradientMap, theta, scene, opts, frictionless) -> LMResult:
    """The gradient map's LM fit from θ (N): ``opts.start_iter`` iterations, ``start_ftol``."""
    return levenberg_marquardt(gmap, theta, scene.friction, frictionless,
                               min(opts.max_iter, opts.start_iter), opts.start_ftol,
                               trial_jacobian=False)


def uniform_scan(gmap: GradientMap, beta, f_1, opts, d=1):
    """Uniform normal loads s·f_1 at the local minima of the map's misfit, best first.

    Parameters
    ----------
    gmap : GradientMap
        The map (in f_n alone for ``d`` = 1).
    beta : numpy.ndarray
        Contact angles (rad).
    f_1 : float
        Force of one fringe at the grain's diameter (N).
    opts : SolveOptions
        s spans ``start_fringes`` in ``start_levels`` geometric steps.
    d : int
        Unknowns per contact of the map (2: f_t = 0 in the scan).

    Returns
    -------
    list of (bool, numpy.ndarray)
        (interior, f_n in N) per minimum; interior is False for the lowest s. The
        scan costs one basis product (the map's frequencies scale with s).
    """
    unit = np.zeros(beta.size * d)
    unit[0::d] = f_1
    scales = start_scales(opts)
    cost = gmap.line_cost(np.zeros_like(unit), unit, scales)
    minima = np.r_[True, cost[1:] <= cost[:-1]] & np.r_[cost[:-1] <= cost[1:], True]
    return [(i > 0, unit[0::d] * scales[i])
            for i in sorted(np.flatnonzero(minima), key=lambda i: cost[i])]


@cache
def gradient_noise_gain(smoothing_px: float) -> float:
    """Σ|∇h|² of the impulse response h of a Gaussian smoothing of σ = ``smoothing_px``
    (``camera.gaussian_blur``) followed by central differences: the variance of the
    squared-gradient map's noise term per unit pixel noise variance (1 unsmoothed)."""
    delta = np.zeros((41, 41))
    delta[20, 20] = 1.0
    gy, gx = np.gradient(gaussian_blur(delta, smoothing_px))
    return float((gx * gx + gy * gy).sum())


def map_smoothing(noise: float, r_px: float) -> float:
    """σ (px) of the Gaussian a patch is smoothed with before its gradient map: the least of
    :data:`MAP_SMOOTHING_PX` (at most :data:`MAP_SMOOTHING_FRACTION` r) that brings the
    map's noise, ``noise``² × :func:`gradient_noise_gain`, down to :data:`MAP_NOISE`²
    (``noise``: the pixel noise in units of the gain; 0 below :data:`MAP_NOISE`). The map
    models the smoothing as blur."""
    if noise <= MAP_NOISE:
        return 0.0
    top = MAP_SMOOTHING_FRACTION * r_px
    for width in MAP_SMOOTHING_PX:
        if width >= top or noise * noise * gradient_noise_gain(width) <= MAP_NOISE**2:
            return min(width, top)
    return min(MAP_SMOOTHING_PX[-1], top)


def gradient_start(patch, cx, cy, r_px, beta, scene, opts, levels, frictionless, noise=0.0):
    """The gradient map of a grain and the start it gives.

    :class:`GradientMap` is first fitted in f_n alone (f_t = 0: the map is weak in
    the tangential loads, and a poor f_t, once balanced, drags f_n away) by LM
    (:func:`fit_map`) from the ``opts.start_keep`` best uniform loads of
    :func:`uniform_scan` (and its best interior one, if none of those is), the lowest
    misfit kept; then, for a frictional scene, the map in (f_n, f_t) from there. A
    map with too few pixels gives a uniform 1-fringe load.

    Parameters
    ----------
    patch, cx, cy, r_px, beta, scene, opts, levels, frictionless
        As for :class:`GradientMap`.
    noise : float
        The patch's pixel noise in units of the gain: above :data:`MAP_NOISE` the patch
        is smoothed first (:func:`map_smoothing`), the map's blur widened to match.

    Returns
    -------
    gmap : GradientMap
        The map (for the rescue).
    theta : numpy.ndarray
        The start (N), not yet balanced.
    """
    f_1 = one_fringe_force(r_px, scene)
    smoothing = map_smoothing(noise, r_px)
    if smoothing:
        patch = gaussian_blur(patch, smoothing)
        scene = scene.replace(blur_px=float(np.hypot(scene.blur_px, smoothing)))
    gmap = GradientMap(patch, cx, cy, r_px, beta, scene, opts, levels, frictionless)
    if gmap.data.size <= gmap.m:
        f_n = np.full(beta.size, f_1)
        return gmap, f_n if frictionless else pe.pack_forces(f_n, 0.0)
    normal = gmap if frictionless else gmap.normal()
    scan = uniform_scan(normal, beta, f_1, opts)
    keep = scan[: max(opts.start_keep, 1)]
    if not any(inner for inner, _ in keep):  # the lowest load alone: blur also
        keep += [m for m in scan if m[0]][:1]  # flattens a stiff grain's map
    f_n = min((fit_map(normal, s, scene, opts, True) for _, s in keep),
              key=lambda run: run.cost).p
    if frictionless:
        return gmap, f_n
    return gmap, fit_map(gmap, pe.pack_forces(f_n, 0.0), scene, opts, False).p


def _sweep(gmap, theta, beta, f_1, scales, d, rounds):
    """``rounds`` Gauss–Seidel sweeps of one-contact scans of the map from θ (N).

    Each contact's f_n runs over ``scales``·f_1 with its f_t/f_n kept and the others
    held; the map's misfit along such a line costs two basis products.
    """
    theta = theta.copy()
    for _ in range(rounds):
        for c in range(beta.size):
            unit = np.zeros_like(theta)
            unit[c * d] = f_1
            if d == 2 and theta[c * d] > 0:
                unit[c * d + 1] = f_1 * theta[c * d + 1] / theta[c * d]
            rest = theta.copy()
            rest[c * d:(c + 1) * d] = 0.0
            theta = rest + unit * scales[np.argmin(gmap.line_cost(rest, unit, scales))]
    return theta


def rescue_starts(gmap, first, beta, r_px, scene, opts, frictionless):
    """Starts θ (N) for a grain whose first fit failed: other minima of the gradient map.

    From the map's first fit ``first`` and from the best interior minima of
    :func:`uniform_scan`, ``opts.rescue_rounds`` Gauss–Seidel sweeps of global
    one-contact scans (:func:`_sweep`), then the map refitted by LM as in
    :func:`gradient_start`; then ``opts.rescue_rounds`` rounds in which each
    contact's load of the best minimum so far is scaled by each of
    :data:`RESCUE_FACTORS` in turn and the map refitted. A weak contact beside a
    strong one, or a grain past ~6 fringes where the map aliases and blur erases the
    gradient, sits in such a second minimum.

    Yields
    ------
    list of numpy.ndarray
        After the sweeps and again after the rescalings, the ``opts.rescue_keep``
        lowest distinct minima not yet handed out (:data:`DISTINCT_FRINGES` apart,
        and from ``first``), balanced: the caller stops once one fits.
    """
    d = 1 if frictionless else 2
    f_1 = one_fringe_force(r_px, scene)
    scales = start_scales(opts)
    uniform = [f_n if frictionless else pe.pack_forces(f_n, 0.0)
               for inner, f_n in uniform_scan(gmap, beta, f_1, opts, d) if inner]
    found = [fit_map(gmap, _sweep(gmap, theta, beta, f_1, scales, d, opts.rescue_rounds),
                     scene, opts, frictionless)
             for theta in (first, *uniform[: opts.rescue_keep - 1])]
    tried = [first]

    def best_new():
        keep = []
        for run in sorted(found, key=lambda run: run.cost):
            if all(np.abs(run.p - q).max() > DISTINCT_FRINGES * f_1 for q in tried + keep):
                keep.append(run.p)
            if len(keep) == opts.rescue_keep:
                break
        tried.extend(keep)
        return [balanced_start(p, beta, scene.friction, frictionless) for p in keep]

    yield best_new()
    for _ in range(opts.rescue_rounds):
        base = min(found, key=lambda run: run.cost).p
        for c in range(beta.size):
            for factor in RESCUE_FACTORS:
                trial = base.copy()
                trial[c * d:(c + 1) * d] *= factor
                found.append(fit_map(gmap, trial, scene, opts, frictionless))
    yield best_new()


def pair_starts(theta, beta, r_px, scene, frictionless) -> list[np.ndarray]:
    """Starts θ (N) half a fringe off a stiff fit on two contacts at once.

    Past ~10 fringes a fit can sit in a minimum where two contacts' loads are both off
    by a few tenths of a fringe: a one-contact move (the rescue's rescalings) raises
    the misfit either way, a joint move reaches the right minimum (a 12-fringe
    frictional grain: 0.4 fringe on two contacts 54° apart, cost 3.35 → 2.60, force
    errors 7 % → 0.7 %). For every pair of contacts, the four sign combinations of
    ±:data:`PAIR_STEP_FRINGES` × f_1 on their normal loads, balanced.

    Parameters
    ----------
    theta : numpy.ndarray
        The fit's forces (N), packed as the LM's θ.
    beta : numpy.ndarray
        Contact angles (rad).
    r_px : float
        Radius (px): f_1, the load of one fringe at the diameter.
    scene : Scene
        Friction and the fringe value.
    frictionless : bool
        θ holds f_n only.

    Returns
    -------
    list of numpy.ndarray
        2·k·(k − 1) starts for k contacts (none for one).
    """
    d = 1 if frictionless else 2
    step = PAIR_STEP_FRINGES * one_fringe_force(r_px, scene)
    starts = []
    for a in range(beta.size):
        for b in range(a + 1, beta.size):
            for sign_a, sign_b in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                trial = np.array(theta, dtype=float)
                trial[a * d] += sign_a * step
                trial[b * d] += sign_b * step
                starts.append(balanced_start(trial, beta, scene.friction, frictionless))
    return starts


def scale_scan(model, data, theta, levels, opts):
    """Starts along the ray s·θ, s within ±25 %: local minima of the misfit away from s = 1.

    Parameters
    ----------
    model : GrainModel
        The (pixel-centre) model.
    data : numpy.ndarray
        Image values at its fitted pixels (fractions of full scale).
    theta : numpy.ndarray
        The ray's direction, the first start (N).
    levels : tuple of float
        (gain, background).
    opts : SolveOptions
        ``4·scan // 3 + 1`` scales over :data:`SCALE_SCAN_RANGE`.

    Returns
    -------
    list of numpy.ndarray
        s·θ at the minima, lowest misfit first.
    """
    gain, background = levels
    scales = np.geomspace(*SCALE_SCAN_RANGE, 4 * opts.scan // 3 + 1)
    light = model.light_many(theta[:, None] * scales[None, :])
    cost = ((background + gain * light - data[:, None]) ** 2).sum(axis=0)
    inner = np.r_[True, cost[1:] <= cost[:-1]] & np.r_[cost[:-1] <= cost[1:], True]
    inner &= np.abs(np.log(scales)) > SCALE_SCAN_SELF
    return [theta * scales[i] for i in sorted(np.flatnonzero(inner), key=lambda i: cost[i])]
