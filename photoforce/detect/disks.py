"""Disks of the scene's size classes in a particle image: votes, rim fits, classes.

:func:`detect_disks` finds disks in three steps, every parameter derived from the
scene's radii, its ``[detect]`` thresholds and the image's own statistics:

1. **Votes** (a gradient Hough transform): each edge pixel (gradient above a
   threshold set by the image's disk/gap contrast and by the noise of the smoothed
   gradient: the measured pixel noise through the smoothing and Sobel filters) votes
   for a centre one class radius along its gradient (towards the brighter side), on a grid a
   tenth of the smallest radius coarse; peaks of the vote map that collect at least
   ``min_votes`` of a full rim are candidates.
2. **Rim fit** (:mod:`photoforce.detect.rims`): half-level crossings along rays, a
   consensus circle, an algebraic fit. A coarse fit of every candidate (``N_RAYS // 2``
   rays, a window of a quarter of the smallest radius, starting from the background
   level) measures the gap level; near-identical circles are merged and a fine fit
   with ``N_RAYS`` rays follows. A dark rim shading moves the
   half level inward (about 0.4 px for ``synth``'s shading at 0.7 px blur): radii
   come out that much small.
3. **Classify and clean**: duplicates (centres closer than half the smallest
   radius) keep the better fit; a disk is kept if its rim is seen over at least
   ``min_coverage`` of the rays that lie in the image; its size class is the
   nearest class radius.

Padding (constant rows and columns of pure black or white at the borders,
:func:`photoforce.imaging.content_window`) is no data: detection runs on the image
less its padding, so a padded frame gives its crop's disks, shifted.

In the ``single`` layout the particle image is the fringe image itself: fringes
cross the disks, and the disks may be darker than their surroundings (a bright
field behind the packing). The polarity is the one whose vote map holds the
stronger peaks; the rim fit's consensus chooses, ray by ray, between the first
crossing from the inside and the outermost one (dark fringes inside the rim).
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from photoforce.config import Scene
from photoforce.detect.rims import N_RAYS, RimTest, refine
from photoforce.detect.walls import mark_edges
from photoforce.imaging import (
    as_float_image,
    content_window,
    difference_noise,
    quantisation_noise,
)

log = logging.getLogger(__name__)

MAX_OVERLAP = 0.3  # two disks may not overlap by more than this fraction of the smallest radius
SMOOTH_PX = 1.0  # Gaussian smoothing before gradients (px)
GAP_PROBE = 64  # single layout: best-voted candidates whose rims measure the gap level first
COLUMNS = ("x_px", "y_px", "r_px", "x", "y", "r", "size_class", "edge", "rim_coverage",
           "rim_residual_px")


def image_levels(image: np.ndarray) -> tuple[float, float, float]:
    """(background, disk, noise) levels of a particle image, fraction of full scale.

    Background and disk levels are the medians of the two Otsu classes; the noise is
    the robust (MAD) standard deviation of the pixel-to-pixel difference over √2, at
    least the quantisation noise. Large images are judged on every ``step``-th row and
    column (levels) and every ``step``-th row (noise), ``step`` keeping about a million
    pixels: these are robust statistics of millions of pixels, a subsample gives the
    same numbers. Pass the image less its padding (:func:`content_window`).
    """
    image = as_float_image(image)
    step = max(1, int(np.sqrt(image.size / 1e6)))
    sub = image[::step, ::step]
    u8 = np.clip(sub * 255.0, 0, 255).astype(np.uint8)
    split, _ = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    bright = u8 > split
    background = float(np.median(sub[~bright])) if (~bright).any() else 0.0
    disk = float(np.median(sub[bright])) if bright.any() else 1.0
    noise = difference_noise(np.diff(image[::step], axis=1), quantisation_noise(image))
    return background, disk, noise


def _vote_candidates(gx, gy, radii, edge_threshold, min_votes):
    """Centres (x, y), class radius and votes of the vote-map peaks of each size class.

    Votes are cast on a grid ``cell`` px coarse (a tenth of the smallest radius is far
    finer than a disk; the rim fit refines the centre), each peak must hold at least
    ``min_votes`` of a full rim's edge pixels.
    """
    h, w = gx.shape
    r_min = min(radii)
    cell = max(1, int(r_min // 10))  # vote-map bin (px)
    hb, wb = -(-h // cell), -(-w // cell)
    mag = np.hypot(gx, gy)
    rows, cols = np.nonzero(mag > edge_threshold)
    ux = gx[rows, cols] / mag[rows, cols]
    uy = gy[rows, cols] / mag[rows, cols]
    out = []
    for radius in radii:
        cx = np.floor((cols + radius * ux + 0.5) / cell).astype(np.int64)
        cy = np.floor((rows + radius * uy + 0.5) / cell).astype(np.int64)
        keep = (cx >= 0) & (cx < wb) & (cy >= 0) & (cy < hb)
        votes = np.bincount(cy[keep] * wb + cx[keep], minlength=hb * wb).astype(np.float32)
        box = max(1, int(round(5 / cell))) | 1
        votes = cv2.boxFilter(votes.reshape(hb, wb), -1, (box, box), normalize=False)
        size = 2 * int(0.5 * r_min / cell) + 1
        peak = votes == cv2.dilate(votes, np.ones((size, size), np.uint8))
        # the box sums box² bins of cell² px: a full rim's votes are spread over ~5² px
        full = 2 * np.pi * radius * min(1.0, (box * cell / 5.0) ** 2)
        peak &= votes >= min_votes * full
        py, px = np.nonzero(peak)
        out.append(np.column_stack(((px + 0.5) * cell - 0.5, (py + 0.5) * cell - 0.5,
                                    np.full(px.size, radius), votes[py, px] / full)))
    return np.concatenate(out) if out else np.zeros((0, 4))


def _gradients(image):
    """Smoothed image gradients (1/px): Sobel of the image blurred by ``SMOOTH_PX``."""
    smooth = cv2.GaussianBlur(image, (0, 0), SMOOTH_PX)
    return (cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3) / 8,
            cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3) / 8)


def _gradient_gain() -> float:
    """Noise gain of :func:`_gradients` (one component): its kernel's L2 norm."""
    delta = np.zeros((41, 41), np.float32)
    delta[20, 20] = 1.0
    return float(np.sqrt(np.sum(_gradients(delta)[0].astype(np.float64) ** 2)))


