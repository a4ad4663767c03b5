"""Inverse problem: contact forces from the fringe image (DESIGN.md §4).

Per grain, a bounded Levenberg–Marquardt fit of the vector of pixel residuals
(model − image) with the analytic Jacobian of :mod:`photoforce.photoelastic`:

- **Model.** Pixels inside the disk minus a rim band and small discs around the
  contact points (the Flamant field is singular there). The light of a pixel is
  the polariscope intensity averaged over the renderer's ``oversample²``
  sub-pixel grid (:func:`photoforce.synth.render_light`), then the camera's
  optics ``background + gain · blur(light)`` (:class:`photoforce.camera.Camera`,
  the same Gaussian blur). The design matrices A, B (a = Aθ, b = Bθ) are built
  once per grain; one evaluation is two matrix products, a sparse sub-pixel
  average and a blur of the Jacobian columns.
- **Unknowns.** θ = (f_n, f_t) per contact (N), or f_n alone for a frictionless
  scene; bounds f_n ≥ 0 and |f_t| ≤ μ f_n, kept by projecting each step onto
  the friction cone. Gain and background are fitted per grain or fixed
  (calibrated); :func:`solve_frame` calibrates them once per frame on the grains
  with the most fringes (at low fringe order gain and force are degenerate).
- **Balance.** Force and torque balance of the grain as soft residual rows,
  weight ``balance_weight·√n_pixels / f_1`` (f_1: the force of one fringe at the
  grain's diameter; ``balance_weight`` in fractions of full scale).
- **Start.** No search over fringe orders of the intensity: the squared image
  gradient is fitted first (:class:`_GradientMap`). Demodulated by the pixel's own
  phase, 4I(1 − I), it is a smooth function of the local fringe density |∇N|
  instead of oscillating with every fringe: a scan of uniform loads, then LM in
  f_n alone, then in (f_n, f_t), give each contact's load to a few tenths of a
  fringe. An LM run from there on the pixel-centre model (and, for ``restarts``
  > 1, from the minima of a scale scan) lands in the basin of the final LM on the
  full sub-pixel model. If that fit's RMS misfit stays above ``misfit``·gain, the
  rescue (:func:`_rescue_starts`: one-contact scans and per-contact rescalings of
  the map) supplies other starts and the best fit is kept; one still above is
  flagged ``poor_fit``. In :func:`solve_frame`, ``misfit`` follows the frame's
  noise, and poor fits also restart from their neighbours' reconciled forces.
- **Report.** RMS residual, converged flag, condition number of the weighted
  Jacobian, standard errors from the Gauss–Newton covariance (noise variance
  from the residual). Grains with one contact, cut by the image border (or
  flagged ``edge``), saturated or with too few pixels get no forces (NaN) and a
  flag saying why; so do fits that do not reproduce the image (``poor_fit``:
  their numbers are kept as ``f_n_fit`` for inspection, never as forces).

:func:`solve_frame` then enforces reciprocity over the whole contact network by a
sparse covariance-weighted least-squares step: unknowns one (f_n, f_t) per
contact (both directed rows carry the same values in :mod:`photoforce.tables`'
convention), each solved grain contributing the quadratic model of its pixel
misfit (its Gauss–Newton information and gradient) and its balance rows. Wall
contacts are seen from one side only. Grains run through one
:class:`~photoforce.executor.Executor` (serial, processes, dask) with identical
results.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
import pandas as pd
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from photoforce import photoelastic as pe
from photoforce.camera import gaussian_blur
from photoforce.config import Scene
from photoforce.executor import Executor, make_executor
from photoforce.tables import WALL, check_contacts, check_grains, force_vectors


@dataclass(frozen=True)
class SolveOptions:
    """Choices of the per-grain fit; :data:`PRESETS` holds the named trade-offs.

    oversample: sub-pixel samples per axis of the model (the renderer uses 2; the
    start and screening use 1, the final LM polish this);
    stride: keep every ``stride``-th pixel row and column; max_pixels: raise the
    stride until at most this many pixels are fitted; max_iter: LM iterations per
    start; restarts: starts screened by short LM runs (the gradient-map start, then
    minima of a ±25 % scale scan along it, ``scan``·4/3 levels); screen_iter:
    iterations of those runs; misfit: RMS misfit (× gain) above which a fit is
    ``poor_fit`` (and the rescue is tried first); :func:`solve_frame` lowers it to
    ``misfit_noise`` × the frame's median misfit, not below ``misfit_floor``;
    start_fringes, start_levels: range (fringes) and number of the uniform loads scanned
    for the gradient-map fit, which runs from the ``start_keep`` best of them
    (``start_iter`` iterations, tolerance ``start_ftol``);
    rescue_rounds, rescue_keep: per-contact perturbation rounds of the rescue of a
    poor fit and the starts it hands on (:func:`_rescue_starts`; 0 rounds: no rescue);
    rim_px: rim band excluded (px); contact_px, contact_frac: excluded disc around
    each contact point, radius max(contact_px, contact_frac·r) (px);
    balance_weight: weight of the balance rows (fractions of full scale per f_1,
    times √n); ftol: relative cost decrease that ends a run (coarse_ftol, if larger,
    for the pixel-centre fit that the sub-pixel polish follows, which uses every
    ``coarse_stride``-th row and column of the fitted pixels); max_saturated:
    largest fraction of saturated pixels still fitted (they are left out);
    min_pixels: fewest pixels a grain needs; max_cond: condition number above
    which a fit is flagged ``ill_conditioned`` (forces kept, with their errors);
    network_rounds: rounds in which :func:`solve_frame` refits poor_fit grains from
    their neighbours' reconciled forces; radius_range: half range (px) of the frame's
    radius-offset fit in :func:`solve_frame` (0: radii used as given).
    """

    oversample: int = 2
    stride: int = 1
    max_pixels: int = 6000
    max_iter: int = 30
    ftol: float = 1e-7
    coarse_ftol: float = 1e-3
    coarse_stride: int = 2
    restarts: int = 1
    screen_iter: int = 6
    scan: int = 20
    start_fringes: tuple[float, float] = (0.3, 20.0)
    start_levels: int = 24
    start_keep: int = 1
    start_iter: int = 20
    start_ftol: float = 1e-3
    rescue_rounds: int = 2
    rescue_keep: int = 2
    misfit: float = 0.06
    misfit_noise: float = 3.0
    misfit_floor: float = 0.02
    rim_px: float = 1.5
    contact_px: float = 3.0
    contact_frac: float = 0.1
    balance_weight: float = 0.02
    max_saturated: float = 0.25
    min_pixels: int = 20
    max_cond: float = 1e6
    network_rounds: int = 2
    radius_range: float = 1.0


PRESETS = {
    "fast": SolveOptions(stride=2, max_pixels=1500, max_iter=15, rescue_rounds=1,
                         rescue_keep=1),
    "balanced": SolveOptions(),
    "accurate": SolveOptions(max_pixels=30000, max_iter=80, restarts=3, scan=40, start_keep=2,
                             ftol=1e-12, rescue_rounds=3, rescue_keep=3),
}


def solve_options(preset: str | SolveOptions | Scene = "balanced", **changes) -> SolveOptions:
    """The options of a preset name (or a scene's ``preset`` and ``radius_fit_px``), with
    keyword changes."""
    if isinstance(preset, Scene):
        changes = {"radius_range": preset.radius_fit_px, **changes}
        preset = preset.preset
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {preset!r}")
        preset = PRESETS[preset]
    return dataclasses.replace(preset, **changes)


def balance_matrix(beta, frictionless: bool = False) -> np.ndarray:
    """Rows (ΣFx, ΣFy, Σf_t) (N) of a grain's contact forces as a linear map of θ.

    θ = (f_n,0, f_t,0, …) (or f_n only when ``frictionless``, then two rows);
    the torque row is the torque divided by the radius.
    """
    beta = np.atleast_1d(np.asarray(beta, dtype=float))
    c, s = np.cos(beta), np.sin(beta)
    if frictionless:
        return np.vstack((-c, -s))
    m = np.zeros((3, 2 * beta.size))
    m[0, 0::2], m[0, 1::2] = -c, -s
    m[1, 0::2], m[1, 1::2] = -s, c
    m[2, 1::2] = 1.0
    return m


def _blur_half_width(blur_px: float) -> int:
    """Half width (px) of :func:`photoforce.camera.gaussian_blur`'s kernel."""
    return int(np.ceil(3.5 * blur_px)) if blur_px > 0 else 0


class GrainModel:
    """The camera-model image of one grain at its fitted pixels, as a function of θ.

    ``shape``: the patch (H, W); ``cx, cy, r_px``: disk in patch pixel coordinates
    (pixel centres at integers); ``beta`` (rad); ``sample``: bool (H, W) of the
    fitted pixels; ``frictionless``: θ holds f_n only. :meth:`light` returns
    ``outside + blur(light − outside)`` at the fitted pixels (I0 = 1) and, if
    asked, its Jacobian (1/N).
    """

    def __init__(self, shape, cx, cy, r_px, beta, sample, *, scene: Scene, oversample: int,
                 frictionless: bool):
        self.shape = shape
        self.oversample = oversample
        self.blur_px = scene.blur_px
        self.fringe_value = scene.fringe_value
        self.polariscope = scene.polariscope
        self.outside = 0.0 if scene.polariscope == "dark" else 1.0
        width = _blur_half_width(scene.blur_px)
        h, w = shape
        rows, cols = np.mgrid[0:h, 0:w]
        touched = np.hypot(rows - cy, cols - cx) < r_px + 0.5
        if width:
            kernel = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
            support = cv2.dilate(sample.astype(np.uint8), kernel).astype(bool) & touched
        else:
            support = sample
        self.sample_idx = np.flatnonzero(sample)
        light_idx = np.flatnonzero(support)
        off = (np.arange(oversample) + 0.5) / oversample - 0.5
        lr, lc = np.divmod(light_idx, w)
        # The blur runs on the support's bounding box plus the kernel's width of zeros.
        sr, sc = np.divmod(self.sample_idx, w)
        r0, c0 = max(lr.min() - width, 0), max(lc.min() - width, 0)
        self._crop = (min(lr.max() + width + 1, h) - r0, min(lc.max() + width + 1, w) - c0)
        self._light = (lr - r0) * self._crop[1] + (lc - c0)
        self._sample = (sr - r0) * self._crop[1] + (sc - c0)
        sx = np.broadcast_to((lc - cx)[:, None, None] + off[None, None, :],
                             (lr.size, oversample, oversample))
        sy = np.broadcast_to((lr - cy)[:, None, None] + off[None, :, None],
                             (lr.size, oversample, oversample))
        inside = sx**2 + sy**2 < r_px**2
        owner = np.repeat(np.arange(lr.size), oversample**2)[inside.ravel()]
        mpp = scene.meters_per_pixel
        a, b = pe.difference_basis(sx[inside] * mpp, sy[inside] * mpp, beta, r_px * mpp)
        if frictionless:
            a, b = a[:, 0::2], b[:, 0::2]
        self.a, self.b = np.ascontiguousarray(a), np.ascontiguousarray(b)
        n_in = owner.size
        self.average = sp.csr_matrix(
            (np.full(n_in, 1.0 / oversample**2), (owner, np.arange(n_in))), shape=(lr.size, n_in)
        )
        self.fraction = np.asarray(self.average.sum(axis=1)).ravel()
        # Jacobian at the pixels = [avg·diag(w_a) | avg·diag(w_b)] @ [A; B]: one sparse
        # product whose values are refilled at each evaluation; in CSC each column (a
        # sub-pixel sample) holds one entry, so its data are w_a then w_b in order.
        self._ab = np.ascontiguousarray(np.vstack((self.a, self.b)))
        self._avg_ab = sp.hstack((self.average, self.average), format="csc")
        self._avg_ab.sort_indices()

    def _blur(self, values: np.ndarray) -> np.ndarray:
        """Blur light-pixel values (n_light, C) on the patch, return them at the samples."""
        if not self.blur_px:
            return values
        h, w = self._crop
        patch = np.zeros((h * w, values.shape[1]))
        patch[self._light] = values
        out = gaussian_blur(patch.reshape(h, w, -1), self.blur_px).reshape(h * w, -1)
        return out[self._sample]

    def order(self, theta: np.ndarray) -> np.ndarray:
        """Fringe order at the model's sub-pixel samples."""
        return np.hypot(self.a @ theta, 2.0 * (self.b @ theta)) / self.fringe_value

    def light(self, theta: np.ndarray, jac: bool = True):
        """(light (n,), J (n, m) or None) at the fitted pixels for forces θ (N)."""
        if jac:
            # pe.intensity_jacobian: ∂I/∂θ = w (a A + 4 b B), w = ±π sin(2πN) / (Δ f_σ).
            a, b = self.a @ theta, self.b @ theta
            delta = np.hypot(a, 2.0 * b)
            phase = np.pi * delta / self.fringe_value
            light = np.sin(phase) ** 2
            value = light if self.polariscope == "dark" else 1.0 - light
            sign = np.pi if self.polariscope == "dark" else -np.pi
            # sin 2πN vanishes with Δ: the guard only avoids 0/0
            w = (sign / (self.fringe_value * self.oversample**2)) * np.sin(2.0 * phase) / (
                np.maximum(delta, 1e-300))
            np.multiply(w, a, out=self._avg_ab.data[: w.size])
            np.multiply(w, 4.0 * b, out=self._avg_ab.data[w.size:])
            pixels = np.column_stack((self.average @ value, self._avg_ab @ self._ab))
        else:
            stacked = pe.intensity_from_order(self.order(theta), self.polariscope)[:, None]
            pixels = self.average @ stacked
        pixels[:, 0] -= self.outside * self.fraction
        out = self._blur(pixels)
        return self.outside + out[:, 0], (out[:, 1:] if jac else None)

    def light_many(self, thetas: np.ndarray) -> np.ndarray:
        """Light at the fitted pixels (n, L) for L parameter vectors, columns of (m, L)."""
        order = np.hypot(self.a @ thetas, 2.0 * (self.b @ thetas)) / self.fringe_value
        pixels = self.average @ pe.intensity_from_order(order, self.polariscope)
        pixels -= self.outside * self.fraction[:, None]
        out = np.concatenate([self._blur(pixels[:, i:i + 128])
                              for i in range(0, pixels.shape[1], 128)], axis=1)
        return self.outside + out


@dataclass
class GrainFit:
    """One grain's fit. Forces in N (NaN when not solved, with ``flag`` saying why).

    theta, information, gradient, balance_rows: the quadratic model of the pixel
    misfit at θ (Gauss–Newton information and gradient over σ², nuisance gain and
    background profiled out) and the weighted balance rows over σ, which
    :func:`reconcile` combines across the network.
    """

    f_n: np.ndarray
    f_t: np.ndarray
    f_n_err: np.ndarray
    f_t_err: np.ndarray
    residual: float = np.nan
    converged: bool = False
    cond: float = np.nan
    flag: str = ""
    gain: float = np.nan
    background: float = np.nan
    n_pixels: int = 0
    cost: float = np.nan
    theta: np.ndarray | None = None
    information: np.ndarray | None = None
    gradient: np.ndarray | None = None
    balance_rows: np.ndarray | None = None
    model: np.ndarray | None = field(default=None, repr=False)
    window: tuple[int, int, int, int] | None = None

    @property
    def solved(self) -> bool:
        """Forces fitted and trusted: not unsolvable, and the model reproduces the image."""
        return self.theta is not None and "poor_fit" not in self.flag


def _unsolved(k: int, flag: str, n_pixels: int = 0, window=None) -> GrainFit:
    nan = np.full(k, np.nan)
    return GrainFit(nan, nan.copy(), nan.copy(), nan.copy(), flag=flag, n_pixels=n_pixels,
                    window=window)


def _window(cx, cy, r, margin, shape):
    """Patch (r0, r1, c0, c1) covering the disk plus ``margin`` px, and whether it is clipped."""
    h, w = shape
    r0, r1 = int(np.floor(cy - r - margin)), int(np.ceil(cy + r + margin)) + 1
    c0, c1 = int(np.floor(cx - r - margin)), int(np.ceil(cx + r + margin)) + 1
    clipped = r0 < 0 or c0 < 0 or r1 > h or c1 > w
    return (max(r0, 0), min(r1, h), max(c0, 0), min(c1, w)), clipped


def _sample_mask(shape, cx, cy, r, beta, opts: SolveOptions, excluded=None):
    """Fitted pixels: inside r − rim, outside the contact discs, on the stride grid."""
    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w]
    mask = np.hypot(rows - cy, cols - cx) < r - opts.rim_px
    radius = max(opts.contact_px, opts.contact_frac * r)
    for bk in np.atleast_1d(beta):
        px, py = cx + r * np.cos(bk), cy + r * np.sin(bk)
        mask &= np.hypot(rows - py, cols - px) > radius
    if excluded is not None:
        mask &= ~excluded
    stride = max(opts.stride, 1)
    while True:
        grid = mask & (rows % stride == 0) & (cols % stride == 0)
        if grid.sum() <= opts.max_pixels:
            return grid
        stride += 1


