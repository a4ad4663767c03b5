"""One grain's contact forces: bounded LM on its pixel residuals, with honest flags.

- **Unknowns.** θ = (f_n, f_t) per contact (N), or f_n alone for a frictionless
  scene; bounds f_n ≥ 0 and |f_t| ≤ μ f_n, kept by projecting each step onto the
  friction cone (:mod:`photoforce.solve.optimise`). Gain and background are fitted
  per grain or fixed (calibrated once per frame by :func:`photoforce.solve.solve_frame`).
- **Balance.** Force and torque balance of the grain as soft residual rows, weight
  ``balance_weight·√n_pixels / f_1`` (f_1: the force of one fringe at the grain's
  diameter; ``balance_weight`` in fractions of full scale). A frictionless grain of
  two contacts not exactly opposite admits no balanced load but zero; its rows are
  those of the two-force solution, equal normal loads
  (:func:`~photoforce.solve.start.admitted_balance`).
- **Start.** The gradient-map start (:mod:`photoforce.solve.start`); an LM run from
  there on the pixel-centre model (and, for ``restarts`` > 1, from the minima of a
  scale scan) lands in the basin of the final LM on the full sub-pixel model
  (:mod:`photoforce.solve.model`). If that fit's RMS misfit stays above
  ``misfit``·gain, the rescue supplies other starts and the best fit is kept; one
  still above is flagged ``poor_fit``. A stiff grain (fringes finer than
  :data:`~photoforce.solve.result.NYQUIST` on more than :data:`STIFF_SHARE` of its
  pixels, where the gradient map aliases) gets every rescue stage whatever its misfit,
  and, if its fit would be trusted (misfit within ``misfit``), a search over joint
  moves of two contacts (:func:`_pair_search`), with or without the rescue.
- **Verdict.** Errors, flags and the quadratic model of the misfit that the network
  reconciles: :func:`photoforce.solve.result.finish_fit`; the patch and its fitted
  pixels: :func:`photoforce.solve.patch.prepare_patch`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from photoforce import photoelastic as pe
from photoforce.config import Scene
from photoforce.solve.calibrate import level_noise
from photoforce.solve.model import GrainModel, GrainProblem, one_fringe_force
from photoforce.solve.optimise import LMResult, levenberg_marquardt
from photoforce.solve.options import SolveOptions, solve_options
from photoforce.solve.patch import binned_photometry, fewest_pixels, prepare_patch
from photoforce.solve.photometry import Photometry, linearise
from photoforce.solve.result import GrainFit, finish_fit, unresolved_share
from photoforce.solve.start import (
    admitted_balance,
    balanced_start,
    gradient_start,
    pair_starts,
    rescue_starts,
    scale_scan,
)

LEVEL_PERCENTILES = (1, 99)  # the data's dark and bright ends: robust start levels
GAIN_RANGE_SHARE = 0.5  # a fitted gain is at least this share of the data's range between them:
# no pixel is brighter than background + gain (noise aside), and a gain near 0 is a trap
# in which the forces no longer move the model
RESCUE_GAIN = 0.01  # a rescue start is polished only if it lowers the cost by this share
MIN_START_GAIN = 1e-3  # start gain of a flat patch (fractions of full scale): stays positive
STIFF_SHARE = 0.25  # on this share already the gradient map aliases: the rescue runs whatever
# the misfit (a fit half a fringe off per contact stays below the poor-fit limit)
PAIR_ROUNDS = 2  # rounds of the pair search of a stiff fit (each from the best so far)
PAIR_SCREEN_ITER = 2  # … each screening its starts by this many LM steps (a start half a
# fringe off raises the misfit before it relaxes: ranked by their misfit at once, the right
# minimum's start of the 12-fringe grain was not among the best 12 of 24)


@dataclass(frozen=True)
class GrainFitting:
    """What one grain's fit works with once it is known to be solvable.

    ``problem`` is the full (sub-pixel) model on every fitted pixel, ``rough`` the
    pixel-centre model on the thinned ones (the same object when no polish follows);
    ``levels``: start (gain, background); ``start_levels``: the start of the fitted
    level parameters (empty when calibrated); ``raw``: the image values at the fitted
    pixels as recorded (before the response is undone); ``patch``, ``cx``, ``cy``,
    ``sample``: the patch as recorded, the disk centre in it (px) and the fitted pixels;
    ``pad``: rows and columns (top, bottom, left, right) of the patch past the image
    border, outside ``window``; ``binning``: the side (px) of the blocks the patch was
    averaged in (1: none): ``patch``, ``cx``, ``cy``, ``sample``, ``r_px``, ``scene``
    (pixel size, blur) and ``opts`` (pixel lengths) are then in blocks, ``photometry``
    stays in image pixels (:func:`binned_photometry` gives the models').
    """

    problem: GrainProblem
    rough: GrainProblem
    levels: tuple[float, float]
    start_levels: np.ndarray
    raw: np.ndarray
    photometry: Photometry
    beta: np.ndarray
    r_px: float
    scene: Scene
    opts: SolveOptions
    window: tuple[int, int, int, int]
    keep_model: bool
    patch: np.ndarray
    cx: float
    cy: float
    sample: np.ndarray
    pad: tuple[int, int, int, int] = (0, 0, 0, 0)
    binning: int = 1

    @property
    def polish(self) -> bool:
        """The pixel-centre fit is followed by one on the full model."""
        return self.rough is not self.problem

    def start(self, theta: np.ndarray) -> np.ndarray:
        """LM parameters from forces θ (N): residual coefficients 0, the start levels."""
        extra = np.zeros(self.problem.n_basis - self.problem.m)
        return np.concatenate((theta, extra, self.start_levels))

    def run(self, problem: GrainProblem, p, max_iter: int, ftol: float) -> LMResult:
        """LM on ``problem`` from ``p`` with the scene's cone and the problem's level bound."""
        return levenberg_marquardt(problem, p, self.scene.friction, self.scene.frictionless,
                                   max_iter, ftol, bound=problem.bound)

    def variant(self, photometry: Photometry, oversample: int | None = None) -> GrainProblem:
        """The problem on the same pixels under other model terms (same levels model).

        The data follow the response (γ); the priors are left out; ``oversample``: the
        model's sub-pixel samples (default: the fit's).
        """
        scene, photometry = self.scene, binned_photometry(photometry, self.binning)
        if photometry.blur_px is not None:
            scene = scene.replace(blur_px=photometry.blur_px)
        model = GrainModel(self.patch.shape, self.cx, self.cy, self.r_px, self.beta, self.sample,
                           scene=scene, oversample=oversample or self.opts.oversample,
                           frictionless=scene.frictionless, photometry=photometry,
                           pixel_scale=self.binning)
        base = self.problem
        return GrainProblem(model, linearise(self.raw, photometry.gamma), base.balance,
                            base.fixed, tilt=base.n_levels == 4)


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
    photometry: Photometry | None = None,
    level_prior: tuple[np.ndarray, np.ndarray] | None = None,
    noise: float | None = None,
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
        The camera's calibrated levels (fractions of full scale, linear); fitted when
        None. With ``photometry.illumination`` they are only the start of the grain's
        own levels.
    saturated : numpy.ndarray, optional
        Bool mask of clipped pixels, the shape of ``image``.
    bit_depth : int, optional
        Without ``saturated``: pixels within half a count of full scale at this depth
        are clipped (:func:`photoforce.solve.model.saturation_threshold`; None: the
        8-bit rule, ≥ 1 − 0.5/255).
    edge : bool
        The grain is known to be cut by a wall or border (flagged, unsolved).
    keep_model : bool
        Store the fitted model patch (NaN off the fitted pixels), in the image's encoding.
    start : tuple of numpy.ndarray, optional
        (f_n, f_t) per contact (N) to start from instead of the gradient-map start
        (NaN entries: 0, then the load balanced; no rescue).
    photometry : Photometry, optional
        The frame's model terms (:mod:`photoforce.solve.photometry`); default none.
    level_prior : tuple of numpy.ndarray, optional
        With ``photometry.illumination``: (mean, weight) of rows that pull (gain,
        background, g_x, g_y) towards the frame's light field
        (:class:`~photoforce.solve.model.GrainProblem`).
    noise : float, optional
        The image's pixel noise σ (fractions of full scale, as recorded): a patch noisier
        than the gradient map's start bears is smoothed for it
        (:func:`~photoforce.solve.start.map_smoothing`). None: not known, not smoothed.

    Returns
    -------
    GrainFit
    """
    fitting = grain_fitting(image, x_px, y_px, r_px, beta, scene, options=options, gain=gain,
                            background=background, saturated=saturated, bit_depth=bit_depth,
                            edge=edge, keep_model=keep_model, photometry=photometry,
                            level_prior=level_prior)
    if isinstance(fitting, GrainFit):
        return fitting
    scene, opts, beta, r_px = fitting.scene, fitting.opts, fitting.beta, fitting.r_px
    if start is not None:
        theta = (np.asarray(start[0], float) if scene.frictionless
                 else pe.pack_forces(*start))
        starts = [balanced_start(np.nan_to_num(theta), beta, scene.friction,
                                 scene.frictionless)]
        return finish_fit(_fit_from(fitting, starts), fitting)
    linear = linearise(fitting.patch, fitting.photometry.gamma)
    # the noise per block of a binned patch: σ over the block side
    ratio = 0.0 if noise is None else level_noise(noise, *fitting.levels,
                                                  fitting.photometry.gamma) / fitting.binning
    gmap, gmap_fit = gradient_start(linear, fitting.cx, fitting.cy, r_px, beta, scene, opts,
                                    fitting.levels, scene.frictionless, noise=ratio)
    starts = [balanced_start(gmap_fit, beta, scene.friction, scene.frictionless)]
    if opts.restarts > 1:  # minima of a scale scan along the start
        starts += scale_scan(fitting.rough.model, fitting.rough.data, starts[0],
                             fitting.levels, opts)[: opts.restarts - 1]
    best = _fit_from(fitting, starts)
    share = unresolved_share(fitting.problem, best.p)
    stiff = share > STIFF_SHARE  # every rescue stage runs
    if opts.rescue_rounds and (stiff or fitting.problem.misfit(best) > opts.misfit):
        for rescue in rescue_starts(gmap, gmap_fit, beta, r_px, scene, opts, scene.frictionless):
            if rescue:
                best = min(best, _fit_from(fitting, rescue, beat=best), key=lambda run: run.cost)
            if not stiff and fitting.problem.misfit(best) <= opts.misfit:
                break
        share = unresolved_share(fitting.problem, best.p)
    # a stiff fit that would be trusted (the rescue's, too: from a zero start on 12 fringes)
    if share > STIFF_SHARE and fitting.problem.misfit(best) <= opts.misfit:
        found = _pair_search(fitting, best)
        if found is not best:
            best, share = found, None
    return finish_fit(best, fitting, share)


