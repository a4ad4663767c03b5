"""One frame's contact forces: calibration, the per-grain fits, then the network.

:func:`solve_frame` runs named steps: :func:`_calibrate` (levels and radius offset on
the grains with the most fringes, :mod:`photoforce.solve.calibrate`), :func:`_main_pass`
(every grain), :func:`_limit_refits` (the poor-fit limit lowered to the frame's noise,
grains above it refitted with the rescue), :func:`_network_rounds` (poor fits restarted
from their neighbours' reconciled forces), the fits their neighbours contradict flagged
(:func:`photoforce.solve.agreement.flag_contested`), then the radius offset applied to
the output radii and the tables assembled (:mod:`photoforce.solve.assemble`, reciprocity by
:func:`photoforce.solve.network.reconcile`). Grains run through one
:class:`~photoforce.executor.Executor` (serial, processes, dask) with identical results.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from photoforce import photoelastic as pe
from photoforce.config import Scene
from photoforce.contacts import background_noise
from photoforce.executor import Executor, make_executor
from photoforce.solve.agreement import flag_contested
from photoforce.solve.assemble import frame_tables
from photoforce.solve.calibrate import (
    LEAK_SIGMAS,
    MIN_RADIUS_GRAINS,
    RADIUS_REFIT_FTOL,
    RADIUS_REFIT_ITER,
    calibrate_levels,
    calibration_count,
    calibration_order,
    first_limit,
    fit_radius_offset,
    gap_level,
    level_noise,
    mark_poor,
    misfit_cap,
    misfit_limit,
    noise_misfit,
)
from photoforce.solve.grain import RESCUE_GAIN
from photoforce.solve.job import FrameJob, FrameModel
from photoforce.solve.model import quantisation_noise, saturated_pixels
from photoforce.solve.network import reconcile
from photoforce.solve.options import SolveOptions, solve_options
from photoforce.solve.photometry import DARK_FLOOR, MAX_LEAK, TERMS, Photometry, linearise
from photoforce.solve.result import GrainFit
from photoforce.solve.terms import (
    GRAIN_TERMS,
    SHARED_TERMS,
    SRGB_GAMMA,
    EvidenceItem,
    grain_evidence,
    light_field,
    residual_weight,
    select_terms,
)
from photoforce.tables import check_contacts, check_grains

RESPONSE_QUANTILE = 25  # % of the calibration grains: responses compared on their best fits
RESOLVE_ROUNDS = 3  # unresolved calibration grains replaced by the next by G² this often …
MAX_RESOLVE_ROUNDS = 12  # … and on, while fewer than MIN_RADIUS_GRAINS are trusted (a stiff
# frame's next grains by G² are stiff too: an 8-fringe frame kept two, fitted no radius offset)
RESCUE_PROBES = 3  # poor calibration fits whose rescue decides whether the frame rescues: on a
# noise-free 24-disk frame the one probe (the most fringes) could not be rescued, the frame
# ran without the rescue, and a grain that it fits exactly was refused (3 of 38 contacts)


@dataclass(frozen=True)
class _Calibration:
    """What the calibration hands to the passes after it.

    ``model``: the frame's levels, radius offset, model terms and light field;
    ``seeds``: {position: (f_n, f_t)} of the solved calibration grains; ``limit``: the
    first poor-fit limit (× gain), from their noise; ``rescue``: False when the rescue
    of a calibration grain found nothing better (a frame whose fits cannot reach their
    limit fails fast: no rescue in the later passes); ``sigma``: the image's pixel noise
    between the grains (fractions of full scale) that the limits allow for.
    """

    model: FrameModel
    seeds: dict
    limit: float
    rescue: bool = True
    sigma: float = 0.0

    def noise(self, fits: list[GrainFit]) -> float:
        """The image noise as a misfit (× gain) of ``fits`` under the frame's model
        (:func:`~photoforce.solve.calibrate.noise_misfit`)."""
        return noise_misfit(fits, self.sigma, self.model.photometry.gamma)


def _first_photometry(opts: SolveOptions) -> Photometry:
    """The model before any term is fitted: a γ given by the scene, the rest at null."""
    return Photometry(gamma=opts.gamma if opts.gamma is not None else 1.0)


def _switches(opts: SolveOptions) -> dict[str, str]:
    """Each term's switch; a γ given by the scene switches the response fit off."""
    out = {t: getattr(opts, t) for t in (*SHARED_TERMS, *GRAIN_TERMS)}
    if opts.gamma is not None:
        out["response"] = "off"
    return out


