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
  :data:`NYQUIST` on more than :data:`STIFF_SHARE` of its pixels, where the gradient
  map aliases) gets every rescue stage whatever its misfit.
- **Resolution.** A fit whose fringes are finer than :data:`NYQUIST` on more than
  :data:`UNRESOLVED_SHARE` of its pixels rests on aliased, blurred fringes, where a
  branch a few fringes off fits about as well: unless it reproduces the image to
  ``misfit_floor``, it is flagged ``poor_fit,unresolved`` (not trusted).
- **Residual birefringence.** With the ``residual`` term, a fit whose residual field
  (RMS over the disk, :func:`_residual_fringes`) has :data:`MIN_RESIDUAL_FRINGES` or
  more and more fringes than its loads (their diametral equivalent, Σ f_n / 2 over the
  one-fringe force) explains the pattern by the residual field: the loads are not
  separable from it, so it is flagged ``poor_fit,residual`` (not trusted). On a
  12-fringe frictional scene without residual birefringence, such fits gave
  zero forces on four loaded contacts and passed.
- **Report.** RMS residual, converged flag, condition number of the weighted
  Jacobian, standard errors from the Gauss–Newton covariance (noise variance from the
  residual). Grains with one contact, cut by the image border (or flagged ``edge``),
  saturated or with too few pixels get no forces (NaN) and a flag saying why; so do
  fits that do not reproduce the image (``poor_fit``: their numbers are kept for
  inspection, never as forces).
