"""Which model terms a frame needs, and their values, from its calibration grains.

Each term of :class:`~photoforce.solve.photometry.Photometry` is tested on the
frame's calibration grains (the grains with the most fringes) by its **score**: the
drop of the pixel misfit that one Gauss–Newton step in the term would give, every
grain's own forces, levels and other nuisance re-fitted to first order (the term's
derivative projected out of the grain's Jacobian). Misfits are taken as the camera
recorded them (model light through the response), so that fits under different
responses compare on the same data. A term of k parameters is switched on
("auto") when its drop exceeds (k·ln n + 6) times the misfit per pixel σ̂² (n pixels:
the Bayesian information criterion falls by more than 6, "strong" evidence); "on"
switches it on whatever the evidence, "off" never.

- Shared terms (:data:`SHARED_TERMS`: response γ, blur σ², bandwidth w², contact
  width a²) are fitted jointly by damped Gauss–Newton steps on the same projected
  derivatives, each step checked by refitting the calibration grains at the new values.
- Per-grain terms (:data:`GRAIN_TERMS`: illumination, residual birefringence) are
  switched on for every grain; their calibration fits give the priors of the main
  pass (:func:`light_field`, :func:`residual_weight`).

Steps and bounds are in the fitted variables (:data:`STEPS`, :func:`bounds`).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from photoforce.config import Scene
from photoforce.solve.grain import grain_fitting
from photoforce.solve.job import FrameModel, GrainTask, LightField
from photoforce.solve.model import GrainProblem
from photoforce.solve.photometry import RESIDUAL_COLUMNS, TERMS, Photometry, encode, encode_slope
from photoforce.solve.result import GrainFit

SHARED_TERMS = ("response", "blur", "bandwidth", "contact_width")
GRAIN_TERMS = {"illumination": 4, "residual": RESIDUAL_COLUMNS}  # parameters per grain
#: finite-difference steps in the fitted variables: γ, σ² (px²), w², a² (px²)
STEPS = {"response": 0.1, "blur": 0.25, "bandwidth": 1e-3, "contact_width": 9.0}
SRGB_GAMMA = 2.2  # the sRGB / Rec. 709 encoding most cameras write: the response's second start
MAX_GAMMA = 4.0  # responses from γ = 1/4 (strongly compressive) …
MIN_GAMMA = 0.25  # … to γ = 4 (strongly expansive)
MAX_BANDWIDTH = 0.3  # a white-light source: Δλ/λ ≈ 0.3
MAX_BLUR_FRACTION = 0.25  # a blur σ beyond a quarter of the radius leaves no fringes
GN_ROUNDS = 4  # Gauss–Newton steps of the shared terms at most
GN_DAMPING = 1e-2  # first damping (× the diagonal) after a step that did not lower the misfit
GN_REJECTS = 2  # trials in a row that raise the misfit: the shared terms' fit stops
GN_SETTLED = 0.05  # steps below this share of every term's finite-difference step: settled
SELECTION_ROUNDS = 3  # screen, fit, screen what is left: at most three times
STRONG_EVIDENCE = 6.0  # ΔBIC a term must win by: "strong" (Kass & Raftery, JASA 90, 773, 1995)
SAMPLING_ERROR = 0.01  # evidence only where the model's sub-pixel sampling errs by less (contrast)
FAR_FRACTION = 0.3  # × r: residual birefringence is judged on pixels this far from every contact
MIN_SPREAD = 1e-3  # × the gain: floor of a level's spread (a prior never becomes a constraint)


def variable(ph: Photometry, term: str, scene: Scene) -> float:
    """The fitted variable of a shared term: γ, σ² (px²), w², a² (px²)."""
    if term == "response":
        return ph.gamma
    if term == "blur":
        return ph.blur(scene) ** 2
    return (ph.bandwidth if term == "bandwidth" else ph.contact_px) ** 2


def with_variable(ph: Photometry, term: str, value: float) -> Photometry:
    """``ph`` with a shared term's variable set (squares taken back by their root)."""
    if term == "response":
        return ph.replace(gamma=float(value))
    root = float(np.sqrt(max(value, 0.0)))
    key = {"blur": "blur_px", "bandwidth": "bandwidth", "contact_width": "contact_px"}[term]
    return ph.replace(**{key: root})