def grain_fitting(image, x_px, y_px, r_px, beta, scene: Scene, *, options=None, gain=None,
                  background=None, saturated=None, bit_depth=None, edge=False,
                  keep_model=False, photometry: Photometry | None = None,
                  level_prior=None, rough: bool = True) -> GrainFitting | GrainFit:
    """A grain's fitting problems (arguments as for :func:`solve_grain`), or the unsolved fit
    (no_contacts, edge, one_contact, saturated, too_few_pixels) that says why there are none.

    ``rough`` False: no pixel-centre problem (the full one in its place).
    """
    opts = solve_options(scene if options is None else options)
    photometry = photometry or Photometry()
    if photometry.blur_px is not None:  # the frame's fitted blur
        scene = scene.replace(blur_px=photometry.blur_px)
    beta = np.atleast_1d(np.asarray(beta, dtype=float))
    prepared = prepare_patch(image, x_px, y_px, r_px, beta, scene, opts, saturated, bit_depth, edge,
                        photometry)
    if isinstance(prepared, GrainFit):
        return prepared
    patch, cx, cy, sample, (window, pad, binning), (fit_scene, opts, fit_r) = prepared
    if binning > 1:  # the blur named in image pixels: the models take it ÷ binning
        photometry = photometry.replace(blur_px=scene.blur_px)
    return _fitting(patch, cx, cy, fit_r, beta, sample, fit_scene, opts, (gain, background),
                    window, keep_model, photometry, level_prior, rough, pad, binning)