GRADIENT_GAIN = _gradient_gain()  # σ of a smoothed gradient component per unit pixel noise


def _candidates(gx, gy, radii, edge_threshold, min_votes, single):
    """Vote candidates (x, y, class radius, votes) and whether the disks are the dark side
    of their rims: in the ``single`` layout the polarity whose strongest peaks (as many
    as the stronger map has) hold more votes; else the disks are bright."""
    cand = _vote_candidates(gx, gy, radii, edge_threshold, min_votes)
    if not single:
        return cand, False
    dark = _vote_candidates(-gx, -gy, radii, edge_threshold, min_votes)
    k = max(len(cand), len(dark))
    strength = [np.sort(c[:, 3])[::-1][:k].sum() for c in (cand, dark)]
    return (dark, True) if strength[1] > strength[0] else (cand, False)


def _distinct(points, score, reach):
    """Indices of points kept, best score first, none within ``reach`` of a kept one."""
    if len(points) == 0:
        return np.zeros(0, int)
    order = np.argsort(-score, kind="stable")
    tree = cKDTree(points)
    kept = np.zeros(len(points), bool)
    dropped = np.zeros(len(points), bool)
    for a in order:
        if dropped[a]:
            continue
        kept[a] = True
        dropped[tree.query_ball_point(points[a], reach)] = True
    return np.flatnonzero(kept)


def _resolve_overlaps(centres, r, score, max_overlap):
    """Indices of disks kept, best score first, none overlapping a kept one by > max_overlap."""
    if len(r) == 0:
        return np.zeros(0, int)
    order = np.argsort(-score, kind="stable")
    tree = cKDTree(centres)
    reach = 2 * r.max()
    kept = np.zeros(len(r), bool)
    for a in order:
        near = np.asarray(tree.query_ball_point(centres[a], reach), dtype=int)
        near = near[kept[near]]
        gap = np.hypot(*(centres[near] - centres[a]).T) - r[near] - r[a]
        if not (gap < -max_overlap).any():
            kept[a] = True
    return np.flatnonzero(kept)