@dataclass
class _Calibrator:
    """Fits and evidence of the frame's calibration grains (positions ``order``).

    ``quick``: their options (no rescue); ``refit_opts``: short refits from known
    forces; ``sigma``: the image's pixel noise (fractions of full scale); ``trusted``:
    which of them the model terms are judged on (None: all fitted); ``rescued``: see
    :meth:`fit`.
    """

    job: FrameJob
    order: np.ndarray
    quick: SolveOptions
    refit_opts: SolveOptions
    sigma: float = 0.0
    trusted: list[bool] | None = None
    rescued: bool | None = None

    def noise(self, model: FrameModel, fits: list[GrainFit]) -> float:
        """The image noise as a misfit (× gain) of ``fits`` made under ``model``
        (:func:`~photoforce.solve.calibrate.noise_misfit`)."""
        return noise_misfit(fits, self.sigma, model.photometry.gamma)

    def fit(self, model: FrameModel, rescue: SolveOptions) -> list[GrainFit]:
        """The calibration grains fitted from their own starts under ``model``; where their
        median misfit is above ``rescue.misfit`` beyond the image's noise
        (:func:`~photoforce.solve.calibrate.misfit_cap`: a frame the model describes
        badly: its calibration must not rest on wrong branches), those above it are
        fitted again with ``rescue``'s rescue.

        The first :data:`RESCUE_PROBES` of them (the most fringes) are the probes: only if
        the rescue lowers the cost of one of them by
        :data:`~photoforce.solve.grain.RESCUE_GAIN` are the others rescued. ``rescued``
        records the probes' outcome (None: no rescue was tried), so that a frame whose
        fits cannot reach their limit fails fast.
        """
        fits = self.job.fit(self.job.tasks(self.order, model, self.quick))
        seen = [f.misfit for f in fits if f.theta is not None]
        top, poor = self._poor(model, fits, rescue)
        if not (poor and rescue.rescue_rounds and np.median(seen) > top):
            return fits
        for batch in (poor[:RESCUE_PROBES], poor[RESCUE_PROBES:]):
            again = self.job.fit(self.job.tasks(self.order[batch], model, rescue))
            better = [new.cost < (1.0 - RESCUE_GAIN) * fits[k].cost
                      for k, new in zip(batch, again, strict=True)]
            for k, new, ok in zip(batch, again, better, strict=True):
                fits[k] = new if ok else fits[k]
            if self.rescued is None:
                self.rescued = any(better)
            if not self.rescued:
                break
        return fits

    def _poor(self, model: FrameModel, fits: list[GrainFit],
              rescue: SolveOptions) -> tuple[float, list[int]]:
        """The limit ``rescue.misfit`` beyond the image's noise, and the positions of the
        fits above it (most fringes first)."""
        top = misfit_cap(rescue.misfit, self.noise(model, fits))
        return top, [k for k, f in enumerate(fits) if f.theta is not None and f.misfit > top]

    def reprobe(self, model: FrameModel, fits: list[GrainFit], rescue: SolveOptions) -> bool:
        """The probes' verdict again under the frame's calibrated ``model`` (``fits``: the
        calibration fits under its terms): True if the rescue lowers the pixel misfit of one
        of the first :data:`RESCUE_PROBES` poor fits by
        :data:`~photoforce.solve.grain.RESCUE_GAIN`, or none is poor.

        The first probes ran under the first model (no terms): on a frame its terms then
        describe (leak, bandwidth, illumination of the peer race's mismatch frames) no
        rescue could succeed there, and the frame ran without it, refusing a grain that the
        rescue fits exactly under the frame's terms (misfit 0.55 → 0.016).
        """
        poor = self._poor(model, fits, rescue)[1][:RESCUE_PROBES]
        if not poor:
            return True
        again = self.job.fit(self.job.tasks(self.order[poor], model, rescue))
        return any(new.theta is not None and new.misfit < (1.0 - RESCUE_GAIN) * fits[k].misfit
                   for k, new in zip(poor, again, strict=True))

    def resolved(self, model: FrameModel, fits: list[GrainFit],
                 spares: np.ndarray) -> list[GrainFit]:
        """The calibration without grains whose fits are missing, poor or ``unresolved``.

        Fringes finer than the pixels on most of a disk (the most-fringed grains of a
        stiff frame) are fitted about as well by a branch a few fringes off: such a fit
        tells nothing of the levels, the radius offset or the model terms. Each is
        replaced by the next grain by G² from ``spares`` (positions after the calibration
        grains, best first), up to :data:`RESOLVE_ROUNDS` times, and on up to
        :data:`MAX_RESOLVE_ROUNDS` while fewer than
        :data:`~photoforce.solve.calibrate.MIN_RADIUS_GRAINS` are trusted (fewer fit no
        radius offset: on an 8-fringe frictional frame two were left, the offset stayed 0
        against the detector's 0.29 px, and the forces' median error was 0.9 %, 0.2 % with
        it); so is a poor or missing fit. Those still untrusted
        are then left out, unless none fits: then the first choice stays (a frame the
        model does not describe is calibrated as before, and its fits say so).
        """
        order, mixed = self.order.copy(), list(fits)
        for rounds in range(MAX_RESOLVE_ROUNDS):
            bad = [k for k, f in enumerate(mixed) if _untrusted(f)]
            if rounds >= RESOLVE_ROUNDS and len(mixed) - len(bad) >= MIN_RADIUS_GRAINS:
                break
            take, spares = spares[:len(bad)], spares[len(bad):]
            if not len(take):
                break
            again = self.job.fit(self.job.tasks(take, model, self.quick))
            for k, position, new in zip(bad, take, again, strict=False):
                order[k], mixed[k] = position, new
        keep = [k for k, f in enumerate(mixed) if not _untrusted(f)]
        if not keep:  # no grain fits under this model: the first choice stays
            return fits
        self.order = order[keep]
        return [mixed[k] for k in keep]

    def refit(self, model: FrameModel, fits: list[GrainFit]) -> list[GrainFit]:
        """The calibration grains refitted under ``model`` from the forces of ``fits``."""
        starts = {k: (f.f_n, f.f_t) for k, f in zip(self.order, fits, strict=True)
                  if f.theta is not None}
        return self.job.fit(self.job.tasks(self.order, model, self.refit_opts, starts))

    def gather(self, model: FrameModel, fits, shared=(), grain_terms=()) -> list:
        """Each calibration grain's evidence (:func:`~photoforce.solve.terms.grain_evidence`),
        None for the untrusted or unfitted."""
        use = self.trusted or [True] * len(fits)
        tasks = self.job.tasks(self.order, model, self.quick)
        items = [EvidenceItem(t, f.params, shared, grain_terms) if ok and f.params is not None
                 else None for t, f, ok in zip(tasks, fits, use, strict=True)]
        found = iter(self.job.runner.map(grain_evidence, [i for i in items if i is not None]))
        return [None if i is None else next(found) for i in items]

    def typical_misfit(self, model: FrameModel, fits) -> float:
        """Lower quartile (:data:`RESPONSE_QUANTILE`) over the calibration grains of the
        Box–Cox-normalised misfit per pixel (unfitted grains count as infinite): compares
        fits under different responses.

        Not the median: a wrong fringe branch is one grain's failure to start, a wrong
        response misfits every grain, so responses are compared on the grains each fits
        best (on a linear 8-bit frame whose calibration grains were half on wrong
        branches, the median preferred the sRGB response, whose best grain missed 50×
        more than the linear response's five good ones).
        """
        seen = [np.inf if e is None else e.rss / e.n for e in self.gather(model, fits)]
        return float(np.percentile(seen, RESPONSE_QUANTILE, method="lower"))