def _project(theta: np.ndarray, mu: float, frictionless: bool) -> np.ndarray:
    """Onto f_n ≥ 0, |f_t| ≤ μ f_n (Euclidean projection onto each contact's cone)."""
    if frictionless:
        return np.maximum(theta, 0.0)
    n, t = theta[0::2].copy(), theta[1::2].copy()
    if (np.abs(t) <= mu * n).all():  # inside every cone already (the usual case)
        return theta.copy()
    out = (np.abs(t) > mu * n) & (mu * np.abs(t) > -n)
    s = (n[out] + mu * np.abs(t[out])) / (1.0 + mu * mu)
    n[out], t[out] = s, mu * s * np.sign(t[out])
    dead = mu * np.abs(t) <= -n
    n[dead], t[dead] = 0.0, 0.0
    theta = np.empty_like(theta)
    theta[0::2], theta[1::2] = n, t
    return theta


def _linear_scale(light, data):
    """Least-squares (gain, background) of data ≈ background + gain·light."""
    design = np.column_stack((light, np.ones_like(light)))
    (gain, background), *_ = np.linalg.lstsq(design, data, rcond=None)
    return max(gain, 1e-6), background


class _Problem:
    """Residual vector and Jacobian of one grain: pixel rows, then balance rows."""

    def __init__(self, model, data, balance, fixed_scale):
        self.model, self.data, self.balance = model, data, balance
        self.fixed = fixed_scale  # (gain, background) or None (fitted)
        self.m = balance.shape[1]

    def scale(self, p):
        return self.fixed if self.fixed is not None else (p[self.m], p[self.m + 1])

    def __call__(self, p, jac=True):
        theta = p[: self.m]
        gain, background = self.scale(p)
        light, j_light = self.model.light(theta, jac)
        r = np.concatenate((background + gain * light - self.data, self.balance @ theta))
        if not jac:
            return r, None
        n = self.data.size
        cols = self.m + (0 if self.fixed is not None else 2)
        j = np.zeros((r.size, cols))
        j[:n, : self.m] = gain * j_light
        j[n:, : self.m] = self.balance
        if self.fixed is None:
            j[:n, self.m] = light
            j[:n, self.m + 1] = 1.0
        return r, j


