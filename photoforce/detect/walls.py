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


def wall_face(image, name, limit, noise, r_min):
    """Face (px, along the axis across the band) of the wall on one side, or None.

    ``limit``: the outermost disks' tangent line, distance from that side's border.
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
    profile = np.median(image[tuple(strip)], axis=axis)  # only the band's rows/columns
    profile = profile[::-1] if flip else profile
    prof = cv2.GaussianBlur(profile.astype(np.float64)[None, :], (0, 0), SMOOTH_PX).ravel()
    step = np.abs(np.gradient(prof))  # band + 3 values; faces searched up to band + 1
    if step[: band + 2].max() <= 5 * noise / np.sqrt(image.shape[axis]):
        return None
    strong = [k for k in np.flatnonzero(step[: band + 2] >= 0.5 * step[: band + 2].max())
              if k > 0 and step[k] >= step[k - 1] and step[k] >= step[k + 1]]
    if not strong:
        return None
    k = strong[-1]
    a, b, c = step[k - 1 : k + 2]
    k += 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c < 0 else 0.0
    if abs(k - limit) > 0.1 * r_min:
        k = limit
    return float(size - 1 - k) if flip else float(k)