def _calibrate(job: FrameJob, opts: SolveOptions, levels, count: int,
               bit_depth: int | None, sigma: float) -> _Calibration:
    """Model terms, levels and radius offset fitted on the ``count`` grains with the most
    fringes (:mod:`photoforce.solve.terms`, :mod:`photoforce.solve.calibrate`).

    Calibration fits that miss by more than ``misfit`` are fitted again with the rescue.
    Where the first fits (γ = 1, or the scene's γ) miss by more than ``misfit_max``, the
    sRGB response (:data:`~photoforce.solve.terms.SRGB_GAMMA`) is tried as the
    response's start. Every limit here is on the model error beyond the image's pixel
    noise ``sigma`` (fractions of full scale,
    :func:`~photoforce.solve.calibrate.misfit_cap`). Skipped (``levels`` kept, no
    offset, no terms, limit ``misfit`` beyond the noise) when the levels are given and
    neither a radius offset nor a model term is asked for.
    """
    model = FrameModel(levels, 0.0, _first_photometry(opts))
    switches = _switches(opts)
    if levels is not None and not opts.radius_range > 0 and not any(
            v == "on" for v in switches.values()):
        noise = level_noise(sigma, *levels, model.photometry.gamma)
        return _Calibration(model, {}, misfit_cap(opts.misfit, noise), sigma=sigma)
    # Calibration only needs the grains that fit at once: no rescue here.
    quick = dataclasses.replace(opts, rescue_rounds=0)
    ranked = calibration_order(job.image, job.grains, None)
    cal = _Calibrator(job, ranked[:calibration_count(len(job.grains), count)], quick,
                      dataclasses.replace(quick, max_iter=RADIUS_REFIT_ITER,
                                          ftol=RADIUS_REFIT_FTOL), sigma)
    fits = cal.resolved(model, cal.fit(model, opts), ranked[len(cal.order):])
    seen = [f.misfit for f in fits if f.theta is not None]
    if switches["response"] != "off" and (not seen or np.median(seen) > misfit_cap(
            opts.misfit_max, cal.noise(model, fits))):
        srgb = FrameModel(levels, 0.0, model.photometry.replace(gamma=SRGB_GAMMA))
        srgb_fits = cal.fit(srgb, quick)  # which response to start from: no rescue needed
        if cal.typical_misfit(srgb, srgb_fits) < cal.typical_misfit(model, fits):
            model, fits = srgb, srgb_fits
    if opts.radius_range > 0:
        def fit_at(delta, which, options, starts=None):
            moved = FrameModel(levels, delta, model.photometry)
            return job.fit(job.tasks(which, moved, options, starts))

        offset, fits = fit_radius_offset(fit_at, cal.order, fits, quick, cal.noise(model, fits))
        model = FrameModel(levels, offset, model.photometry)
    r_px = float(np.median(job.grains["r_px"].to_numpy(float)[cal.order])) + model.radius_offset
    cal.trusted = _trusted(fits, opts)
    model, fits = select_terms(cal.refit, cal.gather, model, fits, switches, r_px, job.scene,
                               quantisation_noise(bit_depth), _first_photometry(opts))
    model = _with_priors(job, model, cal.order, fits, levels, _trusted(fits, opts), opts.leak,
                         quantisation_noise(bit_depth))
    if cal.rescued is False and model.photometry.terms and opts.rescue_rounds:
        cal.rescued = cal.reprobe(model, fits, opts)
    seeds = {k: (f.f_n, f.f_t) for k, f in zip(cal.order, fits, strict=True) if f.solved}
    # their noise: a first poor-fit limit; rescues that all failed here: none in the frame
    return _Calibration(model, seeds, first_limit(fits, opts, cal.noise(model, fits)),
                        cal.rescued is not False, sigma)


