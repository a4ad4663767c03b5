"""One grain's contact forces: bounded LM on its pixel residuals, with honest flags.

- **Unknowns.** θ = (f_n, f_t) per contact (N), or f_n alone for a frictionless
  scene; bounds f_n ≥ 0 and |f_t| ≤ μ f_n, kept by projecting each step onto the
  friction cone (:mod:`photoforce.solve.optimise`). Gain and background are fitted
  per grain or fixed (calibrated once per frame by :func:`photoforce.solve.solve_frame`).
- **Balance.** Force and torque balance of the grain as soft residual rows, weight
  ``balance_weight·√n_pixels / f_1`` (f_1: the force of one fringe at the grain's
  diameter; ``balance_weight`` in fractions of full scale).
- **Start.** The gradient-map start (:mod:`photoforce.solve.start`); an LM run from
  there on the pixel-centre model (and, for ``restarts`` > 1, from the minima of a
  scale scan) lands in the basin of the final LM on the full sub-pixel model
  (:mod:`photoforce.solve.model`). If that fit's RMS misfit stays above
  ``misfit``·gain, the rescue supplies other starts and the best fit is kept; one
  still above is flagged ``poor_fit``.
- **Report.** RMS residual, converged flag, condition number of the weighted
  Jacobian, standard errors from the Gauss–Newton covariance (noise variance from the
  residual). Grains with one contact, cut by the image border (or flagged ``edge``),
  saturated or with too few pixels get no forces (NaN) and a flag saying why; so do
  fits that do not reproduce the image (``poor_fit``: their numbers are kept for
  inspection, never as forces).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from photoforce import photoelastic as pe
from photoforce.config import Scene
from photoforce.solve.model import (
    WINDOW_MARGIN_PX,
    GrainModel,
    GrainProblem,
    blur_half_width,
    grain_window,
    one_fringe_force,
    sample_mask,
    saturated_pixels,
)
from photoforce.solve.network import balance_matrix
from photoforce.solve.optimise import LMResult, levenberg_marquardt
from photoforce.solve.options import SolveOptions, solve_options
from photoforce.solve.start import balanced_start, gradient_start, rescue_starts, scale_scan

LEVEL_PERCENTILES = (1, 99)  # the data's dark and bright ends: robust start levels
MIN_START_GAIN = 1e-3  # start gain of a flat patch (fractions of full scale): stays positive


@dataclass
class GrainFit:
    """One grain's fit. Forces in N (NaN when not solved, with ``flag`` saying why).

    Attributes
    ----------
    f_n, f_t, f_n_err, f_t_err : numpy.ndarray
        Per contact: the forces and their standard errors (N).
    residual : float
        RMS pixel residual (fractions of full scale).
    converged : bool
        The LM run ended on its tolerance.
    cond : float
        Condition number of the weighted Jacobian.
    flag : str
        "" or comma-separated reasons (see :func:`photoforce.solve.solve_frame`).
    gain, background : float
        Levels used (fractions of full scale).
    n_pixels : int
        Pixels fitted.
    cost : float
        Σ r² of the fit (pixel and balance rows).
    theta, information, gradient, balance_rows : numpy.ndarray or None
        The quadratic model of the pixel misfit at θ (Gauss–Newton information and
        gradient over σ², nuisance gain and background profiled out) and the
        weighted balance rows over σ, which :func:`photoforce.solve.reconcile`
        combines across the network; θ is None for an unsolvable grain.
    model : numpy.ndarray or None
        The fitted model patch (NaN off the fitted pixels) when asked for.
    window : tuple of int or None
        (r0, r1, c0, c1) of the grain's patch in the image.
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


def unsolved(k: int, flag: str, n_pixels: int = 0, window=None) -> GrainFit:
    """A grain of ``k`` contacts that gets no forces (NaN), and ``flag`` saying why."""
    nan = np.full(k, np.nan)
    return GrainFit(nan, nan.copy(), nan.copy(), nan.copy(), flag=flag, n_pixels=n_pixels,
                    window=window)