def bounds(term: str, r_px: float) -> tuple[float, float]:
    """Range of a shared term's variable for disks of radius ``r_px`` (px)."""
    if term == "response":
        return MIN_GAMMA, MAX_GAMMA
    if term == "bandwidth":
        return 0.0, MAX_BANDWIDTH**2
    if term == "blur":
        return 0.0, (MAX_BLUR_FRACTION * r_px) ** 2
    return 0.0, r_px**2


@dataclass(frozen=True)
class EvidenceItem:
    """One calibration grain's evidence job: its task, its fit's parameters, the terms."""

    task: GrainTask
    params: np.ndarray
    shared: tuple[str, ...]
    grain_terms: tuple[str, ...]


@dataclass(frozen=True)
class Evidence:
    """One grain's evidence (residuals in the image's recorded units).

    ``n``: pixels; ``rss``: Σ r²; ``score``, ``curvature``: D̃ᵀr and D̃ᵀD̃ of the shared
    terms' projected derivatives (per unit of their variables); ``drop``: per-grain term
    → the projected drop of Σ r² with its parameters free (illumination: the gain's
    gradient only); ``levels``, ``level_information``: the grain's own (gain,
    background) and their information (Σ r² per level unit², forces profiled out), None
    when the levels were not fitted.
    """

    n: int
    rss: float
    score: np.ndarray
    curvature: np.ndarray
    drop: dict
    levels: np.ndarray | None = None
    level_information: np.ndarray | None = None


def _projected_drop(columns: np.ndarray, r: np.ndarray) -> float:
    """rᵀD(DᵀD)⁻¹Dᵀr: the drop of Σ r² with the (already projected) columns D free."""
    score = columns.T @ r
    coef = np.linalg.pinv(columns.T @ columns) @ score
    return float(coef @ score)


def _projector(j: np.ndarray):
    """x ↦ x − J(JᵀJ)⁺Jᵀx: what of x the columns of J cannot fit."""
    gram = np.linalg.pinv(j.T @ j)

    def project(x):
        return x - j @ (gram @ (j.T @ x))

    return project


def _term_column(fitting, term: str, p: np.ndarray, step: float, keep: np.ndarray,
                 slope: np.ndarray) -> np.ndarray:
    """∂(recorded pixels)/∂(a shared term's variable) at ``p`` on the ``keep`` pixels.

    Levels and forces stay. The response changes how the same light is recorded; the
    blur moves by the heat equation; the bandwidth changes the light alone; a contact's
    width needs new bases, taken on the pixel-centre model (a derivative needs no finer
    samples, and its seven nodes a contact cost that much less).
    """
    ph, problem = fitting.photometry, fitting.problem
    pixels, _, gain_map, _ = problem.pixels(p, jac=False)
    if term == "response":
        return (encode(pixels[keep], ph.gamma + step) - encode(pixels[keep], ph.gamma)) / step
    if term == "blur" and problem.model.blur_px > 0:
        light = problem.model.blur_slope(p[: problem.n_basis])
        return slope * (gain_map * light)[keep]
    if term == "bandwidth":
        model = copy.copy(problem.model)
        model.bandwidth = float(np.sqrt(ph.bandwidth**2 + step))
        moved = GrainProblem(model, problem.data, problem.balance, problem.fixed,
                             tilt=problem.n_levels == 4)
        return slope * (moved.pixels(p, jac=False)[0] - pixels)[keep] / step
    moved = with_variable(ph, term, variable(ph, term, fitting.scene) + step)
    base = fitting.variant(ph, oversample=1).pixels(p, jac=False)[0]
    other = fitting.variant(moved, oversample=1).pixels(p, jac=False)[0]
    return slope * (other - base)[keep] / step