def _levenberg_marquardt(problem, p, mu, frictionless, max_iter, ftol):
    """Bounded LM (steps projected onto the friction cone); returns (p, cost, r, J, converged)."""
    m = problem.m

    def project(q):
        q = q.copy()
        q[:m] = _project(q[:m], mu, frictionless)
        return q

    p = project(p)
    r, j = problem(p)
    cost = r @ r
    lam = 1e-3
    for _ in range(max_iter):
        grad = j.T @ r
        hess = j.T @ j
        h_diag = hess.diagonal().copy()
        diag = np.maximum(h_diag, 1e-12 * max(h_diag.max(), 1e-300))
        while True:
            damped = hess.copy()
            damped.flat[:: hess.shape[0] + 1] = h_diag + lam * diag
            try:
                step = np.linalg.solve(damped, -grad)
            except np.linalg.LinAlgError:
                step = np.zeros_like(p)
            trial = project(p + step)
            step = trial - p
            # the linear model's decrease: below the tolerance, no trial can do better
            if -(2.0 * step @ grad + step @ hess @ step) <= ftol * cost:
                return p, cost, r, j, True
            r_new = problem(trial, jac=False)[0]  # the Jacobian only for a step taken
            cost_new = r_new @ r_new
            if cost_new < cost:
                lam = max(lam / 3.0, 1e-10)
                break
            lam *= 4.0
            if lam > 1e10:
                return p, cost, r, j, True
        decrease = cost - cost_new
        p, cost = trial, cost_new
        r, j = problem(p)
        if decrease <= ftol * cost:
            return p, cost, r, j, True
    return p, cost, r, j, False


