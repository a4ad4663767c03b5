"""Per-frame calibration of the solve: levels, the radius offset and the poor-fit limit.

A frame is calibrated on the grains with the most fringes (largest G²), where gain
and force are not degenerate: their median levels serve every grain, one radius
offset for all disks is fitted to the fringe image (a detector's radius bias moves
the contact points), and the poor-fit limit follows the frame's own noise: the fits'
typical misfit, and the image's pixel noise measured between the grains
(:func:`noise_misfit`), which no fit can go below (:func:`misfit_cap`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pandas as pd

from photoforce.solve.model import grain_window
from photoforce.solve.options import SolveOptions
from photoforce.solve.photometry import encode_slope
from photoforce.solve.result import GrainFit

CALIBRATION_SHARE = 8  # at most 1/8 of a frame's grains calibrate it: most are fitted at its levels
MIN_CALIBRATION_GRAINS = 4  # but at least four: their medians must not rest on one grain
G2_INNER_FRACTION = 0.7  # grains ranked by G² on the inner 0.7 r: the rim's shading left out
MIN_RADIUS_GRAINS = 3  # fewer well-fitted calibration grains: no radius offset is fitted
RADIUS_MISFIT_SLACK = 2.0  # a radius bias alone can lift a misfit past `misfit`: accept twice that
NOISE_SPREAD = 3.0  # × √(2/n): a right fit's noise-only misfit² may exceed the noise² by 3 σ
RADIUS_GRID = (-1.0, -0.5, 0.0, 0.5, 1.0)  # first offsets tried (× radius_range)
RADIUS_EXTEND = (0.5, 1.0)  # steps past the grid's end (× radius_range) when its lowest is there
RADIUS_EXTENSIONS = 2  # at most this many such extensions
RADIUS_FINE_WIDTH = 0.25  # the refinement's grid is a quarter as wide ...
RADIUS_FINE = (-0.5, 0.0, 0.5)  # ... at these offsets about the first vertex (× width × range)
RADIUS_REFIT_ITER = 10  # LM iterations of a refit at one offset: only the misfit's change matters
RADIUS_REFIT_FTOL = 1e-5  # and their tolerance, looser than a full fit's
GAP_BAND_PX = (2.0, 6.0)  # the gaps are read this far outside the calibration grains' rims ...
GAP_CLEAR_PX = 1.0  # ... and at least this far from every disk
LEAK_SIGMAS = 2.0  # a disk floor brighter than the gaps by this many pixel noises is a leak
MAD_SIGMA = 1.4826  # median absolute deviation → standard deviation of a normal

#: ``fit_at(delta, which, options, starts=None)``: the fits of the grains at positions
#: ``which`` with every radius offset by ``delta`` (px), from ``starts[k]`` when given.
FitAt = Callable[..., list[GrainFit]]


def grain_g2(image: np.ndarray, x_px: float, y_px: float, r_px: float) -> float:
    """Mean squared gradient ((full scale / px)²) over a grain's inner disk (ranks grains)."""
    (r0, r1, c0, c1), _ = grain_window(x_px, y_px, G2_INNER_FRACTION * r_px, 0, image.shape)
    patch = image[r0:r1, c0:c1]
    if patch.shape[0] < 3 or patch.shape[1] < 3:  # too small for a central difference inside
        return 0.0
    gy, gx = np.gradient(patch)
    return float(np.mean(gx**2 + gy**2))


def calibration_order(image: np.ndarray, grains: pd.DataFrame,
                      count: int | None) -> np.ndarray:
    """Positions of the calibration grains: most fringes (largest G²) first.

    Parameters
    ----------
    image : numpy.ndarray
        Fringe image (fractions of full scale).
    grains : pandas.DataFrame
        ``x_px``, ``y_px``, ``r_px``.
    count : int or None
        Wanted (:func:`calibration_count`). None: every grain, ranked (the calibration
        grains first, then the spares that replace those whose fits are untrusted).

    Returns
    -------
    numpy.ndarray
        Row positions in ``grains``.
    """
    g2 = np.array([grain_g2(image, row.x_px, row.y_px, row.r_px) for row in grains.itertuples()])
    ranked = np.argsort(-g2)
    return ranked if count is None else ranked[:calibration_count(len(grains), count)]