def _untrusted(fit: GrainFit) -> bool:
    """A calibration fit that must not calibrate the frame: none, unresolved or poor."""
    return fit.theta is None or "unresolved" in fit.flag or "poor_fit" in fit.flag


def _trusted(fits: list[GrainFit], opts: SolveOptions) -> list[bool]:
    """The calibration fits that the model terms are judged on: fitted, and within
    ``misfit_noise`` × their median misfit (a wrong fringe branch says nothing of the
    camera)."""
    seen = [f.misfit for f in fits if f.theta is not None]
    if not seen:
        return [False] * len(fits)
    top = opts.misfit_noise * float(np.median(seen))
    return [f.theta is not None and f.misfit <= top for f in fits]


def _with_priors(job: FrameJob, model: FrameModel, order, fits, levels,
                 trusted: list[bool], switch: str, floor: float) -> FrameModel:
    """The model with the frame's levels (``levels`` as given, else from the ``trusted``
    calibration fits, with the leak, ``switch`` and ``floor``: :func:`_with_leak`), and
    the priors of the per-grain terms."""
    ph = model.photometry
    field = None
    if ph.illumination:
        xyr = job.grains[["x_px", "y_px", "r_px"]].to_numpy(float)[order]
        field = light_field([f if ok else None for f, ok in zip(fits, trusted, strict=True)],
                            xyr, job.image.shape)
        if field is None:  # too few calibration grains for a field: levels per grain, free
            ph = ph.replace(illumination=False, terms=tuple(t for t in ph.terms
                                                             if t != "illumination"))
    if ph.residual:
        ph = ph.replace(residual_weight=residual_weight(
            [f for f, ok in zip(fits, trusted, strict=True) if ok]))
    if levels is not None:
        return FrameModel(levels, model.radius_offset, ph, field)
    found = calibrate_levels([f if ok else None for f, ok in zip(fits, trusted, strict=True)])
    return _with_leak(job, FrameModel(found, model.radius_offset, ph, field), order, switch,
                      floor)