class _GradientMap:
    """The squared image gradient near a grain as a smooth function of θ (the start's model).

    Locally the fringe pattern is a plane wave I = ½ − ½A cos 2πN of f = ∇N
    fringes/px and contrast A (sampled at 2×2 points per pixel, blurred: A < 1 at
    high f, aliased above 0.5/px); its squared central-difference gradient is
    ¼ q(f) A² sin² 2πN, q = sin² 2πf_x + sin² 2πf_y (:meth:`_power`). The pixel's
    own phase is read off the image, A² sin² 2πN = A² − 1 + 4I(1 − I), so the
    model is a smooth function of |∇N| that does not oscillate with each fringe:
    fitting it gives each contact's load to a few tenths of a fringe without a
    search over fringe orders. ``data``: the image's squared central-difference
    gradient (levels removed), ``phase``: 4I(1 − I), at every ``stride``-th pixel
    inside the grain, away from the rim and the contacts.
    """

    def __init__(self, patch, cx, cy, r_px, beta, scene, opts, levels, frictionless, stride=2):
        gain, background = levels
        h, w = patch.shape
        rows, cols = np.mgrid[0:h, 0:w]
        gy, gx = np.gradient((patch - background) / gain)
        mask = _sample_mask(patch.shape, cx, cy, r_px, beta,
                            dataclasses.replace(opts, stride=1, max_pixels=10**9,
                                                rim_px=opts.rim_px + 1.0,
                                                contact_px=opts.contact_px + 1.0))
        light = np.clip((patch - background) / gain, 0.0, 1.0)
        sel = mask & (rows % stride == 0) & (cols % stride == 0)
        self.data = (gx * gx + gy * gy)[sel]
        self.phase = 4.0 * light[sel] * (1.0 - light[sel])  # A² sin²(2πN) at full contrast
        mpp, radius, step = scene.meters_per_pixel, r_px * scene.meters_per_pixel, 0.25
        x, y = (cols[sel] - cx) * mpp, (rows[sel] - cy) * mpp

        def basis(dx, dy):
            a, b = pe.difference_basis(x + dx * mpp, y + dy * mpp, beta, radius)
            return (a[:, 0::2], b[:, 0::2]) if frictionless else (a, b)

        a, b = basis(0.0, 0.0)
        (a1, b1), (a0, b0) = basis(step, 0.0), basis(-step, 0.0)
        ax, bx = (a1 - a0) / (2 * step), (b1 - b0) / (2 * step)
        (a1, b1), (a0, b0) = basis(0.0, step), basis(0.0, -step)
        ay, by = (a1 - a0) / (2 * step), (b1 - b0) / (2 * step)
        self.fringe_value, self.blur_px = scene.fringe_value, scene.blur_px
        # All six bases in one (6, n, m) stack: one product per evaluation.
        self._set_stack(np.stack((a, b, ax, ay, bx, by)))

    def _set_stack(self, stack):
        self._stack = np.ascontiguousarray(stack)
        self.m = self._stack.shape[2]
        self._flat = self._stack.reshape(-1, self.m)

    def normal(self) -> _GradientMap:
        """The same map in f_n alone (the even columns of a frictional map's bases)."""
        view = copy.copy(self)
        view._set_stack(self._stack[:, :, 0::2])
        return view

    def _power(self, fx, fy):
        """Squared central-difference gradient of a plane fringe wave at each pixel's phase.

        (fx, fy): fringes/px. The wave is sampled at 2×2 points per pixel (amplitude
        cos(πf/2) per axis; above 0.5/px it aliases to f − round(f)), blurred (at the
        aliased frequency) and central-differenced ((f sinc 2f)² = sin²(2πf)/(4π²));
        ``phase`` (4I(1 − I) of the data) sets sin² 2πN. Returns (G, ∂G/∂fx, ∂G/∂fy).
        """
        sx, cx1 = np.sin(np.pi * fx), np.cos(np.pi * fx)
        sy, cy1 = np.sin(np.pi * fy), np.cos(np.pi * fy)
        cx, cy = 0.5 * (1.0 + cx1), 0.5 * (1.0 + cy1)  # cos²(πf/2)
        s2x, s2y = 2.0 * sx * cx1, 2.0 * sy * cy1  # sin 2πf
        qx, qy = s2x * s2x, s2y * s2y
        ax, ay = fx - np.round(fx), fy - np.round(fy)
        k = 4.0 * np.pi**2 * self.blur_px**2
        e0 = 0.125 * np.exp(-k * (ax * ax + ay * ay))  # 0.5π²/(4π²) = 1/8
        q = qx + qy
        e = e0 * cx * cy
        g = e * q
        # d cos²(πf/2)/df = −(π/2) sin πf; sin 4πf = 2 sin 2πf cos 2πf
        gx = e0 * cy * (-0.5 * np.pi * sx * q) + e * (4 * np.pi * s2x * (cx1 * cx1 - sx * sx)
                                                     - 2 * k * ax * q)
        gy = e0 * cx * (-0.5 * np.pi * sy * q) + e * (4 * np.pi * s2y * (cy1 * cy1 - sy * sy)
                                                     - 2 * k * ay * q)
        # At the pixel's phase: G = ¼ q (A² − 1 + 4I(1 − I)) = 2g + ¼ q (4I(1 − I) − 1).
        u = 0.25 * (self.phase - 1.0)
        return (2 * g + u * q, 2 * gx + u * 4 * np.pi * s2x * (cx1 * cx1 - sx * sx),
                2 * gy + u * 4 * np.pi * s2y * (cy1 * cy1 - sy * sy))

    def line_cost(self, theta, direction, steps):
        """Misfit Σr² at θ + t·direction for each t of ``steps`` (two basis products)."""
        base = (self._flat @ theta).reshape(6, 1, -1)
        slope = (self._flat @ direction).reshape(6, 1, -1)
        a, b, ax, ay, bx, by = base + np.asarray(steps, float)[None, :, None] * slope
        n = np.maximum(np.hypot(a, 2.0 * b), 1e-300)
        fx = (a * ax + 4.0 * b * bx) / (n * self.fringe_value)
        fy = (a * ay + 4.0 * b * by) / (n * self.fringe_value)
        phase, self.phase = self.phase, self.phase[None, :]
        try:
            power = self._power(fx, fy)[0]
        finally:
            self.phase = phase
        return ((power - self.data[None, :]) ** 2).sum(axis=1)

    def __call__(self, theta, jac=True):
        """(residual, Jacobian) of the modelled minus the measured squared gradient."""
        a, b, ax, ay, bx, by = (self._flat @ theta).reshape(6, -1)
        n = np.maximum(np.hypot(a, 2.0 * b), 1e-300)
        gx, gy = (a * ax + 4.0 * b * bx) / n, (a * ay + 4.0 * b * by) / n
        fx, fy = gx / self.fringe_value, gy / self.fringe_value
        power, px, py = self._power(fx, fy)
        r = power - self.data
        if not jac:
            return r, None
        # ∂G/∂θ = (px ∂gx + py ∂gy)/f_σ with ∂g = (∂(a a' + 4 b b') − g ∂n)/n, ∂n = (a A + 4 b B)/n,
        # collected as one weighted sum of the six bases.
        s = (px * gx + py * gy) / n
        scale = 1.0 / (n * self.fringe_value)
        coef = np.stack((px * ax + py * ay - s * a, 4.0 * (px * bx + py * by - s * b),
                         px * a, py * a, 4.0 * px * b, 4.0 * py * b)) * scale
        return r, np.einsum("kn,knm->nm", coef, self._stack, optimize=False)


def _balanced(theta, beta, mu, frictionless):
    """The load nearest to θ that balances force and torque, projected onto the cone."""
    bal = balance_matrix(beta, frictionless)
    theta = theta - bal.T @ np.linalg.lstsq(bal @ bal.T, bal @ theta, rcond=None)[0]
    return _project(theta, mu, frictionless)


def _descend(problem, starts, levels, fixed, scene, frictionless, opts, ftol=None):
    """Short LM runs from every start, then the best one continued to convergence.

    ``ftol``: the continuation's tolerance (default ``opts.ftol``; looser when a polish
    on the full model follows).
    """
    tol = opts.ftol if ftol is None else ftol
    single = len(starts) == 1
    runs = [_levenberg_marquardt(problem, s if fixed else np.concatenate((s, levels)),
                                 scene.friction, frictionless,
                                 opts.max_iter if single else opts.screen_iter,
                                 tol if single else opts.ftol) for s in starts]
    best = min(runs, key=lambda run: run[1])
    if not best[4]:
        best = _levenberg_marquardt(problem, best[0], scene.friction, frictionless,
                                    opts.max_iter, tol)
    return best


def _uniform_scan(gmap, beta, f_1, opts, d=1):
    """Uniform normal loads s·f_1 at the local minima of the map's misfit, best first.

    s spans ``opts.start_fringes`` (fringes at the grain's diameter) in
    ``opts.start_levels`` geometric steps; the scan costs one basis product (the
    map's frequencies scale with s); ``d``: unknowns per contact of the map (2: f_t =
    0 in the scan). Returns [(interior, f_n)]: interior is False for the lowest s.
    """
    unit = np.zeros(beta.size * d)
    unit[0::d] = f_1
    scales = np.geomspace(opts.start_fringes[0], opts.start_fringes[1], opts.start_levels)
    cost = gmap.line_cost(np.zeros_like(unit), unit, scales)
    minima = np.r_[True, cost[1:] <= cost[:-1]] & np.r_[cost[:-1] <= cost[1:], True]
    return [(i > 0, unit[0::d] * scales[i])
            for i in sorted(np.flatnonzero(minima), key=lambda i: cost[i])]


def _gradient_start(patch, cx, cy, r_px, beta, scene, opts, levels, frictionless):
    """The gradient map of a grain and the start it gives, θ (N, unbalanced).

    :class:`_GradientMap` is first fitted in f_n alone (f_t = 0: the map is weak in
    the tangential loads, and a poor f_t, once balanced, drags f_n away) by LM
    (``opts.start_iter`` iterations, tolerance ``opts.start_ftol``) from the
    ``opts.start_keep`` best uniform loads of :func:`_uniform_scan` (and its best
    interior one, if none of those is), the lowest misfit kept; then, for a frictional
    scene, the map in (f_n, f_t) from there. A map with
    too few pixels gives a uniform 1-fringe load. Returns (map of θ, θ).
    """
    f_1 = pe.force_from_fringes(1.0, 2 * r_px * scene.meters_per_pixel, scene.fringe_value)
    gmap = _GradientMap(patch, cx, cy, r_px, beta, scene, opts, levels, frictionless)
    if gmap.data.size <= gmap.m:
        f_n = np.full(beta.size, f_1)
        return gmap, f_n if frictionless else pe.pack_forces(f_n, 0.0)
    normal = gmap if frictionless else gmap.normal()
    scan = _uniform_scan(normal, beta, f_1, opts)
    keep = scan[: max(opts.start_keep, 1)]
    if not any(inner for inner, _ in keep):  # the lowest load alone: blur also
        keep += [m for m in scan if m[0]][:1]  # flattens a stiff grain's map
    f_n = min((_fit_map(normal, s, scene, opts, True) for _, s in keep), key=lambda t: t[0])[1]
    if frictionless:
        return gmap, f_n
    return gmap, _fit_map(gmap, pe.pack_forces(f_n, 0.0), scene, opts, False)[1]