def resolved_frequency(oversample: int) -> float:
    """Highest fringe frequency (fringes/px) that ``oversample``² sub-pixel samples render to
    :data:`SAMPLING_ERROR` of the contrast: s samples of a plane wave of frequency f per
    axis average to 1 − π²f²(1 − 1/s²)/6, the pixel to 1 − π²f²/6, an error of
    π²f²/(6s²); unbounded for one sample per pixel (that model is never polished on)."""
    if oversample == 1:
        return np.inf
    return float(oversample * np.sqrt(6.0 * SAMPLING_ERROR) / np.pi)


def grain_evidence(item: EvidenceItem) -> Evidence | None:
    """The evidence of one grain at its fit (None if it cannot be fitted).

    Residuals are taken as the camera recorded them (the model's light through the
    response, minus the image), so that fits under different responses compare on the
    same data. Only pixels whose fringes the model's sampling resolves
    (:func:`resolved_frequency`) count: near a contact the 2×2 samples' own error would
    pass for a model term.
    """
    task = item.task
    fitting = grain_fitting(task.patch, task.x_px, task.y_px, task.r_px, task.beta, task.scene,
                            rough=False, **task.arguments())
    if isinstance(fitting, GrainFit):
        return None
    ph, problem, p = fitting.photometry, fitting.problem, item.params
    keep = problem.model.fringe_frequency(p[: problem.n_basis]) <= resolved_frequency(
        problem.model.oversample)
    n = int(keep.sum())
    if n <= p.size:
        return None
    raw = fitting.raw[keep]
    pixels, light, _, _ = problem.pixels(p, jac=False)
    slope = encode_slope(pixels[keep], ph.gamma)
    r0 = encode(pixels[keep], ph.gamma) - raw
    j = problem(p)[1][: keep.size][keep] * slope[:, None]
    project = _projector(j)
    rt = project(r0)
    levels = information = None
    if problem.n_levels == 2:
        k = problem.n_basis
        level_cols = _projector(j[:, :k])(j[:, k:k + 2])
        levels, information = p[k:k + 2].copy(), level_cols.T @ level_cols
    columns = [_term_column(fitting, t, p, STEPS[t], keep, slope) for t in item.shared]
    d = project(np.column_stack(columns)) if columns else np.zeros((n, 0))
    drop = {}
    if "illumination" in item.grain_terms:
        tilt = (problem.model.uv * light[:, None])[keep] * slope[:, None]
        drop["illumination"] = _projected_drop(project(tilt), rt)
    if "residual" in item.grain_terms:  # its columns on the pixel-centre model, as above
        other = fitting.variant(ph.replace(residual=True), oversample=1)
        q = np.concatenate((p[: problem.n_basis], np.zeros(RESIDUAL_COLUMNS),
                            p[problem.n_basis:]))
        cols = other(q)[1][: keep.size][keep, problem.n_basis:problem.n_basis
                                         + RESIDUAL_COLUMNS] * slope[:, None]
        # judged away from the contacts, where a load's own misfit does not pass for it
        points = np.column_stack((np.cos(fitting.beta), np.sin(fitting.beta)))
        uv = problem.model.uv[keep]
        far = np.min(np.hypot(uv[:, None, 0] - points[None, :, 0],
                              uv[:, None, 1] - points[None, :, 1]), axis=1) > FAR_FRACTION
        drop["residual"] = (_projected_drop(_projector(j[far])(cols[far]), r0[far])
                            if far.sum() > j.shape[1] + RESIDUAL_COLUMNS else 0.0)
    return Evidence(n, float(r0 @ r0), d.T @ rt, d.T @ d, drop, levels, information)