def _with_leak(job: FrameJob, model: FrameModel, order, switch: str,
               floor: float) -> FrameModel:
    """The model with the dark field's leak ℓ, where the disks' fitted floor (the frame's
    background) stands above the gaps beside the calibration grains by more than
    :data:`~photoforce.solve.calibrate.LEAK_SIGMAS` pixel noises ("auto"; "on": any
    floor above them).

    The levels become the camera's: background = the gaps' level b_g, gain = g + (b − b_g),
    ℓ = (b − b_g) / gain, so that inside a disk b_g + gain (ℓ + (1 − ℓ) S) = b + g S
    as fitted, and only the light blurred across the rim changes. Frame-wide levels of
    a dark field only: per-grain levels (illumination) and a bright field, whose
    modulation alone the leak lowers, absorb it. ``floor``: the image's quantisation
    noise, the least pixel noise there is (the gaps of an 8-bit dark field can hold one
    count alone: a spread of 0).
    """
    ph = model.photometry
    if switch == "off" or model.levels is None or ph.illumination or pe.outside_light(
            job.scene.polariscope):
        return model
    gap = gap_level(job.image, job.grains, order)
    if gap is None:
        return model
    level = float(linearise(gap[0], ph.gamma))
    noise = max(gap[1], floor) * ph.gamma * max(gap[0], DARK_FLOOR) ** (ph.gamma - 1.0)
    gain, background = model.levels
    lift = background - level
    if not lift > (LEAK_SIGMAS * noise if switch == "auto" else 0.0):
        return model
    leak = min(lift / (gain + lift), MAX_LEAK)
    terms = tuple(t for t in TERMS if t in ph.terms or t == "leak")
    return FrameModel((gain + lift, level), model.radius_offset,
                      ph.replace(leak=leak, terms=terms), model.field)


def _main_pass(job: FrameJob, cal: _Calibration, opts: SolveOptions,
               progress: Callable[[int, int], None] | None) -> list[GrainFit]:
    """Every grain under the calibration's model and limit; calibration grains from
    their fits. ``progress(done, total)`` as grains finish."""
    tasks = job.tasks(range(len(job.grains)), cal.model,
                      dataclasses.replace(opts, misfit=cal.limit), cal.seeds)
    done = [0]

    def advance(n):
        done[0] += n
        progress(done[0], len(tasks))

    return job.fit(tasks, progress=advance if progress else None)


def _limit_refits(job: FrameJob, fits: list[GrainFit], cal: _Calibration,
                  opts: SolveOptions) -> tuple[list[GrainFit], SolveOptions]:
    """The poor-fit limit lowered to the frame's noise; fits between it and the first
    limit refitted (with the rescue), those above it flagged.

    A misfit well above the frame's own noise is a wrong fringe branch. Returns the
    fits and the options with the limit as ``misfit`` (the first limit if not lowered).
    """
    limit = misfit_limit(fits, opts, cal.noise(fits))
    if not limit < cal.limit:
        return fits, dataclasses.replace(opts, misfit=cal.limit)
    opts = dataclasses.replace(opts, misfit=limit)
    high = [k for k, f in enumerate(fits) if f.theta is not None
            and limit < f.misfit <= cal.limit]
    refits = job.fit(job.tasks(high, cal.model, opts))
    fits = list(fits)
    for k, new in zip(high, refits, strict=True):
        fits[k] = new if new.cost < fits[k].cost else fits[k]
    return [mark_poor(f) if f.theta is not None and f.misfit > limit else f
            for f in fits], opts


