"""A grain's patch and the pixels its fit uses, or the reason it has none.

:func:`prepare_patch` cuts the grain's window out of the image (widened past the
image border by repeating its last pixels, so a crop and its full frame give one
answer), excludes the rim band, the contact discs and clipped pixels, and averages
a disk that would be fitted on every :data:`BIN_STRIDE`-th pixel or sparser in
blocks instead (:func:`bin_factor`); a grain with no contacts, one contact, cut by
the border, saturated or with too few pixels gets the unsolved fit that says why.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from photoforce.config import Scene
from photoforce.solve.model import (
    WINDOW_MARGIN_PX,
    blur_half_width,
    grain_window,
    sample_mask,
    saturated_pixels,
)
from photoforce.solve.options import SolveOptions
from photoforce.solve.photometry import RESIDUAL_COLUMNS, Photometry
from photoforce.solve.result import unsolved

BIN_STRIDE = 4  # a disk fitted on every 4th pixel or sparser is fitted on block averages instead
# (at 3, r ≈ 112 px synthetic disks fitted 2× the misfit of their strided fits: the blocks'
# 2 × 2 samples err where fringes are a few blocks apart; past 4 the strided fit's blurred
# model covers the whole disk at ≥ 16× the fitted pixels)


def prepare_patch(image, x_px, y_px, r_px, beta, scene, opts, saturated, bit_depth, edge,
                  photometry):
    """The grain's patch and fitted pixels, or the unsolved fit that says why there are none.

    Arguments as for :func:`~photoforce.solve.grain.solve_grain`; ``opts``: the fit's
    :class:`~photoforce.solve.options.SolveOptions`, ``photometry``: the frame's model
    terms (the contact width widens the excluded contact discs).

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
    if n_pix < fewest_pixels(opts, k, scene.frictionless, photometry):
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


def fewest_pixels(opts: SolveOptions, k: int, frictionless: bool,
                   photometry: Photometry | None = None) -> int:
    """Fewest pixels a fit of ``k`` contacts needs: ``min_pixels``, and 2p + 2 for p unknowns."""
    m = k if frictionless else 2 * k
    if photometry is not None:
        m += (RESIDUAL_COLUMNS if photometry.residual else 0) + (
            2 if photometry.illumination else 0)
    return max(opts.min_pixels, 2 * m + 2)