@dataclass(frozen=True)
class _GrainFitting:
    """What one grain's fit works with once it is known to be solvable.

    ``problem`` is the full (sub-pixel) model on every fitted pixel, ``rough`` the
    pixel-centre model on the thinned ones (the same object when no polish follows);
    ``levels``: start (gain, background); ``fixed``: whether they are calibrated.
    """

    problem: GrainProblem
    rough: GrainProblem
    levels: tuple[float, float]
    fixed: bool
    beta: np.ndarray
    r_px: float
    scene: Scene
    opts: SolveOptions
    window: tuple[int, int, int, int]
    keep_model: bool

    @property
    def polish(self) -> bool:
        """The pixel-centre fit is followed by one on the full model."""
        return self.rough is not self.problem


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
    bit_depth: int | None = None,
    edge: bool = False,
    keep_model: bool = False,
    start: tuple[np.ndarray, np.ndarray] | None = None,
) -> GrainFit:
    """Fit the contact forces (N) of one grain at (x_px, y_px), radius r_px, in ``image``.

    Parameters
    ----------
    image : numpy.ndarray
        Fringe image as fractions of full scale (float), pixel (row, col) centred at
        (x, y) = (col, row).
    x_px, y_px, r_px : float
        The disk (px).
    beta : array_like
        Contact angles (rad, DESIGN.md §2).
    scene : Scene
        Camera blur, material, friction, polariscope and preset.
    options : SolveOptions or str, optional
        Default: the scene's preset.
    gain, background : float, optional
        The camera's calibrated levels (fractions of full scale); fitted when None.
    saturated : numpy.ndarray, optional
        Bool mask of clipped pixels, the shape of ``image``.
    bit_depth : int, optional
        Without ``saturated``: pixels within half a count of full scale at this depth
        are clipped (:func:`photoforce.solve.model.saturation_threshold`; None: the
        8-bit rule, ≥ 1 − 0.5/255).
    edge : bool
        The grain is known to be cut by a wall or border (flagged, unsolved).
    keep_model : bool
        Store the fitted model patch (NaN off the fitted pixels).
    start : tuple of numpy.ndarray, optional
        (f_n, f_t) per contact (N) to start from instead of the gradient-map start
        (NaN entries: 0, then the load balanced; no rescue).

    Returns
    -------
    GrainFit
    """
    opts = solve_options(scene if options is None else options)
    beta = np.atleast_1d(np.asarray(beta, dtype=float))
    prepared = _prepare(image, x_px, y_px, r_px, beta, scene, opts, saturated, bit_depth, edge)
    if isinstance(prepared, GrainFit):
        return prepared
    patch, cx, cy, sample, window = prepared
    fitting = _fitting(patch, cx, cy, r_px, beta, sample, scene, opts, gain, background,
                       window, keep_model)
    if start is not None:
        theta = (np.asarray(start[0], float) if scene.frictionless
                 else pe.pack_forces(*start))
        starts = [balanced_start(np.nan_to_num(theta), beta, scene.friction,
                                 scene.frictionless)]
        return _finish(_fit_from(fitting, starts), fitting)
    gmap, gmap_fit = gradient_start(patch, cx, cy, r_px, beta, scene, opts, fitting.levels,
                                    scene.frictionless)
    starts = [balanced_start(gmap_fit, beta, scene.friction, scene.frictionless)]
    if opts.restarts > 1:  # minima of a scale scan along the start
        starts += scale_scan(fitting.rough.model, fitting.rough.data, starts[0],
                             fitting.levels, opts)[: opts.restarts - 1]
    best = _fit_from(fitting, starts)
    if opts.rescue_rounds and fitting.problem.misfit(best) > opts.misfit:
        for rescue in rescue_starts(gmap, gmap_fit, beta, r_px, scene, opts, scene.frictionless):
            if rescue:
                best = min(best, _fit_from(fitting, rescue), key=lambda run: run.cost)
            if fitting.problem.misfit(best) <= opts.misfit:
                break
    return _finish(best, fitting)