def _network_rounds(job: FrameJob, fits: list[GrainFit], cal: _Calibration,
                    opts: SolveOptions) -> list[GrainFit]:
    """Up to ``opts.network_rounds`` rounds: poor fits restarted from their neighbours'
    reconciled forces (unknown ones at the median of the known), a refit kept if better.

    Ends early when no fit is poor or a round solved none of them: a fit that cannot
    reach the limit is not retried.
    """
    fits = list(fits)
    scene = job.scene
    for _ in range(opts.network_rounds):
        poor = [k for k, f in enumerate(fits) if f.theta is not None and not f.solved]
        if not poor:
            break
        f_n, f_t, *_ = reconcile(fits, job.rows, job.contacts, scene.frictionless,
                                 scene.friction, errors=False)
        starts = {}
        for k in poor:
            rr = job.rows[k]
            known = np.isfinite(f_n[rr])
            if known.any():  # else nothing from the network: the grain's own start
                typical = np.median(f_n[rr][known])
                starts[k] = (np.where(known, f_n[rr], typical), np.where(known, f_t[rr], 0.0))
        retry = job.fit(job.tasks(list(starts), cal.model, opts, starts))
        solved = False
        for k, new in zip(starts, retry, strict=True):
            if new.cost < fits[k].cost:
                fits[k] = new
                solved |= new.solved
        if not solved:
            break
    return fits


def _offset_radii(grains: pd.DataFrame, offset: float, scene: Scene) -> pd.DataFrame:
    """The grains with the radius offset (px) added to ``r_px`` (and ``r``, m), and recorded."""
    if offset:
        grains = grains.assign(r_px=grains["r_px"] + offset)
        if "r" in grains.columns:
            grains["r"] = grains["r"] + offset * scene.meters_per_pixel
    return grains.assign(radius_offset_px=offset)


def _with_unfitted(fitted: pd.DataFrame, invalid: pd.DataFrame) -> pd.DataFrame:
    """The fitted contact rows and the invalid candidates (NaN forces, a flag), by grain."""
    rest = invalid.assign(f_n=np.nan, f_t=np.nan, f_n_err=np.nan, f_t_err=np.nan,
                          sides=0, f_n_fit=np.nan, f_t_fit=np.nan, solved=False,
                          flag="not a contact (valid=False): not fitted")
    out = pd.concat([fitted, rest]).sort_values(["i", "contact_id"], kind="stable")
    return out.reset_index(drop=True)