def calibration_count(n_grains: int, count: int) -> int:
    """How many grains calibrate a frame of ``n_grains``: ``count``, at most an eighth of
    the grains (:data:`CALIBRATION_SHARE`), at least :data:`MIN_CALIBRATION_GRAINS`."""
    return min(count, max(MIN_CALIBRATION_GRAINS, n_grains // CALIBRATION_SHARE))


def calibrate_levels(fits: list[GrainFit | None]) -> tuple[float, float] | None:
    """Frame (gain, background): medians over converged fits with fitted levels (None
    entries left out), or None."""
    good = [f for f in fits if f is not None and f.theta is not None and f.converged
            and np.isfinite(f.gain)]
    if not good:
        return None
    return float(np.median([f.gain for f in good])), float(np.median([f.background for f in good]))


def gap_level(image: np.ndarray, grains: pd.DataFrame, which) -> tuple[float, float] | None:
    """Level and noise (fractions of full scale) of the gaps beside the grains ``which``.

    The pixels :data:`GAP_BAND_PX` outside their rims and :data:`GAP_CLEAR_PX` clear of
    every disk: their median and robust standard deviation (:data:`MAD_SIGMA` × the
    median absolute deviation); None with fewer than ten such pixels.
    """
    xyr = grains[["x_px", "y_px", "r_px"]].to_numpy(float)
    values = []
    for x, y, r in xyr[np.asarray(which, dtype=int)]:
        (r0, r1, c0, c1), _ = grain_window(x, y, r, GAP_BAND_PX[1], image.shape)
        rows, cols = np.mgrid[r0:r1, c0:c1]
        dist = np.hypot(cols - x, rows - y) - r
        band = (dist >= GAP_BAND_PX[0]) & (dist <= GAP_BAND_PX[1])
        near = (np.abs(xyr[:, 0] - x) < xyr[:, 2] + r + GAP_BAND_PX[1]) & (
            np.abs(xyr[:, 1] - y) < xyr[:, 2] + r + GAP_BAND_PX[1])
        for ox, oy, orad in xyr[near]:
            band &= np.hypot(cols - ox, rows - oy) > orad + GAP_CLEAR_PX
        values.append(image[r0:r1, c0:c1][band])
    values = np.concatenate(values) if values else np.zeros(0)
    if values.size < 10:
        return None
    level = float(np.median(values))
    return level, MAD_SIGMA * float(np.median(np.abs(values - level)))


def level_noise(sigma: float, gain: float, background: float, gamma: float = 1.0) -> float:
    """Pixel noise ``sigma`` (fractions of full scale, as recorded) as a misfit (× gain)
    at levels (``gain``, ``background``: linear light): σ taken to linear light by the
    response's slope at the mid level background + gain / 2
    (:func:`~photoforce.solve.photometry.encode_slope`), over the gain."""
    return sigma / float(encode_slope(background + 0.5 * gain, gamma)) / gain


def noise_misfit(fits: list[GrainFit], sigma: float, gamma: float = 1.0) -> float:
    """The image's pixel noise as a misfit (× gain): what a right fit leaves at the least.

    Parameters
    ----------
    fits : list of GrainFit
        Fits whose levels set the scale (gain, background: linear light, fractions of
        full scale).
    sigma : float
        Pixel noise σ of the image as recorded (fractions of full scale; e.g.
        :func:`photoforce.contacts.background_noise`, between the grains).
    gamma : float
        The response the fits were made under.

    Returns
    -------
    float
        Median over the fitted grains (gain > 0) of :func:`level_noise` at their
        levels, σ over the block side for a fit on block averages
        (``GrainFit.binning``); 0 without any.
    """
    seen = [level_noise(sigma / f.binning, f.gain, f.background, gamma)  # a block's noise
            for f in fits if f.theta is not None and np.isfinite(f.gain) and f.gain > 0]
    return float(np.median(seen)) if seen else 0.0


def misfit_cap(misfit: float, noise: float = 0.0) -> float:
    """A misfit limit (× gain) as a bound on the model error beyond the image's own noise.

    The misfit of a right fit is √(noise² + model error²): a limit ``misfit`` on the
    model error is a limit √(misfit² + noise²) on the misfit, so that a noisy image's
    right fits are not flagged for its noise (``noise``: :func:`noise_misfit`; 0 gives
    ``misfit``).
    """
    return float(np.hypot(misfit, noise))


def misfit_limit(fits: list[GrainFit], opts: SolveOptions, noise: float = 0.0) -> float:
    """RMS misfit (× gain) above which a fit in this frame is poor.

    A limit on the model error beyond the image's pixel noise ``noise`` (× gain,
    :func:`noise_misfit`; :func:`misfit_cap`): ``misfit_noise`` times the median model
    error √(misfit² − noise²) of the frame's converged fits (the median is not moved by
    a minority of wrong branches), at least ``misfit_floor`` and at most ``misfit_max``;
    without such fits ``misfit`` (see :class:`~photoforce.solve.options.SolveOptions`).
    The multiple is of the model error, not of the misfit: on a noisy frame a misfit of
    twice the noise is a wrong branch, though it is less than ``misfit_noise`` times the
    misfit of a right fit. Noise-free (``noise`` 0) the two are one. The noise's own
    share is allowed its chance spread over a grain's n fitted pixels (median n): the
    mean square of n noise values scatters by √(2/n), :data:`NOISE_SPREAD` times that.
    """
    converged = [f for f in fits if f.theta is not None and f.converged]
    if not converged:
        return misfit_cap(opts.misfit, noise)
    seen = np.array([f.misfit for f in converged])
    error = np.sqrt(np.maximum(seen**2 - noise**2, 0.0))
    pixels = float(np.median([max(f.n_pixels, 1) for f in converged]))
    spread = np.sqrt(1.0 + NOISE_SPREAD * np.sqrt(2.0 / pixels))  # noise² of n pixels: χ²_n/n
    return misfit_cap(float(np.clip(opts.misfit_noise * np.median(error), opts.misfit_floor,
                                    opts.misfit_max)), noise * spread)


def first_limit(fits: list[GrainFit], opts: SolveOptions, noise: float = 0.0) -> float:
    """A frame's first poor-fit limit from its calibration fits: :func:`misfit_limit`, an
    upper bound that the frame's main pass only lowers to its own. Where no calibration
    fit converged there is no evidence for a bound below ``misfit_max`` beyond the noise,
    so that is the first limit and the frame's own converged fits set the limit (the
    strict ``misfit`` there flagged 16 of 17 grains of a lab photo whose two usable
    calibration fits ended unconverged, where its converged fits put it at ``misfit_max``).
    """
    if not any(f.theta is not None and f.converged for f in fits):
        return misfit_cap(opts.misfit_max, noise)
    return misfit_limit(fits, opts, noise)


def mark_poor(fit: GrainFit, reason: str = "") -> GrainFit:
    """The fit flagged ``poor_fit`` (its misfit is above the frame's limit), with
    ``reason`` after its flags where given (why else it is not trusted)."""
    flags = [f for f in fit.flag.split(",") if f and f != "poor_fit"]
    return dataclasses.replace(fit, flag=",".join(["poor_fit", *flags, *filter(None, [reason])]))


def fit_radius_offset(fit_at: FitAt, order, fits: list[GrainFit], opts: SolveOptions,
                      noise: float = 0.0):
    """One radius offset (px) for the frame's detected disks, from the fringe image.

    A detector's radius bias (a dark rim shading moves the particle image's half level
    inward) shifts the contact points and so the Flamant field that dominates near
    them. The calibration grains whose misfit is below :data:`RADIUS_MISFIT_SLACK` ×
    ``misfit`` (or ``misfit_noise`` × their median, up to ``misfit_max``) are refitted
    from their forces with every radius offset by δ ∈
    ``opts.radius_range`` × :data:`RADIUS_GRID` (extended past an end holding the
    lowest); a parabola through the lowest median squared misfit and its neighbours,
    refined once on a grid :data:`RADIUS_FINE_WIDTH` as wide, gives δ.

    Parameters
    ----------
    fit_at : FitAt
        Fits the calibration grains at an offset.
    order : numpy.ndarray
        Positions of the calibration grains.
    fits : list of GrainFit
        Their fits at δ = 0.
    opts : SolveOptions
        The calibration's options (``misfit``, ``radius_range``).
    noise : float
        The image's pixel noise as a misfit (× gain, :func:`noise_misfit`): the limits
        above are on the model error beyond it (:func:`misfit_cap`).

    Returns
    -------
    delta : float
        The offset (px); 0 when fewer than :data:`MIN_RADIUS_GRAINS` grains qualify.
    fits : list of GrainFit
        The calibration fits at δ (``fits`` as given for δ = 0).
    """
    seen = [f.misfit for f in fits if f.theta is not None]
    top = RADIUS_MISFIT_SLACK * misfit_cap(opts.misfit, noise)
    if seen:  # a frame the model describes less well: its own typical misfit, up to misfit_max
        top = max(top, min(opts.misfit_noise * float(np.median(seen)),
                           misfit_cap(opts.misfit_max, noise)))
    good = [k for k, f in zip(order, fits, strict=True) if f.theta is not None and f.misfit <= top]
    if len(good) < MIN_RADIUS_GRAINS:
        return 0.0, fits
    start = {k: (f.f_n, f.f_t) for k, f in zip(order, fits, strict=True)}
    refit = dataclasses.replace(opts, max_iter=RADIUS_REFIT_ITER, ftol=RADIUS_REFIT_FTOL)

    def misfit(deltas):
        # from the grain's forces; only the misfit's change with δ matters
        return np.array([np.median([f.misfit ** 2 if f.theta is not None
                                    else np.inf for f in fit_at(delta, good, refit, start)])
                         for delta in deltas])

    deltas = opts.radius_range * np.array(RADIUS_GRID)
    grid = dict(zip(deltas, misfit(deltas), strict=True))
    for _ in range(RADIUS_EXTENSIONS):  # a minimum at the grid's end: extend the grid that way
        ends, best = (min(grid), max(grid)), min(grid, key=grid.get)
        if best not in ends:
            break
        more = best + np.sign(best) * opts.radius_range * np.array(RADIUS_EXTEND)
        grid.update(zip(more, misfit(more), strict=True))
    deltas = np.array(sorted(grid))
    delta = _vertex(deltas, np.array([grid[x] for x in deltas]))
    fine = delta + RADIUS_FINE_WIDTH * opts.radius_range * np.array(RADIUS_FINE)
    delta = _vertex(fine, misfit(fine))
    return delta, fit_at(delta, order, opts)


def _vertex(deltas: np.ndarray, cost: np.ndarray) -> float:
    """Vertex of the parabola through the lowest cost and its neighbours, within them.

    The lowest itself where the three points do not curve upwards.
    """
    i = int(np.clip(np.argmin(cost), 1, len(deltas) - 2))
    a, b, _ = np.polyfit(deltas[i - 1:i + 2], cost[i - 1:i + 2], 2)
    if not np.isfinite(a) or a <= 0:
        return float(deltas[np.argmin(cost)])
    return float(np.clip(-b / (2 * a), deltas[i - 1], deltas[i + 1]))