def _prepare(image, x_px, y_px, r_px, beta, scene, opts, saturated, bit_depth, edge):
    """The grain's patch and fitted pixels, or the unsolved fit that says why there are none.

    Returns
    -------
    GrainFit or tuple
        An unsolved fit (no_contacts, edge, one_contact, saturated, too_few_pixels), or
        (patch, cx, cy, sample, window): the patch (fractions of full scale), the disk
        centre in it (px), the bool mask of the fitted pixels and (r0, r1, c0, c1).
    """
    margin = blur_half_width(scene.blur_px) + WINDOW_MARGIN_PX
    window, clipped = grain_window(x_px, y_px, r_px, margin, image.shape)
    k = beta.size
    if k == 0:
        return unsolved(0, "no_contacts", window=window)
    if edge or clipped:
        return unsolved(k, "edge", window=window)
    if k == 1:
        return unsolved(k, "one_contact", window=window)
    r0, r1, c0, c1 = window
    patch = np.asarray(image[r0:r1, c0:c1], dtype=float)
    cx, cy = x_px - c0, y_px - r0
    clip = None if saturated is None else np.asarray(saturated)[r0:r1, c0:c1]
    sat = saturated_pixels(patch, clip, bit_depth)
    full = sample_mask(patch.shape, cx, cy, r_px, beta, opts, every_pixel=True)
    n_full = int(full.sum())
    if n_full and sat[full].mean() > opts.max_saturated:
        return unsolved(k, "saturated", n_full, window)
    sample = sample_mask(patch.shape, cx, cy, r_px, beta, opts, excluded=sat)
    n_pix = int(sample.sum())
    if n_pix < _fewest_pixels(opts, k, scene.frictionless):
        return unsolved(k, "too_few_pixels", n_pix, window)
    return patch, cx, cy, sample, window


def _fewest_pixels(opts: SolveOptions, k: int, frictionless: bool) -> int:
    """Fewest pixels a fit of ``k`` contacts needs: ``min_pixels``, and 2m + 2 for m unknowns."""
    m = k if frictionless else 2 * k
    return max(opts.min_pixels, 2 * m + 2)


def _fitting(patch, cx, cy, r_px, beta, sample, scene, opts, gain, background, window,
             keep_model) -> _GrainFitting:
    """The full and pixel-centre problems of a solvable grain, and its start levels.

    Search and screening run on the pixel-centre model (4× cheaper) on every
    ``coarse_stride``-th row and column of the fitted pixels, the polish on the full one.
    """
    frictionless = scene.frictionless
    model = GrainModel(patch.shape, cx, cy, r_px, beta, sample, scene=scene,
                       oversample=opts.oversample, frictionless=frictionless)
    data = patch.ravel()[model.sample_idx]
    rows, cols = np.divmod(model.sample_idx, patch.shape[1])
    step = max(opts.coarse_stride, 1)
    thin = (rows % step == 0) & (cols % step == 0)
    if thin.sum() < _fewest_pixels(opts, beta.size, frictionless):
        thin[:] = True
    if opts.oversample == 1 and thin.all():
        coarse = model
    else:
        sub = np.zeros(patch.size, bool)
        sub[model.sample_idx[thin]] = True
        coarse = GrainModel(patch.shape, cx, cy, r_px, beta, sub.reshape(patch.shape),
                            scene=scene, oversample=1, frictionless=frictionless)
    f_1 = one_fringe_force(r_px, scene)
    n_pix = data.size
    balance = balance_matrix(beta, frictionless) * (opts.balance_weight * np.sqrt(n_pix) / f_1)
    fixed = None if gain is None or background is None else (float(gain), float(background))
    problem = GrainProblem(model, data, balance, fixed)
    if coarse is model:
        rough = problem
    else:
        rough = GrainProblem(coarse, data[thin], balance * np.sqrt(thin.mean()), fixed)
    if fixed is None:
        lo, hi = np.percentile(data, LEVEL_PERCENTILES)
        levels = (max(hi - lo, MIN_START_GAIN), lo)
    else:
        levels = fixed
    return _GrainFitting(problem, rough, levels, fixed is not None, beta, r_px, scene, opts,
                         window, keep_model)