"""

from __future__ import annotations

import dataclasses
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
from photoforce.solve.optimise import LMResult, levenberg_marquardt
from photoforce.solve.options import SolveOptions, solve_options
from photoforce.solve.photometry import (
    RESIDUAL_COLUMNS,
    Photometry,
    encode,
    linearise,
    residual_basis,
)
from photoforce.solve.start import (
    admitted_balance,
    balanced_start,
    gradient_start,
    rescue_starts,
    scale_scan,
)

LEVEL_PERCENTILES = (1, 99)  # the data's dark and bright ends: robust start levels
GAIN_RANGE_SHARE = 0.5  # a fitted gain is at least this share of the data's range between them:
# no pixel is brighter than background + gain (noise aside), and a gain near 0 is a trap
# in which the forces no longer move the model
RESCUE_GAIN = 0.01  # a rescue start is polished only if it lowers the cost by this share
MIN_START_GAIN = 1e-3  # start gain of a flat patch (fractions of full scale): stays positive
MAX_OWN_IMBALANCE = 0.5  # a fit whose loads leave more than half their sum unbalanced is wrong
BALANCE_MIN_FRINGES = 0.1  # … judged where the loads add up to this many fringes or more
BIN_STRIDE = 4  # a disk fitted on every 4th pixel or sparser is fitted on block averages instead
# (at 3, r ≈ 112 px synthetic disks fitted 2× the misfit of their strided fits: the blocks'
# 2 × 2 samples err where fringes are a few blocks apart; past 4 the strided fit's blurred
# model covers the whole disk at ≥ 16× the fitted pixels)
NYQUIST = 0.5  # fringes/px: the finest fringe spacing the pixel grid records; finer ones alias
UNRESOLVED_SHARE = 0.5  # a fit whose fringes are finer than that on more of its pixels rests
# on aliased, blurred fringes: a branch a few fringes off fits about as well (not trusted
# unless its misfit is below ``misfit_floor``)
MIN_RESIDUAL_FRINGES = 0.1  # a residual birefringence of this RMS fringe order or more …
# … that carries more fringes than the loads (Σ f_n / 2 over the one-fringe force) explains
# the grain's pattern by itself: the loads are not told apart from it (not trusted)
STIFF_SHARE = 0.25  # on this share already the gradient map aliases: the rescue runs whatever
# the misfit (a fit half a fringe off per contact stays below the poor-fit limit)


@dataclass
class GrainFit:
    """One grain's fit. Forces in N (NaN when not solved, with ``flag`` saying why).

    Attributes
    ----------
    f_n, f_t, f_n_err, f_t_err : numpy.ndarray
        Per contact: the forces and their standard errors (N).
    residual : float
        RMS pixel residual (fractions of full scale, in the image's own encoding).
    misfit : float
        RMS pixel residual of the linear model, in units of the gain (the poor-fit test).
    converged : bool
        The LM run ended on its tolerance.
    cond : float
        Condition number of the weighted Jacobian.
    flag : str
        "" or comma-separated reasons (see :func:`photoforce.solve.solve_frame`).
    gain, background : float
        Levels used (fractions of full scale, linear).
    gain_x, gain_y : float
        The gain's gradient across the disk (gain change per radius along x, y; 0 unless
        the illumination term is on).
    residual_fringes : float
        RMS fringe order of the fitted residual birefringence over the disk (0 unless
        the residual term is on).
    n_pixels : int
        Pixels fitted (binned pixels where ``binning`` > 1).
    binning : int
        The side (px) of the square blocks the grain's patch was averaged in before the
        fit (1: none; see :data:`BIN_STRIDE`): ``residual`` and ``misfit`` are per block.
    cost : float
        Σ r² of the fit (pixel and balance rows).
    theta, information, gradient, balance_rows : numpy.ndarray or None
        The quadratic model of the pixel misfit at θ (Gauss–Newton information and
        gradient over σ², nuisance gain and background profiled out) and the
        weighted balance rows over σ, which :func:`photoforce.solve.reconcile`
        combines across the network; θ is None for an unsolvable grain.
    params : numpy.ndarray or None
        Every fitted parameter (θ, residual coefficients, levels) of
        :class:`~photoforce.solve.model.GrainProblem`.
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
    misfit: float = np.nan
    converged: bool = False
    cond: float = np.nan
    flag: str = ""
    gain: float = np.nan
    background: float = np.nan
    gain_x: float = 0.0
    gain_y: float = 0.0
    residual_fringes: float = 0.0
    n_pixels: int = 0
    binning: int = 1
    cost: float = np.nan
    theta: np.ndarray | None = None
    params: np.ndarray | None = field(default=None, repr=False)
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
        return _finish(_fit_from(fitting, starts), fitting)
    linear = linearise(fitting.patch, fitting.photometry.gamma)
    gmap, gmap_fit = gradient_start(linear, fitting.cx, fitting.cy, r_px, beta, scene, opts,
                                    fitting.levels, scene.frictionless)
    starts = [balanced_start(gmap_fit, beta, scene.friction, scene.frictionless)]
    if opts.restarts > 1:  # minima of a scale scan along the start
        starts += scale_scan(fitting.rough.model, fitting.rough.data, starts[0],
                             fitting.levels, opts)[: opts.restarts - 1]
    best = _fit_from(fitting, starts)
    stiff = unresolved_share(fitting.problem, best.p) > STIFF_SHARE  # every rescue stage runs
    if opts.rescue_rounds and (stiff or fitting.problem.misfit(best) > opts.misfit):
        for rescue in rescue_starts(gmap, gmap_fit, beta, r_px, scene, opts, scene.frictionless):
            if rescue:
                best = min(best, _fit_from(fitting, rescue, beat=best), key=lambda run: run.cost)
            if not stiff and fitting.problem.misfit(best) <= opts.misfit:
                break
    return _finish(best, fitting)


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
    prepared = _prepare(image, x_px, y_px, r_px, beta, scene, opts, saturated, bit_depth, edge,
                        photometry)
    if isinstance(prepared, GrainFit):
        return prepared
    patch, cx, cy, sample, (window, pad, binning), (fit_scene, opts, fit_r) = prepared
    if binning > 1:  # the blur named in image pixels: the models take it ÷ binning
        photometry = photometry.replace(blur_px=scene.blur_px)
    return _fitting(patch, cx, cy, fit_r, beta, sample, fit_scene, opts, (gain, background),
                    window, keep_model, photometry, level_prior, rough, pad, binning)