@dataclass(frozen=True)
class Tally:
    """The frame's evidence: sums over the calibration grains that have one."""

    n: int
    rss: float
    score: np.ndarray
    curvature: np.ndarray
    drop: dict
    grains: int
    each: tuple = ()  # every calibration grain's Σ r² (None where it has no evidence)

    def lower_than(self, other: Tally) -> bool:
        """Σ r² below ``other``'s over the grains that both have evidence of."""
        both = [(a, b) for a, b in zip(self.each, other.each, strict=True)
                if a is not None and b is not None]
        return bool(both) and sum(a for a, _ in both) < sum(b for _, b in both)

    @classmethod
    def of(cls, evidence: list[Evidence | None], shared, grain_terms) -> Tally:
        """The sums; the illumination's drop adds each grain's own levels' departure from
        the frame's median levels, (l − l̄)ᵀ F (l − l̄)."""
        seen = [e for e in evidence if e is not None]
        k = len(shared)
        drop = {t: sum(e.drop[t] for e in seen) for t in grain_terms}
        own = [e for e in seen if e.levels is not None]
        if "illumination" in drop and own:
            typical = np.median([e.levels for e in own], axis=0)
            drop["illumination"] += sum(float((e.levels - typical) @ e.level_information
                                              @ (e.levels - typical)) for e in own)
        return cls(sum(e.n for e in seen), sum(e.rss for e in seen),
                   sum((e.score for e in seen), np.zeros(k)),
                   sum((e.curvature for e in seen), np.zeros((k, k))), drop, len(seen),
                   tuple(None if e is None else e.rss for e in evidence))

    def subset(self, names: list[str], shared: list[str]) -> Tally:
        """The tally of the shared terms ``names`` (a subset of the tallied ``shared``)."""
        at = [shared.index(t) for t in names]
        return Tally(self.n, self.rss, self.score[at], self.curvature[np.ix_(at, at)], {},
                     self.grains, self.each)

    def variance(self, floor: float) -> float:
        """σ̂² = Σ r²/n, at least ``floor``² (the image's quantisation noise: a noise-free
        image has no evidence below it)."""
        return max(self.rss / max(self.n, 1), floor**2)

    def penalty(self, floor: float) -> float:
        """σ̂² ln n: the BIC's price of one parameter, in Σ r² units."""
        return self.variance(floor) * np.log(max(self.n, 2))

    def passes(self, drop: float, k: int, floor: float) -> bool:
        """A drop of Σ r² with ``k`` more parameters is strong evidence: the BIC falls by
        more than :data:`STRONG_EVIDENCE`."""
        return drop > k * self.penalty(floor) + STRONG_EVIDENCE * self.variance(floor)


def shared_passes(tally: Tally, k: int, at_zero: bool, floor: float) -> bool:
    """The BIC test of shared term ``k`` (index in the tally) at its null value.

    ``at_zero``: the null is the lower bound (w = 0, a = 0, σ = 0): only a step
    upwards counts; ``floor``: see :meth:`Tally.penalty`.
    """
    score, curve = tally.score[k], tally.curvature[k, k]
    if not curve > 0 or (at_zero and score >= 0):
        return False
    return tally.passes(score * score / curve, 1, floor)


#: ``refit(model, fits)``: the calibration grains refitted under ``model`` from ``fits``;
#: ``evidence(model, fits, shared, grain_terms)``: their evidence.
Refit = Callable[[FrameModel, list], list]
Gather = Callable[..., list]


