"""Wall faces in a band beside the packing, and the ``edge`` flags of disks that they or the
border cut.

Pixel (row, col) has its centre at (x, y) = (col, row).
"""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd

from photoforce.config import Scene

SMOOTH_PX = 1.0  # Gaussian smoothing of the profile across a wall band (px)
FLANK_PX = 2  # a face's half level: between the profile's values this far either side (px)
MIN_FREE_LINES = 10  # lines free of disks that a face's profile is taken over, at least


def _edge_flags(x, y, r, bounds, walls, tolerance):
    """Whether each disk is cut by the image border (``bounds``: row0, row1, col0, col1 of
    the image less its padding) or crosses a wall face (px)."""
    r0, r1, c0, c1 = bounds
    cut = (x - r < c0 - tolerance) | (y - r < r0 - tolerance)
    cut |= (x + r > c1 - 1 + tolerance) | (y + r > r1 - 1 + tolerance)
    for name, pos in (walls or {}).items():
        if name == "left":
            cut |= x - r < pos - tolerance
        elif name == "right":
            cut |= x + r > pos + tolerance
        elif name == "top":
            cut |= y - r < pos - tolerance
        elif name == "bottom":
            cut |= y + r > pos + tolerance
    return cut


def _inside_walls(x, y, walls):
    """Whether each centre (px) lies on the packing's side of every wall face."""
    walls = walls or {}
    keep = np.ones(x.shape, bool)
    keep &= x > walls.get("left", -np.inf)
    keep &= x < walls.get("right", np.inf)
    keep &= y > walls.get("top", -np.inf)
    keep &= y < walls.get("bottom", np.inf)
    return keep


def mark_edges(grains: pd.DataFrame, shape, scene: Scene, walls=None, *,
               bounds=None) -> pd.DataFrame:
    """Grain table with disks beyond a wall face dropped, ``edge`` set, sorted by row then
    column and ids renumbered 0…n−1.

    ``edge``: cut by the image border or crossing a wall face by more than a tenth of the
    smallest radius. ``shape``: the image's (rows, cols); ``bounds``: (row0, row1, col0,
    col1) of the image less its padding (:func:`photoforce.imaging.content_window`; the
    whole image by default), whose border is the one that cuts; ``walls``: faces in px.
    """
    bounds = bounds or (0, shape[0], 0, shape[1])
    x, y, r = (grains[c].to_numpy(dtype=float) for c in ("x_px", "y_px", "r_px"))
    grains = grains[_inside_walls(x, y, walls)].copy()
    x, y, r = (grains[c].to_numpy(dtype=float) for c in ("x_px", "y_px", "r_px"))
    grains["edge"] = _edge_flags(x, y, r, bounds, walls, 0.1 * min(scene.radii_px))
    grains = grains.sort_values(["y_px", "x_px"], ignore_index=True)
    grains["id"] = np.arange(len(grains))
    return grains[["id"] + [c for c in grains.columns if c != "id"]]


def _half_crossing(profile, k):
    """Sub-pixel position of the step at sample ``k`` of a profile: where it crosses the
    level halfway between its values ``FLANK_PX`` either side, by linear interpolation
    (the crossing nearest ``k``; ``k`` itself where the profile does not cross it)."""
    lo, hi = max(k - FLANK_PX, 0), min(k + FLANK_PX, len(profile) - 1)
    half = 0.5 * (profile[lo] + profile[hi])
    d = profile[lo:hi + 1] - half
    cross = np.flatnonzero(d[:-1] * d[1:] <= 0)
    if not cross.size or d[0] == d[-1]:
        return float(k)
    j = cross[np.argmin(np.abs(lo + cross + 0.5 - k))]
    return float(lo + j + d[j] / (d[j] - d[j + 1]) if d[j] != d[j + 1] else lo + j)


def wall_face(image, name, limit, noise, r_min, free=None):
    """Face (px, along the axis across the band) of the wall on one side, or None.

    ``limit``: the tangent line of the disks that touch the wall, distance from that
    side's border. ``free``: per line along the wall (rows for left/right), whether
    no disk comes near the face there. Where at least ``MIN_FREE_LINES`` are free, the
    face is sought first on the median profile over those lines alone, a clean step from
    the wall to the gap (the disks pressed against the face pull the step of the median
    over all lines inward); where no face is found on them, over all lines
    (:func:`_face_on`).
    """
    h, w = image.shape
    axis, flip, size = {"left": (0, False, w), "right": (0, True, w),
                        "top": (1, False, h), "bottom": (1, True, h)}[name]
    band = int(np.floor(limit))
    if band < 3:
        return None
    n_band = min(band + 3, size)
    strip = [slice(None), slice(None)]
    strip[1 - axis] = slice(size - n_band, size) if flip else slice(0, n_band)
    values = image[tuple(strip)]
    k = None
    if free is not None and np.count_nonzero(free) >= MIN_FREE_LINES:
        k = _face_on(values[free] if axis == 0 else values[:, free], axis, flip, band,
                     noise)
    if k is None:
        k = _face_on(values, axis, flip, band, noise)
    if k is None:
        return None
    if abs(k - limit) > 0.1 * r_min:
        k = limit
    return float(size - 1 - k) if flip else float(k)


def _face_on(values, axis, flip, band, noise):
    """The face (px from the border) on a band's lines ``values``, or None.

    The profile across the band is the median along the wall; the face is the innermost
    strong step of the smoothed profile (a local maximum of its slope, at least half the
    strongest, which must stand well above the noise), refined to the half-level crossing
    of the profile itself (:func:`_half_crossing`: a rim's definition too).
    """
    profile = np.median(values, axis=axis)
    profile = (profile[::-1] if flip else profile).astype(np.float64)
    prof = cv2.GaussianBlur(profile[None, :], (0, 0), SMOOTH_PX).ravel()
    step = np.abs(np.gradient(prof))  # band + 3 values; faces searched up to band + 1
    if step[: band + 2].max() <= 5 * noise / np.sqrt(values.shape[axis]):
        return None
    strong = [k for k in np.flatnonzero(step[: band + 2] >= 0.5 * step[: band + 2].max())
              if k > 0 and step[k] >= step[k - 1] and step[k] >= step[k + 1]]
    return _half_crossing(profile, strong[-1]) if strong else None