def _descend(fitting: _GrainFitting, starts, ftol: float) -> LMResult:
    """Short LM runs on the pixel-centre problem from every start, the best one continued.

    ``ftol``: the continuation's tolerance (looser than ``opts.ftol`` when a polish on
    the full model follows); one start alone runs to convergence at once.
    """
    opts, scene, problem = fitting.opts, fitting.scene, fitting.rough
    single = len(starts) == 1
    runs = [levenberg_marquardt(problem,
                                s if fitting.fixed else np.concatenate((s, fitting.levels)),
                                scene.friction, scene.frictionless,
                                opts.max_iter if single else opts.screen_iter,
                                ftol if single else opts.ftol) for s in starts]
    best = min(runs, key=lambda run: run.cost)
    if not best.converged:
        best = levenberg_marquardt(problem, best.p, scene.friction, scene.frictionless,
                                   opts.max_iter, ftol)
    return best


def _fit_from(fitting: _GrainFitting, starts) -> LMResult:
    """The fit from ``starts``: screened on the pixel-centre model, polished on the full one."""
    opts, scene = fitting.opts, fitting.scene
    if not fitting.polish:
        return _descend(fitting, starts, opts.ftol)
    # The pixel-centre fit only has to land in the full model's basin: looser tolerance.
    best = _descend(fitting, starts, max(opts.ftol, opts.coarse_ftol))
    return levenberg_marquardt(fitting.problem, best.p, scene.friction, scene.frictionless,
                               opts.max_iter, opts.ftol)


def _finish(run: LMResult, fitting: _GrainFitting) -> GrainFit:
    """Errors, condition number, flags and the quadratic model of the pixel misfit at the fit."""
    problem, opts = fitting.problem, fitting.opts
    n, m, k = problem.data.size, problem.m, fitting.beta.size
    r, j = run.residual, run.jacobian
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
    theta = run.p[:m]
    gain, background = problem.scale(run.p)
    if fitting.scene.frictionless:
        f_n, f_t, f_n_err, f_t_err = theta, np.zeros(k), err, np.zeros(k)
    else:
        f_n, f_t, f_n_err, f_t_err = theta[0::2], theta[1::2], err[0::2], err[1::2]
    flags = []
    if np.sqrt(r_pix @ r_pix / n) > opts.misfit * gain:
        flags.append("poor_fit")
    if not run.converged:
        flags.append("not_converged")
    if cond > opts.max_cond:
        flags.append("ill_conditioned")
    model_patch = None
    if fitting.keep_model:
        model = problem.model
        model_patch = np.full(model.shape[0] * model.shape[1], np.nan)
        model_patch[model.sample_idx] = background + gain * model.light(theta, jac=False)[0]
        model_patch = model_patch.reshape(model.shape)
    return GrainFit(
        f_n=np.array(f_n, dtype=float), f_t=np.array(f_t, dtype=float),
        f_n_err=np.array(f_n_err), f_t_err=np.array(f_t_err),
        residual=float(np.sqrt(r_pix @ r_pix / n)), converged=bool(run.converged), cond=cond,
        flag=",".join(flags), gain=float(gain), background=float(background), n_pixels=n,
        cost=float(run.cost), theta=theta.copy(), information=info, gradient=grad,
        balance_rows=bal, model=model_patch, window=fitting.window,
    )