def _fit_map(gmap, theta, scene, opts, frictionless):
    """(misfit, θ) of the gradient map's LM fit from θ (``opts.start_iter``, ``start_ftol``)."""
    p, cost, *_ = _levenberg_marquardt(gmap, theta, scene.friction, frictionless,
                                       min(opts.max_iter, opts.start_iter), opts.start_ftol)
    return cost, p


def _rescue_starts(gmap, first, beta, r_px, scene, opts, frictionless):
    """Starts θ (N) for a grain whose first fit failed: other minima of the gradient map.

    From the map's first fit ``first`` and from the best interior minima of
    :func:`_uniform_scan`, ``opts.rescue_rounds`` Gauss–Seidel sweeps of global
    one-contact scans (each contact's f_n over ``opts.start_fringes`` in
    ``opts.start_levels`` steps, its f_t/f_n kept, the others held; the map's misfit
    along such a line costs two basis products), then the map refitted by LM as in
    :func:`_gradient_start`; then ``opts.rescue_rounds`` rounds in which each contact's
    load of the best minimum so far is scaled by 0.3, 0.6 and 1.5 in turn and the map
    refitted. A weak contact beside a strong one, or a grain past ~6 fringes where the
    map aliases and blur erases the gradient, sits in such a second minimum. Yields,
    after the sweeps and again after the rescalings, the ``opts.rescue_keep`` lowest
    distinct minima not yet handed out (a quarter fringe apart, and from ``first``),
    balanced: the caller stops once one fits.
    """
    d = 1 if frictionless else 2
    f_1 = pe.force_from_fringes(1.0, 2 * r_px * scene.meters_per_pixel, scene.fringe_value)
    levels = np.geomspace(opts.start_fringes[0], opts.start_fringes[1], opts.start_levels)

    def refit(theta):
        return _fit_map(gmap, theta, scene, opts, frictionless)

    uniform = [f_n if frictionless else pe.pack_forces(f_n, 0.0)
               for inner, f_n in _uniform_scan(gmap, beta, f_1, opts, d) if inner]
    found = []
    for theta in (first, *uniform[: opts.rescue_keep - 1]):
        theta = theta.copy()
        for _ in range(opts.rescue_rounds):
            for c in range(beta.size):
                unit = np.zeros_like(theta)
                unit[c * d] = f_1
                if d == 2 and theta[c * d] > 0:
                    unit[c * d + 1] = f_1 * theta[c * d + 1] / theta[c * d]
                rest = theta.copy()
                rest[c * d:(c + 1) * d] = 0.0
                theta = rest + unit * levels[np.argmin(gmap.line_cost(rest, unit, levels))]
        found.append(refit(theta))
    tried = [first]

    def best_new():
        keep = []
        for _, p in sorted(found, key=lambda t: t[0]):
            if all(np.abs(p - q).max() > 0.25 * f_1 for q in tried + keep):
                keep.append(p)
            if len(keep) == opts.rescue_keep:
                break
        tried.extend(keep)
        return [_balanced(p, beta, scene.friction, frictionless) for p in keep]

    yield best_new()
    for _ in range(opts.rescue_rounds):
        base = min(found, key=lambda t: t[0])[1]
        for c in range(beta.size):
            for factor in (0.3, 0.6, 1.5):
                trial = base.copy()
                trial[c * d:(c + 1) * d] *= factor
                found.append(refit(trial))
    yield best_new()