def fit_shared(refit: Refit, gather: Gather, model: FrameModel, fits: list, terms: list[str],
               r_px: float, scene: Scene, tally: Tally):
    """The shared ``terms`` fitted jointly: damped Gauss–Newton steps checked by refits.

    ``tally``: the evidence of ``terms`` at ``model``. Returns the model and the
    calibration fits under it. After :data:`GN_REJECTS` trials in a row that raise the
    misfit (the Gauss–Newton step, then a damped one) the fit stops: each trial refits
    every calibration grain, and a frame the terms do not describe must fail fast (a lab
    photo's one 437-px disk spent 28 of its 36 s in four rejected trials).
    """
    lo, hi = np.array([bounds(t, r_px) for t in terms]).T
    steps = np.array([STEPS[t] for t in terms])
    damping, rejected = 0.0, 0
    for _ in range(GN_ROUNDS):
        if rejected == GN_REJECTS:  # the linearisation does not hold here: no more refits
            break
        ph = model.photometry
        now = np.array([variable(ph, t, scene) for t in terms])
        curve = tally.curvature + damping * np.diag(np.diag(tally.curvature))
        move = -np.linalg.lstsq(curve, tally.score, rcond=None)[0]
        new = np.clip(now + move, lo, hi)
        if np.all(np.abs(new - now) < GN_SETTLED * steps):
            break
        for term, value in zip(terms, new, strict=True):
            ph = with_variable(ph, term, value)
        trial = FrameModel(model.levels, model.radius_offset, ph, model.field)
        trial_fits = refit(trial, fits)
        trial_tally = Tally.of(gather(trial, trial_fits, tuple(terms), ()), terms, ())
        if trial_tally.lower_than(tally):
            model, fits, tally, damping, rejected = trial, trial_fits, trial_tally, 0.0, 0
        else:
            damping, rejected = max(10 * damping, GN_DAMPING), rejected + 1
    return model, fits


def light_field(fits: list[GrainFit | None], xyr: np.ndarray, shape) -> LightField | None:
    """The frame's light field from calibration fits with the illumination term (None
    with fewer than two fitted; None entries are left out).

    Least squares of every grain's gain (at its centre) and gain gradient (g_x, g_y per
    radius) on a plane g0 + g_x X + g_y Y over the image, (X, Y) from its centre in
    half-diagonals; the background is the median. Each level's spread about the field
    (root mean square, for the gain with three fewer degrees of freedom) sets the
    weight of its prior, the calibration's median pixel misfit over that spread.
    """
    good = [(f, p) for f, p in zip(fits, xyr, strict=True) if f is not None
            and f.theta is not None]
    if len(good) < 2:  # two grains' gains and gradients (six numbers) fix the plane's three
        return None
    h, w = shape
    centre, scale = ((w - 1) / 2, (h - 1) / 2), 0.5 * float(np.hypot(h, w))
    x = np.array([p for _, p in good])
    gain = np.array([f.gain for f, _ in good])
    tilt = np.array([(f.gain_x, f.gain_y) for f, _ in good])
    u, v, rel = (x[:, 0] - centre[0]) / scale, (x[:, 1] - centre[1]) / scale, x[:, 2] / scale
    zero = np.zeros_like(u)
    rows = np.vstack((np.column_stack((np.ones_like(u), u, v)),
                      np.column_stack((zero, rel, zero)), np.column_stack((zero, zero, rel))))
    coef = np.linalg.lstsq(rows, np.concatenate((gain, tilt[:, 0], tilt[:, 1])), rcond=None)[0]
    background = float(np.median([f.background for f, _ in good]))
    noise = float(np.median([f.misfit * f.gain for f, _ in good]))
    floor = MIN_SPREAD * float(np.median(gain))
    fit_gain = rows[: len(good)] @ coef
    spread_gain = np.sqrt(np.sum((gain - fit_gain) ** 2) / max(len(good) - 3, 1))
    spread_bg = np.sqrt(np.mean((np.array([f.background for f, _ in good]) - background) ** 2))
    fit_tilt = np.column_stack((coef[1] * rel, coef[2] * rel))
    spread_tilt = np.sqrt(np.mean((tilt - fit_tilt) ** 2))
    weight = [noise / max(s, floor) for s in (spread_gain, spread_bg, spread_tilt, spread_tilt)]
    return LightField(centre, scale, tuple(float(c) for c in coef), background,
                      tuple(float(wt) for wt in weight))


def residual_weight(fits: list[GrainFit]) -> float:
    """Weight (residual units per N/m) of the rows that pull a grain's residual coefficients
    to 0: the calibration's median pixel misfit over the coefficients' root mean square."""
    good = [f for f in fits if f.params is not None]
    if not good:
        return 0.0
    coef = np.concatenate([f.params[f.theta.size:f.theta.size + RESIDUAL_COLUMNS]
                           for f in good])
    spread = float(np.sqrt(np.mean(coef * coef)))
    noise = float(np.median([f.misfit * f.gain for f in good]))
    return noise / spread if spread > 0 else 0.0


