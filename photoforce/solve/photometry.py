"""The frame's photometric model: what of a real polariscope image the fit describes.

DESIGN.md §3's camera is ``background + gain · blur(sin²(πN))`` with one gain and
background per frame. A real photograph departs from it in ways that a frame's own
pixels can measure (README, *Forces*). :class:`Photometry` holds the terms, each
off (its null value) unless :mod:`photoforce.solve.terms` switches it on:

- ``gamma``: the camera response, signal = linear^(1/γ); the fit runs on the
  image linearised as signal^γ (:func:`linearise`);
- ``bandwidth``: relative spectral width w of the source, V(N) =
  ½(1 − cos 2πN e^{−2(πNw)²}) (:func:`photoforce.photoelastic.visibility`);
- ``leak``: imperfect extinction ℓ, I = ℓ + (1 − ℓ) S inside a disk (dark field);
- ``blur_px``: the Gaussian blur σ (px) fitted to the frame (None: the scene's);
- ``contact_px``: the full width (px) of a contact's arc of load;
- ``illumination``: every grain fits its own background, gain and the gain's
  gradient across the disk, pixel = b + (g + g_x u + g_y v) · light,
  (u, v) = (x − x_c, y − y_c)/r, pulled towards the frame's light field;
- ``residual``: every grain fits a residual birefringence, a quadratic field
  t(σxx − σyy) += Σ c_k P_k(u, v), t σxy += Σ d_k P_k(u, v), P = (1, u, v, u², uv, v²).

A term's switch (``SolveOptions`` ``response``, ``bandwidth``, …) is "auto" (on
where the frame's calibration grains ask for it), "on" or "off".
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from photoforce.config import SOLVE_TERMS, Scene

#: Model terms in the order the outputs list them; each is a switch of SolveOptions.
TERMS = SOLVE_TERMS
RESIDUAL_COLUMNS = 12  # six quadratic polynomials for each of t(σxx − σyy) and t σxy
DARK_FLOOR = 0.5 / 255  # a zero count is read as half a count of 8 bits before the response
MAX_LEAK = 0.5  # share of the light a dark field keeps: at most half (else it is no dark field)


@dataclass(frozen=True)
class Photometry:
    """The frame's photometric model (shared by all grains); defaults: DESIGN.md §3.

    Attributes
    ----------
    gamma : float
        Camera response exponent: signal = linear^(1/γ).
    bandwidth : float
        Relative spectral width w of the source (standard deviation of λ/λ0).
    leak : float
        Share ℓ of the light that stays in the dark field.
    blur_px : float or None
        Gaussian blur σ (px); None: the scene's ``blur_px``.
    contact_px : float
        Full width (px) of each contact's arc of load; 0: point loads.
    illumination : bool
        Per-grain levels with a gain gradient (4 nuisance parameters a grain).
    residual : bool
        Per-grain residual birefringence (:data:`RESIDUAL_COLUMNS` coefficients, N/m).
    residual_weight : float
        Weight (residual units per N/m) of the rows that pull those coefficients to 0.
    terms : tuple of str
        The terms switched on (names from :data:`TERMS`), for the outputs.
    """

    gamma: float = 1.0
    bandwidth: float = 0.0
    leak: float = 0.0
    blur_px: float | None = None
    contact_px: float = 0.0
    illumination: bool = False
    residual: bool = False
    residual_weight: float = 0.0
    terms: tuple[str, ...] = ()

    def blur(self, scene: Scene) -> float:
        """The blur σ (px) the model uses."""
        return scene.blur_px if self.blur_px is None else self.blur_px

    def replace(self, **changes) -> Photometry:
        return dataclasses.replace(self, **changes)


def linearise(values: np.ndarray, gamma: float) -> np.ndarray:
    """Image values (fractions of full scale) mapped back to light: max(v, floor)^γ.

    The floor (:data:`DARK_FLOOR`) only matters for γ < 1, where 0^γ has an infinite
    slope; γ = 1 returns the values as floats.
    """
    values = np.asarray(values, dtype=float)
    if gamma == 1.0:
        return values
    return np.maximum(values, DARK_FLOOR) ** gamma


def encode(light: np.ndarray, gamma: float) -> np.ndarray:
    """The inverse of :func:`linearise`: model light (fractions of full scale) as the camera
    records it, max(light, 0)^(1/γ)."""
    light = np.asarray(light, dtype=float)
    if gamma == 1.0:
        return light
    return np.maximum(light, 0.0) ** (1.0 / gamma)


def encode_slope(light: np.ndarray, gamma: float) -> np.ndarray:
    """d encode / d light (per unit light) at ``light``, with light floored as
    :func:`linearise` floors the values (:data:`DARK_FLOOR`)."""
    light = np.asarray(light, dtype=float)
    if gamma == 1.0:
        return np.ones_like(light)
    floor = DARK_FLOOR**gamma
    return np.maximum(light, floor) ** (1.0 / gamma - 1.0) / gamma


def residual_basis(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The quadratic polynomials (1, u, v, u², uv, v²) at (u, v) (radii), shape (P, 6)."""
    return np.column_stack((np.ones_like(u), u, v, u * u, u * v, v * v))