def _fit_disks(image, scene: Scene):
    """Centres (n, 2), radii, coverage, RMS residual (px) and rim width of the disks of
    one image without padding (steps 1–3 of the module docstring, before classes)."""
    opts = scene.detect
    radii = np.asarray(scene.radii_px, dtype=float)
    r_min, r_max = radii.min(), radii.max()
    r_range = (0.75 * r_min, 1.25 * r_max)
    h, w = image.shape
    bounds = (0, h, 0, w)
    background, disk, noise = image_levels(image)
    gx, gy = _gradients(image)
    # an edge: at least edge_contrast of the disk/background step per px, and edge_sigma
    # times the noise of the smoothed gradient the votes are cast on (the pixel noise
    # through the filter, GRADIENT_GAIN), so that the threshold scales with the noise the
    # votes see and recall degrades smoothly with it
    edge_threshold = max(opts.edge_contrast * max(disk - background, 1e-6),
                         opts.edge_sigma * noise * GRADIENT_GAIN)
    cand, inverted = _candidates(gx, gy, radii, edge_threshold, opts.min_votes,
                               scene.layout == "single")
    if inverted:
        image, background = 1.0 - image, 1.0 - disk
    # a rim: that slope, and a disk well above the gap (not a dark patch between bright bars)
    test = RimTest(edge_threshold, opts.edge_sigma * noise, opts.rim_low, opts.consensus_px)
    single = scene.layout == "single"
    if single:  # fringes make the dark class no gap level: measure it on the best candidates
        best = np.argsort(-cand[:, 3], kind="stable")[:GAP_PROBE]
        background = refine(image, cand[best, :2], cand[best, 2], 0.25 * r_min, test,
                            background, bounds, r_range, N_RAYS // 2, measure_gap=True,
                            local=True).gap
    # coarse fit of every candidate (half the rays), wide window around its class radius
    fit = refine(image, cand[:, :2], cand[:, 2], 0.25 * r_min, test, background,
                 bounds, r_range, N_RAYS // 2, measure_gap=True, local=single)
    good = (np.isfinite(fit.radii) & (fit.radii > r_range[0]) & (fit.radii < r_range[1])
            & (fit.coverage >= 0.5 * opts.min_coverage))
    centres, r = fit.centres[good], fit.radii[good]
    keep = _distinct(np.column_stack((centres, r)),
                     (fit.coverage / (1.0 + fit.rms))[good], 1.0)
    # fine fit: all rays, narrow window, the gap level measured by the coarse fit
    fit = refine(image, centres[keep], r[keep], max(3.0, 0.1 * r_min), test,
                 fit.gap, bounds, r_range, local=single)
    c, r, coverage, rms = fit.centres, fit.radii, fit.coverage, fit.rms
    good = (np.isfinite(r) & (r > r_range[0]) & (r < r_range[1])
            & (coverage >= opts.min_coverage) & (rms <= max(opts.max_residual * r_min, 0.75))
            & (c[:, 0] >= 0) & (c[:, 0] <= w - 1) & (c[:, 1] >= 0) & (c[:, 1] <= h - 1))
    c, r, coverage, rms = c[good], r[good], coverage[good], rms[good]
    sel = _resolve_overlaps(c, r, coverage / (1.0 + rms), MAX_OVERLAP * r_min)
    return c[sel], r[sel], coverage[sel], rms[sel], fit.rim_width


def detect_disks(particle_image: np.ndarray, scene: Scene, *, walls=None) -> pd.DataFrame:
    """Disks of the scene's size classes in a particle image.

    Parameters
    ----------
    particle_image
        The particle (unpolarized) image, bright disks on darker gaps; in the scene's
        ``single`` layout the one image that holds disks and fringes.
    scene
        Radii of the size classes (px), ``[detect]`` thresholds, layout, scale (m/px).
    walls
        Inner wall faces in px (``detect_walls``); disks whose centre lies beyond a
        wall are dropped, and disks crossing a wall face are flagged ``edge``.

    Returns
    -------
    pandas.DataFrame
        The grain table (``photoforce.tables``): id, x_px, y_px, r_px, x, y, r (m),
        size_class, edge, rim_coverage (fraction of rays that saw the rim),
        rim_residual_px (RMS distance of the rim points from the fitted circle), sorted
        by row then column. ``attrs``: ``rim_width_px``, ``content_px`` (row0, row1,
        col0, col1 of the image less its padding) and, where the scene gives
        ``expected_grains``, ``expected_grains_ok`` (a warning is logged if the count
        differs).
    """
    bounds = content_window(particle_image)
    if bounds is None:  # one value everywhere: nothing to see
        grains = mark_edges(pd.DataFrame({c: [] for c in COLUMNS}), np.shape(particle_image),
                            scene, walls)
        rim_width = np.nan
    else:
        r0, r1, c0, c1 = bounds
        image = np.ascontiguousarray(as_float_image(particle_image)[r0:r1, c0:c1])
        centres, r, coverage, rms, rim_width = _fit_disks(image, scene)
        x, y = centres[:, 0] + c0, centres[:, 1] + r0
        radii = np.asarray(scene.radii_px, dtype=float)
        classes = np.argmin(np.abs(r[:, None] - radii[None, :]), axis=1)
        names = np.array([c.name for c in scene.size_classes])
        mpp = scene.meters_per_pixel
        grains = pd.DataFrame({
            "x_px": x, "y_px": y, "r_px": r, "x": x * mpp, "y": y * mpp, "r": r * mpp,
            "size_class": names[classes], "edge": False,
            "rim_coverage": coverage, "rim_residual_px": rms,
        })
        grains = mark_edges(grains, np.shape(particle_image), scene, walls, bounds=bounds)
    grains.attrs.update(rim_width_px=rim_width, content_px=bounds)
    if scene.expected_grains is not None:
        grains.attrs["expected_grains_ok"] = len(grains) == scene.expected_grains
        if len(grains) != scene.expected_grains:
            log.warning("detect_disks: found %d disks, the scene expects %d (%s)",
                        len(grains), scene.expected_grains, scene.source)
    return grains