def select_terms(refit: Refit, gather: Gather, model: FrameModel, fits: list,
                 switches: dict[str, str], r_px: float, scene: Scene, floor: float,
                 null: Photometry):
    """The frame's model terms, switched on and fitted on the calibration grains.

    Parameters
    ----------
    refit, gather : callable
        See :data:`Refit` and :data:`Gather`.
    model : FrameModel
        The model so far (null terms; a given γ).
    fits : list of GrainFit
        The calibration grains' fits under it.
    switches : dict
        Term → "auto", "on" or "off" (:data:`SHARED_TERMS` and :data:`GRAIN_TERMS`).
    r_px : float
        The calibration grains' median radius (px): bounds of blur and contact width.
    scene : Scene
        The scene's blur is the blur's null value.
    floor : float
        The image's quantisation noise (fractions of full scale), see :meth:`Tally.penalty`.
    null : Photometry
        Every term off (the response at the scene's γ, else 1); ``model`` may start
        elsewhere (the sRGB response).

    Returns
    -------
    model : FrameModel
        With the terms' values and ``photometry.terms`` naming those switched on.
    fits : list of GrainFit
        The calibration fits under it.
    """
    start = model.photometry
    null = {t: variable(null, t, scene) for t in SHARED_TERMS}
    fitted: list[str] = [t for t in SHARED_TERMS if variable(start, t, scene) != null[t]]
    grain_on: list[str] = []
    for _ in range(SELECTION_ROUNDS):
        shared = [t for t in SHARED_TERMS if switches[t] != "off" and t not in fitted]
        per_grain = [t for t in GRAIN_TERMS if switches[t] != "off" and t not in grain_on]
        tally = Tally.of(gather(model, fits, tuple(shared), tuple(per_grain)), shared, per_grain)
        new = [t for k, t in enumerate(shared) if switches[t] == "on"
               or shared_passes(tally, k, null[t] == 0, floor)]
        new_grain = [t for t in per_grain if switches[t] == "on"
                     or tally.passes(tally.drop[t], GRAIN_TERMS[t] * tally.grains, floor)]
        if not new and not new_grain:
            break
        if new_grain:  # per-grain terms on, then every shared term refitted under them
            grain_on += new_grain
            model = FrameModel(model.levels, model.radius_offset,
                               model.photometry.replace(**dict.fromkeys(new_grain, True)),
                               model.field)
            fits = refit(model, fits)
        fitted += new
        if fitted:
            first = tally.subset(new, shared) if fitted == new and not new_grain else Tally.of(
                gather(model, fits, tuple(fitted), ()), fitted, ())
            model, fits = fit_shared(refit, gather, model, fits, fitted, r_px, scene, first)
    if fitted:  # a shared term whose value the evidence does not tell from its null, or
        # that ran to the end of its physical range (the model is wrong, not the term): null
        tally = Tally.of(gather(model, fits, tuple(fitted), ()), fitted, ())
        ph = model.photometry
        for k, term in enumerate(fitted):
            value = variable(ph, term, scene)
            lo, hi = bounds(term, r_px)
            moved = value - null[term]
            if not tally.passes(moved * moved * tally.curvature[k, k], 1, floor) or value >= hi or (
                    term == "response" and value <= lo):
                ph = with_variable(ph, term, null[term])
        if ph != model.photometry:
            model = FrameModel(model.levels, model.radius_offset, ph, model.field)
            fits = refit(model, fits)
    ph = model.photometry
    on = [t for t in SHARED_TERMS if variable(ph, t, scene) != null[t]]
    on += [t for t in GRAIN_TERMS if getattr(ph, t)]
    terms = tuple(t for t in TERMS if t in on)
    return FrameModel(model.levels, model.radius_offset, ph.replace(terms=terms),
                      model.field), fits