def _fitting(patch, cx, cy, r_px, beta, sample, scene, opts, given, window, keep_model,
             photometry, level_prior, rough=True, pad=(0, 0, 0, 0),
             binning=1) -> GrainFitting:
    """The full and pixel-centre problems of a solvable grain, and its start levels.

    Search and screening run on the pixel-centre model (4× cheaper) on every
    ``coarse_stride``-th row and column of the fitted pixels, the polish on the full one.
    """
    frictionless = scene.frictionless
    build = dict(scene=scene, frictionless=frictionless, pixel_scale=binning,
                 photometry=binned_photometry(photometry, binning))
    model = GrainModel(patch.shape, cx, cy, r_px, beta, sample, oversample=opts.oversample,
                       **build)
    raw = patch.ravel()[model.sample_idx]
    data = linearise(raw, photometry.gamma)
    rows, cols = np.divmod(model.sample_idx, patch.shape[1])
    step = max(opts.coarse_stride, 1)
    thin = (rows % step == 0) & (cols % step == 0)
    if thin.sum() < fewest_pixels(opts, beta.size, frictionless, photometry):
        thin[:] = True
    if not rough or opts.oversample == 1 and thin.all():
        coarse = model
    else:
        sub = np.zeros(patch.size, bool)
        sub[model.sample_idx[thin]] = True
        coarse = GrainModel(patch.shape, cx, cy, r_px, beta, sub.reshape(patch.shape),
                            oversample=1, **build)
    f_1 = one_fringe_force(r_px, scene)
    n_pix = data.size
    balance = admitted_balance(beta, frictionless) * (opts.balance_weight * np.sqrt(n_pix) / f_1)
    given_levels = None if given[0] is None or given[1] is None else (float(given[0]),
                                                                      float(given[1]))
    tilt = photometry.illumination
    fixed = None if tilt else given_levels
    lo, hi = np.percentile(data, LEVEL_PERCENTILES)
    levels = (max(hi - lo, MIN_START_GAIN), lo) if given_levels is None else given_levels

    def problem(m, values, rows_scale):
        prior = None if level_prior is None else (level_prior[0], level_prior[1] * rows_scale)
        return GrainProblem(m, values, balance * rows_scale, fixed, tilt=tilt, level_prior=prior,
                            residual_weight=photometry.residual_weight * rows_scale,
                            min_gain=GAIN_RANGE_SHARE * (hi - lo))

    full = problem(model, data, 1.0)
    rough = full if coarse is model else problem(coarse, data[thin], np.sqrt(thin.mean()))
    start_levels = (np.zeros(0) if fixed is not None
                    else np.array([*levels, 0.0, 0.0][: full.n_levels]))
    return GrainFitting(full, rough, levels, start_levels, raw, photometry, beta, r_px, scene,
                        opts, window, keep_model, patch, cx, cy, sample, pad, binning)