def _scale_scan(model, data, theta, levels, opts):
    """Starts along the ray s·θ, s within ±25 %: local minima of the misfit away from s = 1."""
    gain, background = levels
    scales = np.geomspace(0.8, 1.25, 4 * opts.scan // 3 + 1)
    light = model.light_many(theta[:, None] * scales[None, :])
    cost = ((background + gain * light - data[:, None]) ** 2).sum(axis=0)
    inner = np.r_[True, cost[1:] <= cost[:-1]] & np.r_[cost[:-1] <= cost[1:], True]
    inner &= np.abs(np.log(scales)) > 0.03
    return [theta * scales[i] for i in sorted(np.flatnonzero(inner), key=lambda i: cost[i])]


def solve_grain(
    image: np.ndarray,
    x_px: float,
    y_px: float,
    r_px: float,
    beta,
    scene: Scene,
    *,
    options: SolveOptions | str | None = None,
    gain: float | None = None,
    background: float | None = None,
    saturated: np.ndarray | None = None,
    edge: bool = False,
    keep_model: bool = False,
    start: tuple[np.ndarray, np.ndarray] | None = None,
) -> GrainFit:
    """Fit the contact forces (N) of one grain at (x_px, y_px), radius r_px, in ``image``.

    ``image``: fringe image as fractions of full scale (float), pixel (row, col)
    centred at (x, y) = (col, row); ``beta``: contact angles (rad, DESIGN.md §2);
    ``gain``/``background``: the camera's calibrated levels (fitted when None);
    ``saturated``: bool mask of clipped pixels (default: image ≥ 1 − 0.5/255);
    ``edge``: the grain is known to be cut by a wall or border (flagged, unsolved);
    ``keep_model``: store the fitted model patch (NaN off the fitted pixels);
    ``start``: (f_n, f_t) per contact (N) to start from instead of the gradient-map
    start (NaN entries: 0, then the load balanced; no rescue).
    Options default to the scene's preset.
    """
    opts = solve_options(scene if options is None else options)
    beta = np.atleast_1d(np.asarray(beta, dtype=float))
    k = beta.size
    frictionless = scene.frictionless
    margin = _blur_half_width(scene.blur_px) + 2
    window, clipped = _window(x_px, y_px, r_px, margin, image.shape)
    if k == 0:
        return _unsolved(0, "no_contacts", window=window)
    if edge or clipped:
        return _unsolved(k, "edge", window=window)
    if k == 1:
        return _unsolved(k, "one_contact", window=window)
    r0, r1, c0, c1 = window
    patch = np.asarray(image[r0:r1, c0:c1], dtype=float)
    cx, cy = x_px - c0, y_px - r0
    sat = (patch >= 1.0 - 0.5 / 255) if saturated is None else np.asarray(saturated)[r0:r1, c0:c1]
    full = _sample_mask(patch.shape, cx, cy, r_px, beta,
                        dataclasses.replace(opts, stride=1, max_pixels=10**9))
    n_full = int(full.sum())
    if n_full and sat[full].mean() > opts.max_saturated:
        return _unsolved(k, "saturated", n_full, window)
    sample = _sample_mask(patch.shape, cx, cy, r_px, beta, opts, excluded=sat)
    n_pix = int(sample.sum())
    m = k if frictionless else 2 * k
    if n_pix < max(opts.min_pixels, 2 * m + 2):
        return _unsolved(k, "too_few_pixels", n_pix, window)

    model = GrainModel(patch.shape, cx, cy, r_px, beta, sample, scene=scene,
                       oversample=opts.oversample, frictionless=frictionless)
    # Search and screening on the pixel-centre model (4× cheaper), polish on the full one.
    data = patch.ravel()[model.sample_idx]
    rows, cols = np.divmod(model.sample_idx, patch.shape[1])
    step = max(opts.coarse_stride, 1)
    thin = (rows % step == 0) & (cols % step == 0)
    if thin.sum() < max(opts.min_pixels, 2 * m + 2):
        thin[:] = True
    if opts.oversample == 1 and thin.all():
        coarse = model
    else:
        sub = np.zeros(patch.size, bool)
        sub[model.sample_idx[thin]] = True
        coarse = GrainModel(patch.shape, cx, cy, r_px, beta, sub.reshape(patch.shape),
                            scene=scene, oversample=1, frictionless=frictionless)
    coarse_data = data[thin]
    f_1 = pe.force_from_fringes(1.0, 2 * r_px * scene.meters_per_pixel, scene.fringe_value)
    balance = balance_matrix(beta, frictionless) * (opts.balance_weight * np.sqrt(n_pix) / f_1)
    fixed = None if gain is None or background is None else (float(gain), float(background))
    lo_hi = np.percentile(data, [1, 99])
    gain0 = fixed[0] if fixed else max(lo_hi[1] - lo_hi[0], 1e-3)
    problem = _Problem(model, data, balance, fixed)
    rough = _Problem(coarse, coarse_data, balance * np.sqrt(thin.mean()), fixed)
    levels = fixed or (gain0, lo_hi[0])
    gmap = None
    if start is None:
        gmap, gmap_fit = _gradient_start(patch, cx, cy, r_px, beta, scene, opts, levels,
                                         frictionless)
        starts = [_balanced(gmap_fit, beta, scene.friction, frictionless)]
        if opts.restarts > 1:  # minima of a scale scan along the start
            starts += _scale_scan(coarse, coarse_data, starts[0], levels,
                                  opts)[: opts.restarts - 1]
    else:
        theta = pe.pack_forces(*start) if not frictionless else np.asarray(start[0], float)
        starts = [_balanced(np.nan_to_num(theta), beta, scene.friction, frictionless)]

    def fit_from(starts):
        # The pixel-centre fit only has to land in the full model's basin: looser tolerance.
        best = _descend(rough, starts, levels, fixed, scene, frictionless, opts,
                        ftol=None if coarse is model else max(opts.ftol, opts.coarse_ftol))
        if coarse is not model:
            best = _levenberg_marquardt(problem, best[0], scene.friction, frictionless,
                                        opts.max_iter, opts.ftol)
        return best

    best = fit_from(starts)
    if gmap is not None and opts.rescue_rounds and _misfit(best, problem) > opts.misfit:
        for rescue in _rescue_starts(gmap, gmap_fit, beta, r_px, scene, opts, frictionless):
            if rescue:
                best = min(best, fit_from(rescue), key=lambda run: run[1])
            if _misfit(best, problem) <= opts.misfit:
                break
    p, cost, r, j, converged = best
    return _finish(p, cost, r, j, converged, problem, model, beta, k, frictionless, opts,
                   window, keep_model, patch.shape)


def _misfit(run, problem) -> float:
    """RMS pixel residual of an LM run's result, in units of the gain."""
    p, r = run[0], run[2]
    n = problem.data.size
    return float(np.sqrt(r[:n] @ r[:n] / n) / problem.scale(p)[0])


def _finish(p, cost, r, j, converged, problem, model, beta, k, frictionless, opts, window,
            keep_model, shape) -> GrainFit:
    """Errors, condition number and the quadratic model of the pixel misfit at the fit."""
    n = problem.data.size
    m = problem.m
    r_pix, j_pix = r[:n], j[:n]
    dof = max(n - j.shape[1], 1)
    var = max(r_pix @ r_pix / dof, 1e-300)
    h_pix = j_pix.T @ j_pix / var
    g_pix = j_pix.T @ r_pix / var
    if j.shape[1] > m:  # profile out gain and background
        h_tn = h_pix[:m, m:]
        h_nn_inv = np.linalg.pinv(h_pix[m:, m:])
        info = h_pix[:m, :m] - h_tn @ h_nn_inv @ h_tn.T
        grad = g_pix[:m] - h_tn @ h_nn_inv @ g_pix[m:]
    else:
        info, grad = h_pix, g_pix
    bal = problem.balance / np.sqrt(var)
    total = info + bal.T @ bal
    eig = np.linalg.eigvalsh(total)
    cond = float(np.sqrt(eig[-1] / eig[0])) if eig[0] > 0 else np.inf
    err = np.sqrt(np.clip(np.diag(np.linalg.pinv(total)), 0, None))
    theta = p[:m]
    gain, background = problem.scale(p)
    if frictionless:
        f_n, f_t, f_n_err, f_t_err = theta, np.zeros(k), err, np.zeros(k)
    else:
        f_n, f_t, f_n_err, f_t_err = theta[0::2], theta[1::2], err[0::2], err[1::2]
    flags = []
    if np.sqrt(r_pix @ r_pix / n) > opts.misfit * gain:
        flags.append("poor_fit")
    if not converged:
        flags.append("not_converged")
    if cond > opts.max_cond:
        flags.append("ill_conditioned")
    model_patch = None
    if keep_model:
        model_patch = np.full(shape[0] * shape[1], np.nan)
        model_patch[model.sample_idx] = background + gain * model.light(theta, jac=False)[0]
        model_patch = model_patch.reshape(shape)
    return GrainFit(
        f_n=np.array(f_n, dtype=float), f_t=np.array(f_t, dtype=float),
        f_n_err=np.array(f_n_err), f_t_err=np.array(f_t_err),
        residual=float(np.sqrt(r_pix @ r_pix / n)), converged=bool(converged), cond=cond,
        flag=",".join(flags), gain=float(gain), background=float(background), n_pixels=n,
        cost=float(cost), theta=theta.copy(), information=info, gradient=grad,
        balance_rows=bal, model=model_patch, window=window,
    )


# ---------------------------------------------------------------- frame level


@dataclass
class _Task:
    """One grain's work item, small enough to ship to a worker."""

    patch: np.ndarray
    saturated: np.ndarray
    x_px: float
    y_px: float
    r_px: float
    beta: np.ndarray
    edge: bool
    offset: tuple[int, int]
    scene: Scene
    options: SolveOptions
    gain: float | None
    background: float | None
    keep_model: bool
    start: tuple[np.ndarray, np.ndarray] | None = None


def _run_task(task: _Task) -> GrainFit:
    fit = solve_grain(task.patch, task.x_px, task.y_px, task.r_px, task.beta, task.scene,
                      options=task.options, gain=task.gain, background=task.background,
                      saturated=task.saturated, edge=task.edge, keep_model=task.keep_model,
                      start=task.start)
    if fit.window is not None:
        r0, r1, c0, c1 = fit.window
        dr, dc = task.offset
        fit.window = (r0 + dr, r1 + dr, c0 + dc, c1 + dc)
    return fit


def reconcile(fits: list[GrainFit], rows: list[np.ndarray], contacts: pd.DataFrame,
              frictionless: bool, mu: float, errors: bool = True):
    """Reciprocity over the network: one (f_n, f_t) per contact_id from all solved sides.

    Minimises Σ_grains [½ δᵀ H δ + gᵀ δ + ½ |W x_i|²] (δ = x_i − θ_i; H, g, W the
    grain's pixel information, gradient and balance rows) over the per-contact
    unknowns x, a sparse normal system; returns per directed row (f_n, f_t,
    f_n_err, f_t_err, sides) with NaN where no side was solved (and for the errors
    unless ``errors``: their diagonal of the inverse is most of the cost).
    """
    ids = contacts["contact_id"].to_numpy()
    units, unit_of_row = np.unique(ids, return_inverse=True)
    d = 1 if frictionless else 2
    n_unk = units.size * d
    sides = np.zeros(units.size, int)
    blocks_i, blocks_j, blocks_v = [], [], []
    rhs = np.zeros(n_unk)
    for fit, rr in zip(fits, rows, strict=True):
        if not fit.solved:
            continue
        u = unit_of_row[rr]
        sides[u] += 1
        index = (u[:, None] * d + np.arange(d)[None, :]).ravel()
        mat = fit.information + fit.balance_rows.T @ fit.balance_rows
        rhs[index] += fit.information @ fit.theta - fit.gradient
        ii, jj = np.meshgrid(index, index, indexing="ij")
        blocks_i.append(ii.ravel())
        blocks_j.append(jj.ravel())
        blocks_v.append(mat.ravel())
    nan = np.full(len(contacts), np.nan)
    if not blocks_v:
        return nan, nan.copy(), nan.copy(), nan.copy(), sides[unit_of_row]
    seen = np.repeat(sides > 0, d)
    mat = sp.coo_matrix((np.concatenate(blocks_v), (np.concatenate(blocks_i),
                         np.concatenate(blocks_j))), shape=(n_unk, n_unk)).tocsc()
    keep = np.flatnonzero(seen)
    mat = mat[keep][:, keep]
    mat = mat + sp.identity(keep.size, format="csc") * 1e-12 * abs(mat.diagonal()).max()
    lu = spla.splu(mat.tocsc(), permc_spec="MMD_AT_PLUS_A")
    x = np.full(n_unk, np.nan)
    x[keep] = lu.solve(rhs[keep])
    var = np.full(n_unk, np.nan)
    chunk = 512
    for start in range(0, keep.size if errors else 0, chunk):
        cols = np.arange(start, min(start + chunk, keep.size))
        e = np.zeros((keep.size, cols.size))
        e[cols, np.arange(cols.size)] = 1.0
        var[keep[cols]] = lu.solve(e)[cols, np.arange(cols.size)]
    err = np.sqrt(np.clip(var, 0, None))
    x = x.reshape(-1, d)
    err = err.reshape(-1, d)
    if frictionless:
        f_n, f_t = np.maximum(x[:, 0], 0.0), np.where(sides > 0, 0.0, np.nan)
        e_n, e_t = err[:, 0], np.where(sides > 0, 0.0, np.nan)
    else:
        proj = _project(x.ravel(), mu, False).reshape(-1, 2)
        proj[sides == 0] = np.nan
        f_n, f_t, e_n, e_t = proj[:, 0], proj[:, 1], err[:, 0], err[:, 1]
    return (f_n[unit_of_row], f_t[unit_of_row], e_n[unit_of_row], e_t[unit_of_row],
            sides[unit_of_row])


def calibrate_levels(fits: list[GrainFit]) -> tuple[float, float] | None:
    """Frame (gain, background): medians over converged fits with fitted levels, or None."""
    good = [f for f in fits if f.solved and f.converged and np.isfinite(f.gain)]
    if not good:
        return None
    return float(np.median([f.gain for f in good])), float(np.median([f.background for f in good]))


def solve_frame(
    fringe_image: np.ndarray,
    grains: pd.DataFrame,
    contacts: pd.DataFrame,
    scene: Scene,
    *,
    executor: Executor | str | None = None,
    saturated: np.ndarray | None = None,
    options: SolveOptions | str | None = None,
    gain: float | None = None,
    background: float | None = None,
    calibration_grains: int = 12,
    keep_model: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Contact forces of one frame: per-grain fits, then reciprocity over the network.

    ``fringe_image``: float, fractions of full scale; ``grains``: id, x_px, y_px,
    r_px (+ x, y, r; optional ``edge``); ``contacts``: directed rows (contact_id,
    i, j / WALL, wall, beta; rows with ``valid`` False are returned unfitted, NaN,
    with a flag). ``gain``/``background``: calibrated camera levels;
    when absent they are fitted on the ``calibration_grains`` (at most an eighth of
    the frame, at least 4) grains with the most fringes (largest G²) and their
    medians used for all grains. On the same grains, unless the options'
    ``radius_range`` is 0, one radius offset for all disks is fitted to the fringe
    image (:func:`_fit_radius_offset`: a detector's radius bias moves the contact
    points); the output's r_px (and r) include it. Then every grain is fitted; the
    poor-fit limit becomes ``misfit_noise`` × the frame's median misfit (not below
    ``misfit_floor``), grains above it are refitted with the rescue, and poor fits
    restart from their neighbours' reconciled forces (``network_rounds``).
    ``progress(done, total)`` is called as grains finish their main-pass fit (a
    progress bar's hook: ``done`` of ``total = len(grains)``).

    Returns ``(grains_out, contacts_out)``. Grain columns added: solved, flag
    ("" or comma-separated reasons: no_contacts, one_contact, edge, saturated,
    too_few_pixels — unsolvable; poor_fit — the fit does not reproduce the image
    (RMS residual above ``misfit``·gain, a wrong fringe branch): its forces are kept
    in f_n_fit but not used; not_converged, ill_conditioned — solved, use with care),
    residual (RMS, full-scale fractions), converged, cond, n_contacts, n_pixels, i0 and
    background (levels used), net_force (|ΣF| / Σ f_n after reconciliation),
    radius_offset_px (the fitted offset, px; 0 when not fitted). Contact columns:
    f_n, f_t (N; both rows of a contact equal), f_n_err, f_t_err (standard errors,
    N), f_n_fit, f_t_fit (grain i's own fit), sides (grain fits that entered: 0–2), solved, flag
    ("" or why there is no force). Frictionless scenes: f_t ≡ 0 by assumption.
    """
    check_grains(grains, "solve_frame grains")
    check_contacts(contacts, grains, "solve_frame contacts", forces=False)
    if "valid" in contacts.columns and not contacts["valid"].all():
        keep = contacts["valid"].to_numpy(dtype=bool)
        g_out, c_out = solve_frame(fringe_image, grains, contacts[keep], scene,
                                   executor=executor, saturated=saturated, options=options,
                                   gain=gain, background=background,
                                   calibration_grains=calibration_grains,
                                   keep_model=keep_model, progress=progress)
        rest = contacts[~keep].assign(f_n=np.nan, f_t=np.nan, f_n_err=np.nan, f_t_err=np.nan,
                                      sides=0, f_n_fit=np.nan, f_t_fit=np.nan, solved=False,
                                      flag="not a contact (valid=False): not fitted")
        c_out = pd.concat([c_out, rest]).sort_values(["i", "contact_id"], kind="stable")
        return g_out, c_out.reset_index(drop=True)
    opts = solve_options(scene if options is None else options)
    image = np.asarray(fringe_image, dtype=float)
    sat = (image >= 1.0 - 0.5 / 255) if saturated is None else np.asarray(saturated, dtype=bool)
    contacts = contacts.reset_index(drop=True)
    rows_of = contacts.groupby("i").indices
    beta_all = contacts["beta"].to_numpy(dtype=float)
    margin = _blur_half_width(scene.blur_px) + 3
    has_edge = "edge" in grains.columns

    radius_offset = 0.0  # px, added to every detected radius (see _fit_radius_offset)

    def tasks(level_gain, level_bg, which, options=None, offset=None):
        out = []
        for g in which:
            row = grains.iloc[g]
            rr = rows_of.get(row["id"], np.array([], int))
            r_px = float(row["r_px"]) + (radius_offset if offset is None else offset)
            (r0, r1, c0, c1), _ = _window(row["x_px"], row["y_px"], r_px, margin, image.shape)
            out.append(_Task(
                patch=image[r0:r1, c0:c1], saturated=sat[r0:r1, c0:c1],
                x_px=float(row["x_px"]) - c0, y_px=float(row["y_px"]) - r0,
                r_px=r_px, beta=beta_all[rr],
                edge=bool(row["edge"]) if has_edge else False,
                offset=(r0, c0), scene=scene, options=options or opts, gain=level_gain,
                background=level_bg, keep_model=keep_model,
            ))
        return out

    own = not isinstance(executor, Executor)
    runner = make_executor(executor)
    try:
        levels = None if gain is None or background is None else (gain, background)
        if levels is None or opts.radius_range > 0:
            g2 = np.array([_grain_g2(image, row) for row in grains.itertuples()])
            # at most calibration_grains, and no more than an eighth of the frame (≥ 4)
            count = min(calibration_grains, max(4, len(grains) // 8))
            order = np.argsort(-g2)[:count]
            # Calibration only needs the grains that fit at once: no rescue here.
            quick = dataclasses.replace(opts, rescue_rounds=0)
            known = levels or (None, None)
            calibration = runner.map(_run_task, tasks(*known, order, quick))
            if opts.radius_range > 0:
                radius_offset, calibration = _fit_radius_offset(
                    runner, lambda delta, which: tasks(*known, which, quick, delta),
                    order, calibration, opts)
            levels = levels or calibrate_levels(calibration)
            seeds = {k: (f.f_n, f.f_t) for k, f in zip(order, calibration, strict=True)
                     if f.solved}
            first = _misfit_limit(calibration, opts)  # their noise: a first poor-fit limit
        else:
            seeds, first = {}, opts.misfit
        main = tasks(*(levels or (None, None)), range(len(grains)),
                     dataclasses.replace(opts, misfit=first))
        for k, start in seeds.items():  # calibration grains start from their fits
            main[k].start = start
        done = [0]

        def advance(n):
            done[0] += n
            progress(done[0], len(main))

        fits = runner.map(_run_task, main, progress=advance if progress else None)
        # A misfit well above the frame's own noise is a wrong fringe branch: refit
        # (with the rescue) those not rescued at that limit yet, and flag against it.
        limit = _misfit_limit(fits, opts)
        if limit < opts.misfit:
            opts = dataclasses.replace(opts, misfit=limit)
            high = [k for k, f in enumerate(fits) if f.theta is not None
                    and limit * f.gain < f.residual <= first * f.gain]
            refits = runner.map(_run_task, tasks(*(levels or (None, None)), high))
            for k, new in zip(high, refits, strict=True):
                fits[k] = new if new.cost < fits[k].cost else fits[k]
            fits = [_poor(f) if f.theta is not None and f.residual > limit * f.gain else f
                    for f in fits]
        # Grains whose fit failed (poor_fit) restart from their neighbours' forces.
        rows = [rows_of.get(gid, np.array([], int)) for gid in grains["id"]]
        for _ in range(opts.network_rounds):
            poor = [k for k, f in enumerate(fits) if f.theta is not None and not f.solved]
            if not poor:
                break
            f_n, f_t, *_ = reconcile(fits, rows, contacts, scene.frictionless, scene.friction,
                                     errors=False)
            retry = tasks(*(levels or (None, None)), poor)
            for task, k in zip(retry, poor, strict=True):
                rr = rows[k]
                known = np.isfinite(f_n[rr])
                if not known.any():
                    continue  # nothing from the network: keep the grain's own start
                typical = np.median(f_n[rr][known])
                task.start = (np.where(known, f_n[rr], typical), np.where(known, f_t[rr], 0.0))
            improved = False
            for k, new in zip(poor, runner.map(_run_task, retry), strict=True):
                if new.cost < fits[k].cost:
                    fits[k], improved = new, True
            if not improved:
                break
    finally:
        if own:
            runner.close()
    if radius_offset:
        grains = grains.assign(r_px=grains["r_px"] + radius_offset)
        if "r" in grains.columns:
            grains["r"] = grains["r"] + radius_offset * scene.meters_per_pixel
    return _tables(fits, grains.assign(radius_offset_px=radius_offset), contacts, rows_of, scene)


def _fit_radius_offset(runner, make_tasks, order, fits, opts):
    """One radius offset (px) for the frame's detected disks, from the fringe image.

    A detector's radius bias (a dark rim shading moves the particle image's half level
    inward) shifts the contact points and so the Flamant field that dominates near
    them. The calibration grains whose misfit is below twice ``misfit`` are refitted
    from their forces with every radius offset by δ ∈ ``opts.radius_range`` × (−1, −½,
    0, ½, 1) (extended by up to 2·``radius_range`` when the lowest is at an end); a
    parabola through the lowest median squared misfit and its neighbours, refined once
    on a grid a quarter as wide, gives δ. Returns (δ, the calibration fits
    at δ); (0, fits) when fewer than 3 grains qualify.
    """
    # A radius bias alone can lift the misfit past ``misfit``: accept up to twice that.
    good = [k for k, f in zip(order, fits, strict=True)
            if f.theta is not None and f.residual <= 2 * opts.misfit * f.gain]
    if len(good) < 3:
        return 0.0, fits
    start = {k: (f.f_n, f.f_t) for k, f in zip(order, fits, strict=True)}

    def misfit(deltas):
        out = []
        for delta in deltas:
            batch = make_tasks(delta, good)
            for task, k in zip(batch, good, strict=True):
                # from the grain's forces; only the misfit's change with δ matters
                task.start = start[k]
                task.options = dataclasses.replace(task.options, max_iter=10, ftol=1e-5)
            refits = runner.map(_run_task, batch)
            out.append(np.median([(f.residual / f.gain) ** 2 if f.theta is not None else np.inf
                                  for f in refits]))
        return np.array(out)

    def vertex(deltas, cost):
        i = int(np.clip(np.argmin(cost), 1, len(deltas) - 2))
        a, b, _ = np.polyfit(deltas[i - 1:i + 2], cost[i - 1:i + 2], 2)
        if not np.isfinite(a) or a <= 0:
            return float(deltas[np.argmin(cost)])
        return float(np.clip(-b / (2 * a), deltas[i - 1], deltas[i + 1]))

    deltas = opts.radius_range * np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    grid = dict(zip(deltas, misfit(deltas), strict=True))
    for _ in range(2):  # a minimum at the grid's end: extend the grid that way, twice at most
        ends, best = (min(grid), max(grid)), min(grid, key=grid.get)
        if best not in ends:
            break
        more = best + np.sign(best) * opts.radius_range * np.array([0.5, 1.0])
        grid.update(zip(more, misfit(more), strict=True))
    deltas = np.array(sorted(grid))
    delta = vertex(deltas, np.array([grid[x] for x in deltas]))
    fine = delta + 0.25 * opts.radius_range * np.array([-0.5, 0.0, 0.5])
    delta = vertex(fine, misfit(fine))
    batch = make_tasks(delta, order)
    return delta, runner.map(_run_task, batch)


def _misfit_limit(fits: list[GrainFit], opts: SolveOptions) -> float:
    """RMS misfit (× gain) above which a fit in this frame is poor (see :class:`SolveOptions`).

    ``misfit_noise`` times the median misfit of the frame's solved, converged fits (the
    image noise and model error), at least ``misfit_floor`` and at most ``misfit``.
    """
    seen = [f.residual / f.gain for f in fits if f.solved and f.converged and f.gain > 0]
    if not seen:
        return opts.misfit
    return float(np.clip(opts.misfit_noise * np.median(seen), opts.misfit_floor, opts.misfit))


def _poor(fit: GrainFit) -> GrainFit:
    """The fit flagged ``poor_fit`` (its misfit is above the frame's limit)."""
    if "poor_fit" in fit.flag:
        return fit
    return dataclasses.replace(fit, flag=",".join(["poor_fit", *filter(None, fit.flag.split(","))]))


def _grain_g2(image, row) -> float:
    """Mean squared gradient over a grain's inner disk (ranks grains for calibration)."""
    (r0, r1, c0, c1), _ = _window(row.x_px, row.y_px, 0.7 * row.r_px, 0, image.shape)
    patch = image[r0:r1, c0:c1]
    if patch.shape[0] < 3 or patch.shape[1] < 3:
        return 0.0
    gy, gx = np.gradient(patch)
    return float(np.mean(gx**2 + gy**2))


def _tables(fits, grains, contacts, rows_of, scene):
    """Assemble the output grain and contact tables from the fits."""
    rows = [rows_of.get(gid, np.array([], int)) for gid in grains["id"]]
    f_n, f_t, e_n, e_t, sides = reconcile(fits, rows, contacts, scene.frictionless,
                                          scene.friction)
    c = contacts.copy()
    c["f_n"], c["f_t"], c["f_n_err"], c["f_t_err"], c["sides"] = f_n, f_t, e_n, e_t, sides
    c["f_n_fit"], c["f_t_fit"] = np.nan, np.nan
    flag_of = dict(zip(grains["id"], (f.flag for f in fits), strict=True))
    for fit, rr in zip(fits, rows, strict=True):
        if fit.theta is not None:
            c.loc[rr, "f_n_fit"] = fit.f_n
            c.loc[rr, "f_t_fit"] = fit.f_t
    c["solved"] = np.isfinite(c["f_n"].to_numpy())
    why = []
    for i, j, wall, ok in c[["i", "j", "wall", "solved"]].itertuples(index=False):
        if ok:
            why.append("")
            continue
        parts = [f"grain {i}: {flag_of.get(i) or 'unsolved'}"]
        if j != WALL:
            parts.append(f"grain {j}: {flag_of.get(j) or 'unsolved'}")
        else:
            parts.append(f"{wall} wall: seen from one side")
        why.append("; ".join(parts))
    c["flag"] = why

    g = grains.copy()
    g["solved"] = [f.solved for f in fits]
    g["flag"] = [f.flag for f in fits]
    g["residual"] = [f.residual for f in fits]
    g["converged"] = [f.converged for f in fits]
    g["cond"] = [f.cond for f in fits]
    g["n_contacts"] = [len(r) for r in rows]
    g["n_pixels"] = [f.n_pixels for f in fits]
    g["i0"] = [f.gain for f in fits]
    g["background"] = [f.background for f in fits]
    net = np.full(len(g), np.nan)
    vectors = force_vectors(c)
    for k, rr in enumerate(rows):
        total = c["f_n"].to_numpy()[rr].sum()
        if fits[k].solved and total > 0:
            net[k] = np.hypot(*vectors[rr].sum(axis=0)) / total
    g["net_force"] = net
    return g, c