def _prepare(image, x_px, y_px, r_px, beta, scene, opts, saturated, bit_depth, edge, photometry):
    """The grain's patch and fitted pixels, or the unsolved fit that says why there are none.

    Returns
    -------
    GrainFit or tuple
        An unsolved fit (no_contacts, edge, one_contact, saturated, too_few_pixels), or
        (patch, cx, cy, sample, (window, pad, binning), (scene, opts, r_px)): the patch
        (fractions of full
        scale, as recorded; widened past the image border by repeating its last pixels
        where the border cuts the window but not the disk; averaged in blocks of
        ``binning`` px where the disk would be fitted on every fourth pixel or sparser,
        :data:`BIN_STRIDE`), the disk centre in it (px, blocks), the bool mask of the
        fitted pixels, the window (r0, r1, c0, c1) in ``image``, the widening (top,
        bottom, left, right; px), and the scene, options and radius the fit works in
        (in blocks where ``binning`` > 1, :func:`_binned_scene`).
    """
    margin = blur_half_width(scene.blur_px) + WINDOW_MARGIN_PX
    window, _ = grain_window(x_px, y_px, r_px, margin, image.shape)
    _, clipped = grain_window(x_px, y_px, r_px, 0.0, image.shape)  # the border cuts the disk
    k = beta.size
    if not (edge or clipped):  # saturation first: a clipped disk shows no lit contacts
        r0, r1, c0, c1 = window
        pad = _border_pad(x_px, y_px, r_px, margin, window)
        widths = ((pad[0], pad[1]), (pad[2], pad[3]))
        patch = np.pad(np.asarray(image[r0:r1, c0:c1], dtype=float), widths, mode="edge")
        cx, cy = x_px - c0 + pad[2], y_px - r0 + pad[0]
        clip = None if saturated is None else np.pad(np.asarray(saturated)[r0:r1, c0:c1],
                                                     widths)
        sat = saturated_pixels(patch, clip, bit_depth)
        widen = _contact_widening(photometry, opts, r_px)
        full = sample_mask(patch.shape, cx, cy, r_px, beta, opts, every_pixel=True,
                           widen_px=widen)
        n_full = int(full.sum())
        if n_full and sat[full].mean() > opts.max_saturated:
            return unsolved(k, "saturated", n_full, window)
    if k == 0:
        return unsolved(0, "no_contacts", window=window)
    if edge or clipped:
        return unsolved(k, "edge", window=window)
    if k == 1:
        return unsolved(k, "one_contact", window=window)
    binning = bin_factor(n_full, opts)
    if binning > 1:
        patch, sat, cx, cy = _bin_patch(patch, sat, cx, cy, binning)
        scene, opts, r_px = _binned_scene(scene, opts, r_px, binning)
        widen /= binning
    sample = sample_mask(patch.shape, cx, cy, r_px, beta, opts, excluded=sat, widen_px=widen)
    n_pix = int(sample.sum())
    if n_pix < _fewest_pixels(opts, k, scene.frictionless, photometry):
        return unsolved(k, "too_few_pixels", n_pix, window)
    return patch, cx, cy, sample, (window, pad, binning), (scene, opts, r_px)


def bin_factor(n_pixels: int, opts: SolveOptions) -> int:
    """Block side (px) a disk of ``n_pixels`` fittable pixels is averaged in before its fit:
    the stride that would keep ``max_pixels`` of them, where that is
    :data:`BIN_STRIDE` or more, else 1.

    A strided fit of a blurred image still evaluates its model on every pixel the blur
    reaches from a fitted one — at such strides, the whole disk (a 437 px disk:
    ~600 000 pixels for 6000 fitted); averaged in blocks of the stride, the disk has
    about ``max_pixels`` pixels, the model is evaluated on those alone, and every
    pixel's light enters the fit (the noise per block falls by the block side).
    """
    stride = max(opts.stride, int(np.ceil(np.sqrt(n_pixels / max(opts.max_pixels, 1)))))
    return stride if stride >= BIN_STRIDE else 1


def _bin_patch(patch, sat, cx, cy, binning):
    """The patch and its clipped-pixel mask averaged in ``binning``² blocks from its corner
    (rows and columns past the last whole block dropped; a block is clipped if any of its
    pixels is), and the disk centre in blocks (pixel centres at integers in both)."""
    h, w = patch.shape[0] // binning, patch.shape[1] // binning
    blocks = patch[: h * binning, : w * binning].reshape(h, binning, w, binning)
    clipped = sat[: h * binning, : w * binning].reshape(h, binning, w, binning)
    shift = 0.5 * (binning - 1)
    return (blocks.mean(axis=(1, 3)), clipped.any(axis=(1, 3)), (cx - shift) / binning,
            (cy - shift) / binning)


