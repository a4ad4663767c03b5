"""Choices of the per-grain fit and of the frame's passes: :class:`SolveOptions` and presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from photoforce.config import Scene


@dataclass(frozen=True)
class SolveOptions:
    """Choices of the per-grain fit; :data:`PRESETS` holds the named trade-offs.

    Attributes
    ----------
    oversample : int
        Sub-pixel samples per axis of the model (the renderer uses 2; the start and
        the screening use 1, the final LM polish this).
    stride : int
        Keep every ``stride``-th pixel row and column.
    max_pixels : int
        Raise the stride until at most this many pixels are fitted.
    max_iter : int
        LM iterations per start.
    ftol : float
        Relative cost decrease that ends an LM run.
    coarse_ftol : float
        The same for the pixel-centre fit that the sub-pixel polish follows (if larger
        than ``ftol``).
    coarse_stride : int
        The pixel-centre fit uses every ``coarse_stride``-th row and column of the
        fitted pixels.
    restarts : int
        Starts screened by short LM runs: the gradient-map start, then minima of a
        ±25 % scale scan along it.
    screen_iter : int
        LM iterations of those screening runs.
    scan : int
        Sets the scale scan's resolution: ``4·scan // 3 + 1`` levels over ±25 %.
    start_fringes : tuple of float
        Range (fringes at the grain's diameter) of the uniform loads scanned for the
        gradient-map fit.
    start_levels : int
        Number of those loads (geometric steps).
    start_keep : int
        The gradient-map fit runs from this many of the best uniform loads.
    start_iter : int
        LM iterations of the gradient-map fits.
    start_ftol : float
        Their relative cost tolerance.
    rescue_rounds : int
        Per-contact perturbation rounds of the rescue of a poor fit
        (:func:`photoforce.solve.start.rescue_starts`; 0: no rescue).
    rescue_keep : int
        Starts the rescue hands on after each stage.
    misfit : float
        RMS misfit (fractions of the gain) above which a fit of a lone grain
        (:func:`photoforce.solve.solve_grain`) is ``poor_fit`` (and the rescue is tried
        first), and above which a frame's calibration grain is fitted again with the rescue.
    misfit_noise : float
        :func:`photoforce.solve.solve_frame` sets the poor-fit limit to this many times
        the frame's median misfit (a fit that far above the frame's own noise and model
        error is a wrong fringe branch) ...
    misfit_floor : float
        ... but not below this (fractions of the gain) ...
    misfit_max : float
        ... nor above this beyond the image's own pixel noise (measured between the
        grains, in units of the gain; the two added in quadrature): a quarter of the
        fringe contrast of model error, beyond which the model does not describe a
        grain whatever the frame. ``misfit`` too is a limit beyond that noise in a frame.
    rim_px : float
        Rim band excluded from the fit (px).
    contact_px, contact_frac : float
        Excluded disc around each contact point, radius max(contact_px,
        contact_frac·r) (px).
    balance_weight : float
        Weight of the force and torque balance rows (fractions of full scale per f_1,
        the force of one fringe at the grain's diameter, times √n_pixels).
    max_saturated : float
        Largest fraction of saturated pixels still fitted (they are left out).
    min_pixels : int
        Fewest pixels a grain needs.
    max_cond : float
        Condition number above which a fit is flagged ``ill_conditioned`` (forces
        kept, with their errors).
    disagreement, disagreement_spread : float
        A contact is contested where its two sides' own fits differ (relative to its load)
        by more than ``disagreement`` and ``disagreement_spread`` × the frame's median
        two-sided disagreement; a grain with two contested contacts is flagged
        ``poor_fit,disagrees`` (:mod:`photoforce.solve.agreement`).
    network_rounds : int
        Rounds in which :func:`photoforce.solve.solve_frame` refits poor_fit grains
        from their neighbours' reconciled forces.
    radius_range : float
        Half range (px) of the frame's radius-offset fit (0: radii used as given).
    response, blur, bandwidth, contact_width, leak, illumination, residual : str
        Switches of the model terms (:mod:`photoforce.solve.photometry`): "auto" (on
        where the frame's calibration grains ask for it, :mod:`photoforce.solve.terms`),
        "on" (fitted whatever the evidence) or "off" (DESIGN.md §3's model).
    gamma : float or None
        The camera's response exponent as known (signal = linear^(1/γ)); given, it is
        used as it is and not fitted.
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
    misfit_max: float = 0.25
    rim_px: float = 1.5
    contact_px: float = 3.0
    contact_frac: float = 0.1
    balance_weight: float = 0.02
    max_saturated: float = 0.25
    min_pixels: int = 20
    max_cond: float = 1e6
    disagreement: float = 0.05  # a 5 % gap leaves each side within a few %, the solver's promise
    disagreement_spread: float = 3.0
    network_rounds: int = 2
    radius_range: float = 1.0
    response: str = "auto"
    blur: str = "auto"
    bandwidth: str = "auto"
    contact_width: str = "auto"
    leak: str = "auto"
    illumination: str = "auto"
    residual: str = "auto"
    gamma: float | None = None


#: The named trade-offs of time against accuracy (a scene's ``[solve] preset``). ``fast``
#: keeps balanced's two rescue starts per stage: with one, a grain of a noise-free race frame
#: that balanced solves was refused (3 of 38 contacts), for 13 % less CPU on that frame.
PRESETS = {
    "fast": SolveOptions(max_iter=8, ftol=1e-4, coarse_ftol=1e-2, start_levels=12, start_iter=10,
                         rescue_rounds=1, network_rounds=0),
    "balanced": SolveOptions(),
    "accurate": SolveOptions(max_pixels=30000, rim_px=1.0, contact_px=2.5, contact_frac=0.08,
                             balance_weight=0.05),
}


def solve_options(preset: str | SolveOptions | Scene = "balanced", **changes) -> SolveOptions:
    """The options of a preset, with keyword changes.

    Parameters
    ----------
    preset : str, SolveOptions or Scene
        A name of :data:`PRESETS`, options as they are, or a scene (its ``preset``, its
        ``radius_fit_px`` as ``radius_range`` and the fields its ``[solve]`` table sets,
        ``Scene.solve_settings``).
    **changes
        Fields of :class:`SolveOptions` to replace.

    Returns
    -------
    SolveOptions

    Raises
    ------
    ValueError
        For a preset name that :data:`PRESETS` does not hold.
    """
    if isinstance(preset, Scene):
        changes = {"radius_range": preset.radius_fit_px, **preset.solve_settings, **changes}
        preset = preset.preset
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {preset!r}")
        preset = PRESETS[preset]
    return dataclasses.replace(preset, **changes)