def solve_frame(
    fringe_image: np.ndarray,
    grains: pd.DataFrame,
    contacts: pd.DataFrame,
    scene: Scene,
    *,
    executor: Executor | str | None = None,
    saturated: np.ndarray | None = None,
    bit_depth: int | None = None,
    options: SolveOptions | str | None = None,
    gain: float | None = None,
    background: float | None = None,
    calibration_grains: int = 12,
    keep_model: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Contact forces of one frame: per-grain fits, then reciprocity over the network.

    Long only for its documentation: the work is in the named steps of this module.

    Parameters
    ----------
    fringe_image : numpy.ndarray
        Float, fractions of full scale.
    grains : pandas.DataFrame
        id, x_px, y_px, r_px (+ x, y, r; optional ``edge``).
    contacts : pandas.DataFrame
        Directed rows (contact_id, i, j / WALL, wall, beta); rows with ``valid`` False
        are returned unfitted, NaN, with a flag.
    executor : Executor or str, optional
        Runs the grains (:func:`photoforce.executor.make_executor`; default serial).
    saturated : numpy.ndarray, optional
        Bool mask of clipped pixels (as read, e.g. ``Frame.saturated``).
    bit_depth : int, optional
        Without ``saturated``: the camera's bits per pixel; pixels within half a count
        of full scale are clipped (None: the 8-bit rule, ≥ 1 − 0.5/255).
    options : SolveOptions or str, optional
        Default: the scene's preset and ``radius_fit_px``.
    gain, background : float, optional
        Calibrated camera levels (fractions of full scale). When absent they are fitted
        on the ``calibration_grains`` (at most an eighth of the frame, at least 4)
        grains with the most fringes (largest G²) and their medians used for all.
    calibration_grains : int
        See ``gain``. On the same grains, unless the options' ``radius_range`` is 0,
        one radius offset for all disks is fitted to the fringe image
        (:func:`photoforce.solve.calibrate.fit_radius_offset`); the output's r_px (and
        r) include it. Then every grain is fitted; the poor-fit limit becomes
        ``misfit_noise`` × the frame's median misfit (not below ``misfit_floor``, not
        above ``misfit_max`` beyond the image's pixel noise between the grains,
        :func:`photoforce.solve.calibrate.misfit_cap`), grains above it are refitted
        with the rescue, and poor fits restart from their neighbours' reconciled forces
        (``network_rounds``).
    keep_model : bool
        Keep each grain's fitted model patch (:attr:`GrainFit.model`, in the image's
        encoding) in ``grains_out.attrs["model_patches"]``: {id: (window, patch)}.
    progress : callable, optional
        ``progress(done, total)`` as grains finish their main-pass fit (a progress
        bar's hook: ``done`` of ``total = len(grains)``).

    Returns
    -------
    grains_out : pandas.DataFrame
        Columns added: solved, flag ("" or comma-separated reasons: no_contacts,
        one_contact, edge, saturated, too_few_pixels — unsolvable; poor_fit — the fit
        does not reproduce the image (RMS residual above ``misfit``·gain, a wrong fringe
        branch; with ``unresolved``, ``unbalanced``, ``disagrees`` …, see
        :mod:`photoforce.tables`): its forces are kept in f_n_fit but not used; not_converged,
        ill_conditioned — solved, use with care), residual (RMS, full-scale
        fractions), converged, cond, n_contacts, n_pixels, i0 and background (levels
        used), net_force (|ΣF| / Σ f_n after reconciliation), radius_offset_px (the
        fitted offset, px; 0 when not fitted).
    contacts_out : pandas.DataFrame
        Columns added: f_n, f_t (N; both rows of a contact equal), f_n_err, f_t_err
        (standard errors, N), f_n_fit, f_t_fit (grain i's own fit), sides (grain fits
        that entered: 0–2), solved, flag ("" or why there is no force). Frictionless
        scenes: f_t ≡ 0 by assumption.
    """
    check_grains(grains, "solve_frame grains")
    check_contacts(contacts, grains, "solve_frame contacts", forces=False)
    if "valid" in contacts.columns and not contacts["valid"].all():
        keep = contacts["valid"].to_numpy(dtype=bool)
        g_out, c_out = solve_frame(fringe_image, grains, contacts[keep], scene,
                                   executor=executor, saturated=saturated, bit_depth=bit_depth,
                                   options=options, gain=gain, background=background,
                                   calibration_grains=calibration_grains,
                                   keep_model=keep_model, progress=progress)
        return g_out, _with_unfitted(c_out, contacts[~keep])
    opts = solve_options(scene if options is None else options)
    image = np.asarray(fringe_image, dtype=float)
    sat = saturated_pixels(image, saturated, bit_depth)
    contacts = contacts.reset_index(drop=True)
    own = not isinstance(executor, Executor)
    runner = make_executor(executor)
    try:
        levels = None if gain is None or background is None else (gain, background)
        sigma = background_noise(image, grains["x_px"], grains["y_px"], grains["r_px"],
                                 floor=quantisation_noise(bit_depth), censored=True)
        job = FrameJob.of(image, sat, grains, contacts, scene, keep_model, runner, sigma)
        cal = _calibrate(job, opts, levels, calibration_grains, bit_depth, sigma)
        if not cal.rescue:
            opts = dataclasses.replace(opts, rescue_rounds=0)
        fits = _main_pass(job, cal, opts, progress)
        fits, opts = _limit_refits(job, fits, cal, opts)
        fits = _network_rounds(job, fits, cal, opts)
        fits = flag_contested(fits, job.rows, job.contacts, job.grains["id"], opts)
    finally:
        if own:
            runner.close()
    return frame_tables(fits, _offset_radii(grains, cal.model.radius_offset, scene), contacts,
                        job.rows, scene, cal.model)