def _binned_scene(scene: Scene, opts: SolveOptions, r_px: float, binning: int):
    """Scene, options and radius in blocks of ``binning`` px: pixel size × binning, blur and
    the options' pixel lengths ÷ binning (the rim band at least a block: a block across
    the rim mixes disk and background), the sub-samples per block axis at least half the
    block side (no farther apart than two image pixels: a block of dense fringes is not
    rendered by 2 × 2 samples; the model blurs them within the block,
    :class:`~photoforce.solve.model.GrainModel` ``pixel_scale``)."""
    scene = scene.replace(meters_per_pixel=scene.meters_per_pixel * binning,
                          blur_px=scene.blur_px / binning)
    opts = dataclasses.replace(opts, rim_px=max(opts.rim_px / binning, 1.0),
                               contact_px=opts.contact_px / binning, stride=1,
                               oversample=max(opts.oversample, (binning + 1) // 2))
    return scene, opts, r_px / binning


def binned_photometry(photometry: Photometry, binning: int) -> Photometry:
    """The model terms in blocks of ``binning`` px (blur and contact width ÷ binning)."""
    if binning == 1:
        return photometry
    blur = None if photometry.blur_px is None else photometry.blur_px / binning
    return photometry.replace(blur_px=blur, contact_px=photometry.contact_px / binning)


def _border_pad(x_px, y_px, r_px, margin, window) -> tuple[int, int, int, int]:
    """Rows and columns (top, bottom, left, right) that the image border takes off a whole
    disk's window: the blur's reach past the disk is modelled all the same (those pixels
    are never fitted), so a disk near the border is fitted as it would be in a wider frame
    (a crop and its full frame give one answer)."""
    (r0, r1, c0, c1), _ = grain_window(x_px, y_px, r_px, margin, (np.inf, np.inf))
    (q0, q1, p0, p1) = window
    return max(q0 - r0, 0), max(r1 - q1, 0), max(p0 - c0, 0), max(c1 - p1, 0)


def _contact_widening(photometry: Photometry, opts: SolveOptions, r_px: float) -> float:
    """Extra radius (px) of the contact discs for a contact of finite width: the disc
    reaches the arc's half width past ``max(contact_px, contact_frac·r)``."""
    return max(0.5 * photometry.contact_px - max(opts.contact_px, opts.contact_frac * r_px), 0.0)


def _fewest_pixels(opts: SolveOptions, k: int, frictionless: bool,
                   photometry: Photometry | None = None) -> int:
    """Fewest pixels a fit of ``k`` contacts needs: ``min_pixels``, and 2p + 2 for p unknowns."""
    m = k if frictionless else 2 * k
    if photometry is not None:
        m += (RESIDUAL_COLUMNS if photometry.residual else 0) + (
            2 if photometry.illumination else 0)
    return max(opts.min_pixels, 2 * m + 2)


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
    if thin.sum() < _fewest_pixels(opts, beta.size, frictionless, photometry):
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


def _descend(fitting: GrainFitting, starts, ftol: float) -> LMResult:
    """Short LM runs on the pixel-centre problem from every start, the best one continued.

    ``ftol``: the continuation's tolerance (looser than ``opts.ftol`` when a polish on
    the full model follows); one start alone runs to convergence at once.
    """
    opts, problem = fitting.opts, fitting.rough
    single = len(starts) == 1
    runs = [fitting.run(problem, fitting.start(s), opts.max_iter if single else opts.screen_iter,
                        ftol if single else opts.ftol) for s in starts]
    best = min(runs, key=lambda run: run.cost)
    if not best.converged:
        best = fitting.run(problem, best.p, opts.max_iter, ftol)
    return best


def _fit_from(fitting: GrainFitting, starts, beat: LMResult | None = None) -> LMResult:
    """The fit from ``starts``: screened on the pixel-centre model, polished on the full one.

    ``beat``: a fit already in hand (the rescue's); a start whose pixel-centre fit does
    not improve on that fit's pixel-centre misfit (by :data:`RESCUE_GAIN`) is not
    polished (its pixel-centre result is returned, never better than ``beat``): the
    rescue of a fit that cannot succeed costs pixel-centre fits only.
    """
    opts = fitting.opts
    if not fitting.polish:
        return _descend(fitting, starts, opts.ftol)
    # The pixel-centre fit only has to land in the full model's basin: looser tolerance.
    best = _descend(fitting, starts, max(opts.ftol, opts.coarse_ftol))
    if beat is not None:
        r = fitting.rough(beat.p, jac=False)[0][: fitting.rough.data.size]
        if best.cost - _prior_cost(fitting.rough, best) >= (1.0 - RESCUE_GAIN) * (r @ r):
            return LMResult(best.p, np.inf, best.residual, best.jacobian, False)
    return fitting.run(fitting.problem, best.p, opts.max_iter, opts.ftol)


def unresolved_share(problem: GrainProblem, p: np.ndarray) -> float:
    """Share of the fitted pixels whose model fringes at ``p`` are finer than
    :data:`NYQUIST` (:meth:`~photoforce.solve.model.GrainModel.fringe_frequency`; 0 for a
    model without sub-pixel samples)."""
    return float(np.mean(problem.model.fringe_frequency(p[: problem.n_basis]) > NYQUIST))


def _prior_cost(problem: GrainProblem, run: LMResult) -> float:
    """The part of a run's cost that is not pixel rows (balance and priors)."""
    r = run.residual[problem.data.size:]
    return float(r @ r)


def own_imbalance(theta: np.ndarray, fitting: GrainFitting) -> float:
    """|A θ| / Σ f_n of a grain's own fit: the net force (and, frictional, the net torque over
    R) that its loads leave, over their sum, A the balance rows the grain admits
    (:func:`~photoforce.solve.start.admitted_balance`); 0 for a load under
    :data:`BALANCE_MIN_FRINGES` fringes (nothing to weigh)."""
    frictionless = fitting.scene.frictionless
    f_n = theta if frictionless else theta[0::2]
    load = float(np.sum(f_n))
    if load < BALANCE_MIN_FRINGES * one_fringe_force(fitting.r_px, fitting.scene):
        return 0.0
    return float(np.linalg.norm(admitted_balance(fitting.beta, frictionless) @ theta)) / load


def load_fringes(theta: np.ndarray, fitting: GrainFitting) -> float:
    """The fringes a grain's loads make: their diametral equivalent Σ f_n / 2 over the
    one-fringe force (the fringe order at the centre of a disk squeezed by it)."""
    f_n = theta if fitting.scene.frictionless else theta[0::2]
    return float(np.sum(np.abs(f_n))) / 2 / one_fringe_force(fitting.r_px, fitting.scene)


def _finish(run: LMResult, fitting: GrainFitting) -> GrainFit:
    """Errors, condition number, flags and the quadratic model of the pixel misfit at the fit."""
    problem, opts = fitting.problem, fitting.opts
    n, m, k = problem.data.size, problem.m, fitting.beta.size
    n_bal = problem.balance.shape[0]
    r, j = run.residual, run.jacobian
    r_pix, j_pix = r[:n], j[:n]
    # pixel and prior rows: the information on θ and the nuisance; balance rows apart
    r_obs = np.concatenate((r_pix, r[n + n_bal:]))
    j_obs = np.vstack((j_pix, j[n + n_bal:]))
    dof = max(n - j.shape[1], 1)
    var = max(r_pix @ r_pix / dof, 1e-300)
    h_obs = j_obs.T @ j_obs / var
    g_obs = j_obs.T @ r_obs / var
    if j.shape[1] > m:  # profile out the nuisance: residual coefficients and levels
        h_tn = h_obs[:m, m:]
        h_nn_inv = np.linalg.pinv(h_obs[m:, m:])
        info = h_obs[:m, :m] - h_tn @ h_nn_inv @ h_tn.T
        grad = g_obs[:m] - h_tn @ h_nn_inv @ g_obs[m:]
    else:
        info, grad = h_obs, g_obs
    bal = problem.balance / np.sqrt(var)
    total = info + bal.T @ bal
    eig = np.linalg.eigvalsh(total)
    cond = float(np.sqrt(eig[-1] / eig[0])) if eig[0] > 0 else np.inf
    err = np.sqrt(np.clip(np.diag(np.linalg.pinv(total)), 0, None))
    theta = run.p[:m]
    gain, background, g_x, g_y = problem.levels(run.p)
    if fitting.scene.frictionless:
        f_n, f_t, f_n_err, f_t_err = theta, np.zeros(k), err, np.zeros(k)
    else:
        f_n, f_t, f_n_err, f_t_err = theta[0::2], theta[1::2], err[0::2], err[1::2]
    misfit = float(np.sqrt(r_pix @ r_pix / n) / gain)
    flags = []
    # fringes mostly finer than the pixels: trusted only if it reproduces the image to the
    # least limit a frame's noise gives (a branch a few fringes off leaves more)
    unresolved = (unresolved_share(problem, run.p) > UNRESOLVED_SHARE
                  and misfit > opts.misfit_floor)
    unbalanced = own_imbalance(theta, fitting) > MAX_OWN_IMBALANCE
    residual_fringes = _residual_fringes(run.p[m:problem.n_basis], fitting.scene)
    residual = residual_fringes >= max(MIN_RESIDUAL_FRINGES, load_fringes(theta, fitting))
    if misfit > opts.misfit or unresolved or unbalanced or residual:
        flags.append("poor_fit")
    if unresolved:
        flags.append("unresolved")
    if unbalanced:
        flags.append("unbalanced")
    if residual:
        flags.append("residual")
    if not run.converged:
        flags.append("not_converged")
    if cond > opts.max_cond:
        flags.append("ill_conditioned")
    model = problem.pixels(run.p, jac=False)[0]
    recorded = encode(model, fitting.photometry.gamma)
    model_patch = None
    if fitting.keep_model:
        shape = problem.model.shape
        model_patch = np.full(shape[0] * shape[1], np.nan)
        model_patch[problem.model.sample_idx] = recorded
        model_patch = model_patch.reshape(shape)
        if fitting.binning > 1:  # each block's value on its pixels, in the window's pixels
            s = fitting.binning
            r0, r1, c0, c1 = fitting.window
            full = np.full((r1 - r0 + sum(fitting.pad[:2]), c1 - c0 + sum(fitting.pad[2:])),
                           np.nan)
            full[: shape[0] * s, : shape[1] * s] = np.kron(model_patch, np.ones((s, s)))
            model_patch, shape = full, full.shape
        top, bottom, left, right = fitting.pad
        model_patch = model_patch[top:shape[0] - bottom, left:shape[1] - right]
    return GrainFit(
        f_n=np.array(f_n, dtype=float), f_t=np.array(f_t, dtype=float),
        f_n_err=np.array(f_n_err), f_t_err=np.array(f_t_err),
        residual=float(np.sqrt(np.mean((recorded - fitting.raw) ** 2))), misfit=misfit,
        converged=bool(run.converged), cond=cond, flag=",".join(flags), gain=float(gain),
        background=float(background), gain_x=float(g_x), gain_y=float(g_y),
        residual_fringes=residual_fringes,
        n_pixels=n, binning=fitting.binning, cost=float(run.cost), theta=theta.copy(),
        params=run.p.copy(),
        information=info,
        gradient=grad, balance_rows=bal, model=model_patch, window=fitting.window,
    )


def _residual_fringes(coef: np.ndarray, scene: Scene) -> float:
    """RMS fringe order over the unit disk of residual coefficients (N/m), 0 without them."""
    if coef.size == 0:
        return 0.0
    rr, phi = np.meshgrid(np.sqrt((np.arange(8) + 0.5) / 8), np.linspace(0, 2 * np.pi, 24,
                                                                        endpoint=False))
    poly = residual_basis((rr * np.cos(phi)).ravel(), (rr * np.sin(phi)).ravel())
    a, b = poly @ coef[:6], poly @ coef[6:]
    return float(np.sqrt(np.mean(a * a + 4 * b * b)) / scene.fringe_value)
