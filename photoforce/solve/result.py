"""One grain's fit as reported: :class:`GrainFit`, and the verdict on an LM run
(:func:`finish_fit`: standard errors, condition number, flags).

- **Resolution.** A fit whose fringes are finer than :data:`NYQUIST` on more than
  :data:`UNRESOLVED_SHARE` of its pixels rests on aliased, blurred fringes, where a
  branch a few fringes off fits about as well: unless it reproduces the image to
  ``misfit_floor``, it is flagged ``poor_fit,unresolved`` (not trusted).
- **Balance.** A fit whose loads leave more than :data:`MAX_OWN_IMBALANCE` of their
  sum unbalanced (:func:`own_imbalance`) is flagged ``poor_fit,unbalanced``.
- **Residual birefringence.** With the ``residual`` term, a fit whose residual field
  (RMS over the disk, :func:`_residual_fringes`) has :data:`MIN_RESIDUAL_FRINGES` or
  more and more fringes than its loads (:func:`load_fringes`) explains the pattern by
  the residual field: the loads are not separable from it, so it is flagged
  ``poor_fit,residual`` (not trusted). On a 12-fringe frictional scene without
  residual birefringence, such fits gave zero forces on four loaded contacts and passed.
- **Levels.** A dark-field fit whose bright fringe (background + gain) lies beyond
  :data:`MAX_PEAK` × full scale while no fitted pixel reaches :data:`UNCLIPPED` of it
  has not measured the fringes' amplitude: weak loads under a large gain mimic a
  washed-out stiff grain (light ∝ gain·f² there). It is flagged ``poor_fit,levels``.
- **Report.** RMS residual, converged flag, condition number of the weighted
  Jacobian, standard errors from the Gauss–Newton covariance (noise variance from the
  residual). Grains with one contact, cut by the image border (or flagged ``edge``),
  saturated or with too few pixels get no forces (NaN) and a flag saying why
  (:func:`unsolved`); so do fits that do not reproduce the image (``poor_fit``: their
  numbers are kept for inspection, never as forces).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from photoforce import photoelastic as pe
from photoforce.config import Scene
from photoforce.solve.model import GrainProblem, one_fringe_force
from photoforce.solve.optimise import LMResult
from photoforce.solve.photometry import encode, residual_basis
from photoforce.solve.start import admitted_balance

if TYPE_CHECKING:
    from photoforce.solve.grain import GrainFitting

MAX_OWN_IMBALANCE = 0.5  # a fit whose loads leave more than half their sum unbalanced is wrong
BALANCE_MIN_FRINGES = 0.1  # … judged where the loads add up to this many fringes or more
NYQUIST = 0.5  # fringes/px: the finest fringe spacing the pixel grid records; finer ones alias
UNRESOLVED_SHARE = 0.5  # a fit whose fringes are finer than that on more of its pixels rests
# on aliased, blurred fringes: a branch a few fringes off fits about as well (not trusted
# unless its misfit is below ``misfit_floor``)
MAX_PEAK = 1.5  # a dark-field fit whose bright fringe (background + gain) is this many times …
UNCLIPPED = 0.9  # … the full scale, where no fitted pixel reaches this share of it, has no
# measured fringe amplitude: its loads trade off against the gain (a lone 16-fringe grain with
# levels from its patch: zero loads, gain 2.3 on a patch of range 0.7, misfit 0.034, passed)
MIN_RESIDUAL_FRINGES = 0.1  # a residual birefringence of this RMS fringe order or more …
# … that carries more fringes than the loads (Σ f_n / 2 over the one-fringe force) explains
# the grain's pattern by itself: the loads are not told apart from it (not trusted)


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



def unresolved_share(problem: GrainProblem, p: np.ndarray) -> float:
    """Share of the fitted pixels whose model fringes at ``p`` are finer than
    :data:`NYQUIST` (:meth:`~photoforce.solve.model.GrainModel.fringe_frequency`; 0 for a
    model without sub-pixel samples)."""
    return float(np.mean(problem.model.fringe_frequency(p[: problem.n_basis]) > NYQUIST))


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


def finish_fit(run: LMResult, fitting: GrainFitting, share: float | None = None) -> GrainFit:
    """Errors, condition number, flags and the quadratic model of the pixel misfit at the fit.

    ``share``: :func:`unresolved_share` at the fit where the caller has it (else computed).
    """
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
    if share is None:
        share = unresolved_share(problem, run.p)
    unresolved = (share > UNRESOLVED_SHARE
                  and misfit > opts.misfit_floor)
    unbalanced = own_imbalance(theta, fitting) > MAX_OWN_IMBALANCE
    residual_fringes = _residual_fringes(run.p[m:problem.n_basis], fitting.scene)
    residual = residual_fringes >= max(MIN_RESIDUAL_FRINGES, load_fringes(theta, fitting))
    levels = (not pe.outside_light(fitting.scene.polariscope)
              and background + gain > MAX_PEAK and float(fitting.raw.max()) < UNCLIPPED)
    if misfit > opts.misfit or unresolved or unbalanced or residual or levels:
        flags.append("poor_fit")
    if unresolved:
        flags.append("unresolved")
    if unbalanced:
        flags.append("unbalanced")
    if residual:
        flags.append("residual")
    if levels:
        flags.append("levels")
    if not run.converged:
        flags.append("not_converged")
    if cond > opts.max_cond:
        flags.append("ill_conditioned")
    recorded = encode(problem.data + r_pix, fitting.photometry.gamma)  # the model's pixels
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