def _descend(fitting: GrainFitting, starts, ftol: float,
             screen_iter: int | None = None) -> LMResult:
    """Short LM runs on the pixel-centre problem from every start, the best one continued.

    ``ftol``: the continuation's tolerance (looser than ``opts.ftol`` when a polish on
    the full model follows); one start alone runs to convergence at once;
    ``screen_iter``: the short runs' steps (default ``opts.screen_iter``).
    """
    opts, problem = fitting.opts, fitting.rough
    single = len(starts) == 1
    short = opts.screen_iter if screen_iter is None else screen_iter
    runs = [fitting.run(problem, fitting.start(s), opts.max_iter if single else short,
                        ftol if single else opts.ftol) for s in starts]
    best = min(runs, key=lambda run: run.cost)
    if not best.converged:
        best = fitting.run(problem, best.p, opts.max_iter, ftol)
    return best


def _fit_from(fitting: GrainFitting, starts, beat: LMResult | None = None,
              screen_iter: int | None = None) -> LMResult:
    """The fit from ``starts``: screened on the pixel-centre model, polished on the full one.

    ``beat``: a fit already in hand (the rescue's); a start whose pixel-centre fit does
    not improve on that fit's pixel-centre misfit (by :data:`RESCUE_GAIN`) is not
    polished (its pixel-centre result is returned, never better than ``beat``): the
    rescue of a fit that cannot succeed costs pixel-centre fits only. ``screen_iter``: as
    for :func:`_descend`.
    """
    opts = fitting.opts
    if not fitting.polish:
        return _descend(fitting, starts, opts.ftol, screen_iter)
    # The pixel-centre fit only has to land in the full model's basin: looser tolerance.
    best = _descend(fitting, starts, max(opts.ftol, opts.coarse_ftol), screen_iter)
    if beat is not None:
        r = fitting.rough(beat.p, jac=False)[0][: fitting.rough.data.size]
        if best.cost - _prior_cost(fitting.rough, best) >= (1.0 - RESCUE_GAIN) * (r @ r):
            return LMResult(best.p, np.inf, best.residual, best.jacobian, False)
    return fitting.run(fitting.problem, best.p, opts.max_iter, opts.ftol)


def _pair_search(fitting: GrainFitting, best: LMResult) -> LMResult:
    """A stiff fit moved jointly on pairs of contacts (:func:`pair_starts`), up to
    :data:`PAIR_ROUNDS` rounds while a round lowers the cost; each round's starts are
    screened by :data:`PAIR_SCREEN_ITER` LM steps on the pixel-centre model and only one
    that beats ``best`` there is polished (:func:`_fit_from`)."""
    scene, m = fitting.scene, fitting.problem.m
    for _ in range(PAIR_ROUNDS):
        starts = pair_starts(best.p[:m], fitting.beta, fitting.r_px, scene, scene.frictionless)
        if not starts:
            break
        run = _fit_from(fitting, starts, beat=best, screen_iter=PAIR_SCREEN_ITER)
        if run.cost >= best.cost:
            break
        best = run
    return best


def _prior_cost(problem: GrainProblem, run: LMResult) -> float:
    """The part of a run's cost that is not pixel rows (balance and priors)."""
    r = run.residual[problem.data.size:]
    return float(r @ r)


