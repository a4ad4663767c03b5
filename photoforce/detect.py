"""Disk detection in the particle (unpolarized) image, and straight walls.

:func:`detect_disks` finds bright disks on a darker background in three steps,
every parameter derived from the scene's radii and the image's own statistics:

1. **Votes** (a gradient Hough transform): each edge pixel (gradient above a
   threshold set by the image's disk/background contrast and noise) votes for a
   centre one class radius along its gradient (towards the brighter side), on a
   grid a tenth of the smallest radius coarse; peaks of the vote map that collect
   at least a quarter of a full rim are candidates.
2. **Rim fit**: along rays from a candidate centre (all rays of all candidates
   sampled at once) the rim is where the profile crosses the half level between
   the disk's own level and the gap level (linear interpolation between samples):
   a blurred step's half-coverage point, which no blur width moves. A ray counts
   only if the drop there is steep and reaches from the disk towards the gap
   level. A circle is fitted to the rim points (algebraic fit, then one pass
   without outliers): first a coarse fit of every candidate (``N_RAYS // 2``
   rays, a window of a quarter of the smallest radius, which also measures the gap
   level), then, near-identical circles merged, a fine fit with ``N_RAYS`` rays.
   A dark rim shading moves the half level inward (about 0.4 px for
   ``synth``'s shading at 0.7 px blur): radii come out that much small.
3. **Classify and clean**: duplicates (centres closer than half the smallest
   radius) keep the better fit; a disk is kept if its rim is seen over at least
   ``MIN_COVERAGE`` of the rays that lie in the image; its size class is the
   nearest class radius.

Pixel (row, col) has its centre at (x, y) = (col, row); angles from +x towards +y.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from photoforce.config import Scene
from photoforce.errors import InputError
from photoforce.imaging import as_float_image, difference_noise

log = logging.getLogger(__name__)

N_RAYS = 72  # rays per rim fit
MIN_COVERAGE = 0.3  # fraction of in-image rays that must see the rim
MIN_VOTES = 0.25  # vote-map peak, in units of one vote per pixel of a full rim
MAX_RESIDUAL = 0.04  # RMS rim residual, fraction of the smallest radius
MAX_OVERLAP = 0.3  # two disks may not overlap by more than this fraction of it
SMOOTH_PX = 1.0  # Gaussian smoothing before gradients (px)


def image_levels(image: np.ndarray) -> tuple[float, float, float]:
    """(background, disk, noise) levels of a particle image, fraction of full scale.

    Background and disk levels are the medians of the two Otsu classes; the noise is
    the robust (MAD) standard deviation of the pixel-to-pixel difference over √2.
    Large images are judged on every ``step``-th row and column (levels) and every
    ``step``-th row (noise), ``step`` keeping about a million pixels: these are
    robust statistics of millions of pixels, a subsample gives the same numbers.
    """
    step = max(1, int(np.sqrt(image.size / 1e6)))
    sub = image[::step, ::step]
    u8 = np.clip(sub * 255.0, 0, 255).astype(np.uint8)
    split, _ = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    bright = u8 > split
    background = float(np.median(sub[~bright])) if (~bright).any() else 0.0
    disk = float(np.median(sub[bright])) if bright.any() else 1.0
    return background, disk, difference_noise(np.diff(image[::step], axis=1))


def _vote_candidates(gx, gy, radii, edge_threshold, shape):
    """Centres (x, y) and class radius of the vote-map peaks of each size class.

    Votes are cast on a grid ``bin`` px coarse (a fifth of the smallest radius is far
    finer than a disk; the rim fit refines the centre), each peak must hold at least
    ``MIN_VOTES`` of a full rim's edge pixels.
    """
    h, w = shape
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
        peak &= votes >= MIN_VOTES * full
        py, px = np.nonzero(peak)
        out.append(np.column_stack(((px + 0.5) * cell - 0.5, (py + 0.5) * cell - 0.5,
                                    np.full(px.size, radius), votes[py, px])))
    return np.concatenate(out) if out else np.zeros((0, 4))


def _rim_points(image, centres, radii, half_window, edge_threshold, gap, n_rays=N_RAYS,
                step=0.5, measure_gap=False):
    """Rim points along rays: (x, y) arrays (n, n_rays), ``ok`` and ``inside`` masks.

    All rays of all disks are sampled in one ``cv2.remap`` call (``step`` px apart,
    ``half_window`` + ``pad`` px either side of the radius). The rim on a ray is the
    first outward crossing, within ``half_window`` of the radius, of the half level
    between the disk's own level (median over its rays of the innermost sample, well
    inside the rim) and the gap level ``gap``, located by linear interpolation between
    the two samples around it. For a blurred step (any symmetric blur) that is where
    the disk's pixel coverage is one half, whatever the blur width; a dark rim shading
    (photographs have one, so has ``synth``) moves it inward, by about 0.4 px for the
    renderer's shading at 0.7 px blur. ``inside``: the ray's samples lie in the image;
    ``ok``: it also crossed, steeply enough (slope ≥ ``edge_threshold``), with a drop
    from ``pad`` inside the crossing to the darkest point within ``pad`` beyond it of
    at least half the disk/gap step. Returns x, y, ok, inside, the gap level (with
    ``measure_gap``: the median over the ok rays of that darkest point beyond the rim,
    most rays of a packing face a gap; else ``gap``) and the rim width (px, per ray:
    the half step's drop over the slope at the crossing, NaN where not ok).
    """
    h, w = image.shape
    pad = 3.0  # px sampled beyond the window to judge the levels on each side
    n = len(centres)
    theta = np.linspace(0, 2 * np.pi, n_rays, endpoint=False)
    cos, sin = np.cos(theta).astype(np.float32), np.sin(theta).astype(np.float32)
    offsets = np.arange(-half_window - pad, half_window + pad + step / 2, step)
    n_s = offsets.size
    dist = (radii[:, None, None] + offsets[None, None, :]).astype(np.float32)  # (n, 1, S)
    cx = centres[:, 0, None, None].astype(np.float32)
    cy = centres[:, 1, None, None].astype(np.float32)
    xs = (cx + dist * cos[None, :, None]).reshape(n, -1)
    ys = (cy + dist * sin[None, :, None]).reshape(n, -1)
    prof = np.empty((n, n_rays * n_s), np.float32)
    for a in range(0, n, 30000):  # remap maps must stay below 32767 px a side
        b = min(a + 30000, n)
        prof[a:b] = cv2.remap(image, xs[a:b], ys[a:b], cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
    prof = prof.reshape(n, n_rays, n_s)
    xs, ys = xs.reshape(n, n_rays, n_s), ys.reshape(n, n_rays, n_s)
    inside = np.ones((n, n_rays), bool)
    for end in (0, n_s - 1):  # a ray is a segment: both ends in the image
        inside &= ((xs[:, :, end] >= 0) & (xs[:, :, end] <= w - 1)
                   & (ys[:, :, end] >= 0) & (ys[:, :, end] <= h - 1))
    level = np.median(prof[:, :, 0], axis=1)[:, None]  # (n, 1)
    half = (0.5 * (level + gap)).astype(np.float32)[..., None]  # (n, 1, 1)
    k_pad = int(round(pad / step))
    above = prof >= half
    cross = above[:, :, k_pad:n_s - k_pad - 1] & ~above[:, :, k_pad + 1:n_s - k_pad]
    found = cross.any(axis=2)
    k = np.argmax(cross, axis=2) + k_pad  # first crossing from the inside
    p0 = np.take_along_axis(prof, k[..., None], 2)[..., 0]
    p1 = np.take_along_axis(prof, (k + 1)[..., None], 2)[..., 0]
    slope = (p0 - p1) / step
    frac = np.clip((p0 - half[..., 0]) / np.maximum(p0 - p1, 1e-9), 0.0, 1.0)
    edge = offsets[k] + frac * step
    inner = np.take_along_axis(prof, (k - k_pad)[..., None], 2)[..., 0]
    after = np.minimum(k[..., None] + np.arange(k_pad + 1), n_s - 1)
    outer = np.take_along_axis(prof, after, 2).min(axis=2)
    ok = (inside & found & (inner - outer >= 0.5 * (level - gap))
          & (slope >= edge_threshold))
    if measure_gap and ok.any():
        gap = float(np.median(outer[ok]))
    r_edge = radii[:, None] + edge
    width = np.where(ok, 0.5 * (level - gap) / np.maximum(slope, 1e-9), np.nan)
    return (centres[:, 0, None] + r_edge * cos, centres[:, 1, None] + r_edge * sin, ok, inside,
            gap, width)


def _fit_circles(x, y, ok):
    """Algebraic (Kåsa) circle fit per row of points; returns cx, cy, r (nan if < 3 points)."""
    wgt = ok.astype(float)
    x, y = np.where(ok, x, 0.0), np.where(ok, y, 0.0)
    x0 = (wgt * x).sum(1) / np.maximum(wgt.sum(1), 1)
    y0 = (wgt * y).sum(1) / np.maximum(wgt.sum(1), 1)
    u, v = (x - x0[:, None]) * wgt, (y - y0[:, None]) * wgt
    z = u * u + v * v
    a = np.stack([np.stack([(u * u).sum(1), (u * v).sum(1), u.sum(1)], -1),
                  np.stack([(u * v).sum(1), (v * v).sum(1), v.sum(1)], -1),
                  np.stack([u.sum(1), v.sum(1), wgt.sum(1)], -1)], 1)
    b = -np.stack([(u * z).sum(1), (v * z).sum(1), z.sum(1)], -1)
    good = ok.sum(1) >= 3
    sol = np.full((len(x), 3), np.nan)
    if good.any():
        sol[good] = np.linalg.solve(a[good], b[good][..., None])[..., 0]
    cx, cy = x0 - sol[:, 0] / 2, y0 - sol[:, 1] / 2
    r = np.sqrt(np.maximum(sol[:, 0] ** 2 / 4 + sol[:, 1] ** 2 / 4 - sol[:, 2], 0))
    return cx, cy, r


def _refine(image, centres, radii, half_window, edge_threshold, gap, n_rays=N_RAYS,
            measure_gap=False):
    """One rim fit: new centres, radii, rim coverage, RMS residual (px), the gap level and
    the rim width (px: median over rays of the half step's drop over the slope there)."""
    if len(centres) == 0:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), gap, np.nan
    x, y, ok, inside, gap, width = _rim_points(image, centres, radii, half_window,
                                               edge_threshold, gap, n_rays,
                                               measure_gap=measure_gap)
    cx, cy, r = _fit_circles(x, y, ok)
    resid = np.abs(np.hypot(x - cx[:, None], y - cy[:, None]) - r[:, None])
    # one pass without outliers (rays that caught a neighbour's shading or texture)
    fitted = np.isfinite(r)
    spread = np.full(len(x), np.inf)
    spread[fitted] = 1.4826 * np.nanmedian(np.where(ok, resid, np.nan)[fitted], axis=1)
    ok &= resid <= np.maximum(3 * spread, 1.0)[:, None]
    cx, cy, r = _fit_circles(x, y, ok)
    resid = np.hypot(x - cx[:, None], y - cy[:, None]) - r[:, None]
    n_ok = ok.sum(1)
    rms = np.sqrt(np.where(ok, resid**2, 0).sum(1) / np.maximum(n_ok, 1))
    coverage = n_ok / np.maximum(inside.sum(1), 1)
    rim_width = float(np.nanmedian(width)) if np.isfinite(width).any() else np.nan
    return np.column_stack((cx, cy)), r, coverage, rms, gap, rim_width


def _edge_flags(x, y, r, shape, walls, tolerance):
    """Whether each disk is cut by the image border or crosses a wall face (px)."""
    h, w = shape
    cut = (x - r < -tolerance) | (y - r < -tolerance)
    cut |= (x + r > w - 1 + tolerance) | (y + r > h - 1 + tolerance)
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


def mark_edges(grains: pd.DataFrame, shape, scene: Scene, walls=None) -> pd.DataFrame:
    """Grain table with disks beyond a wall face dropped, ``edge`` set (cut by the image
    border or crossing a wall face by more than a tenth of the smallest radius), sorted
    by row then column and ids renumbered 0…n−1. ``walls``: faces in px."""
    x, y, r = (grains[c].to_numpy(dtype=float) for c in ("x_px", "y_px", "r_px"))
    grains = grains[_inside_walls(x, y, walls)].copy()
    x, y, r = (grains[c].to_numpy(dtype=float) for c in ("x_px", "y_px", "r_px"))
    grains["edge"] = _edge_flags(x, y, r, shape, walls, 0.1 * min(scene.radii_px))
    grains = grains.sort_values(["y_px", "x_px"], ignore_index=True)
    grains["id"] = np.arange(len(grains))
    return grains[["id"] + [c for c in grains.columns if c != "id"]]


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


def detect_disks(particle_image: np.ndarray, scene: Scene, *, walls=None) -> pd.DataFrame:
    """Disks of the scene's size classes in a particle image (bright disks, dark gaps).

    ``walls``: inner wall faces in px (``detect_walls``); disks whose centre lies
    beyond a wall are dropped, and disks crossing a wall face are flagged ``edge``.
    Returns the grain table (``photoforce.tables``): id, x_px, y_px, r_px, x, y, r
    (m), size_class, edge, rim_coverage (fraction of rays that saw the rim),
    rim_residual_px (RMS distance of the rim points from the fitted circle), sorted
    by row then column. If the scene gives ``expected_grains`` and the count differs,
    a warning is logged and ``attrs["expected_grains_ok"]`` is False.
    """
    image = as_float_image(particle_image)
    radii = np.asarray(scene.radii_px, dtype=float)
    r_min, r_max = radii.min(), radii.max()
    background, disk, noise = image_levels(image)
    contrast = max(disk - background, 1e-6)
    smooth = cv2.GaussianBlur(image, (0, 0), SMOOTH_PX)
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3) / 8
    # an edge: at least a tenth of the disk/background step per pixel, well above noise
    edge_threshold = max(0.05 * contrast, 5 * noise / SMOOTH_PX)
    cand = _vote_candidates(gx, gy, radii, edge_threshold, image.shape)
    centres, r0 = cand[:, :2], cand[:, 2]
    # coarse fit of every candidate (half the rays), wide window around its class radius
    centres, r, coverage, rms, gap, _ = _refine(image, centres, r0, 0.25 * r_min, edge_threshold,
                                                background, N_RAYS // 2, measure_gap=True)
    good = (np.isfinite(r) & (r > 0.75 * r_min) & (r < 1.25 * r_max)
            & (coverage >= 0.5 * MIN_COVERAGE))
    centres, r, score = centres[good], r[good], (coverage / (1.0 + rms))[good]
    keep = _distinct(np.column_stack((centres, r)), score, 1.0)
    centres, r = centres[keep], r[keep]
    # fine fit: all rays, narrow window, the gap level measured by the coarse fit
    centres, r, coverage, rms, _, rim_width = _refine(image, centres, r, max(3.0, 0.1 * r_min),
                                                      edge_threshold, gap)
    h, w = image.shape
    good = (np.isfinite(r) & (r > 0.75 * r_min) & (r < 1.25 * r_max) & (coverage >= MIN_COVERAGE)
            & (rms <= max(MAX_RESIDUAL * r_min, 0.75))
            & (centres[:, 0] >= 0) & (centres[:, 0] <= w - 1)
            & (centres[:, 1] >= 0) & (centres[:, 1] <= h - 1))
    centres, r, coverage, rms = centres[good], r[good], coverage[good], rms[good]
    sel = _resolve_overlaps(centres, r, coverage / (1.0 + rms), MAX_OVERLAP * r_min)
    x, y, r, coverage, rms = centres[sel, 0], centres[sel, 1], r[sel], coverage[sel], rms[sel]
    classes = np.argmin(np.abs(r[:, None] - radii[None, :]), axis=1)
    names = np.array([c.name for c in scene.size_classes])
    mpp = scene.meters_per_pixel
    grains = pd.DataFrame({
        "x_px": x, "y_px": y, "r_px": r,
        "x": x * mpp, "y": y * mpp, "r": r * mpp,
        "size_class": names[classes],
        "edge": False,
        "rim_coverage": coverage,
        "rim_residual_px": rms,
    })
    grains = mark_edges(grains, image.shape, scene, walls)
    grains.attrs["rim_width_px"] = rim_width
    if scene.expected_grains is not None:
        grains.attrs["expected_grains_ok"] = len(grains) == scene.expected_grains
        if len(grains) != scene.expected_grains:
            log.warning("detect_disks: found %d disks, the scene expects %d (%s)",
                        len(grains), scene.expected_grains, scene.source)
    return grains


def detect_frame(particle_image: np.ndarray, scene: Scene) -> tuple[pd.DataFrame, dict[str, float]]:
    """Disks and walls of one particle image, in the order they depend on each other.

    The one detection entry point: disks first (their outermost rims bound the bands
    searched for walls), then the walls (only when the scene has walls), then the
    ``edge`` flags against the border and the walls. Returns ``(grains, walls)``;
    ``walls`` is {} for a scene without walls. Raises
    :class:`~photoforce.errors.InputError` naming the scene when no disk of the
    scene's size classes is found.
    """
    grains = detect_disks(particle_image, scene)
    if len(grains) == 0:
        raise InputError(f"no disks of radius {', '.join(f'{r:g}' for r in scene.radii_px)} px "
                         f"found (scene {scene.source})")
    walls = detect_walls(particle_image, scene, grains=grains) if scene.walls else {}
    if walls:
        grains = mark_edges(grains, np.shape(particle_image), scene, walls)
    return grains, walls


def detect_walls(particle_image: np.ndarray, scene: Scene, *, grains=None) -> dict[str, float]:
    """Inner faces (px) of the straight walls: {"left": x, "right": x, "top": y, "bottom": y}.

    ``scene.wall_positions_px``, where the config gives any, are returned as they are;
    a scene without walls gives {}. Otherwise, for each side, the band between the
    image border and the outermost disks (``grains``, detected when None) is searched
    for a straight step: the profile across the band (median along the wall),
    smoothed, must have a step (either sign) well above the noise, else the side
    has no wall in the image and is left out. The face is the innermost strong step
    (at least half the band's strongest) where that lies within a tenth of the
    smallest radius of the outermost disks' tangent line, else that tangent line
    (a wall seen only as a dim band: the disks pressed against it mark its face).
    """
    if not scene.walls:
        return {}
    if scene.wall_positions_px:
        return dict(scene.wall_positions_px)
    image = as_float_image(particle_image)
    if grains is None:
        grains = detect_disks(image, scene)
    if len(grains) == 0:
        return {}
    x, y, r = (grains[c].to_numpy(dtype=float) for c in ("x_px", "y_px", "r_px"))
    _, _, noise = image_levels(image)
    h, w = image.shape
    walls = {}
    # (name, profile along the inward axis from the border, band width, face from index)
    for name, axis, limit, flip, size in (
        ("left", 0, np.min(x - r), False, w), ("right", 0, w - 1 - np.max(x + r), True, w),
        ("top", 1, np.min(y - r), False, h), ("bottom", 1, h - 1 - np.max(y + r), True, h),
    ):
        band = int(np.floor(limit))
        if band < 3:
            continue
        n_band = min(band + 3, size)
        strip = [slice(None), slice(None)]
        strip[1 - axis] = slice(size - n_band, size) if flip else slice(0, n_band)
        profile = np.median(image[tuple(strip)], axis=axis)  # only the band's rows/columns
        profile = profile[::-1] if flip else profile
        prof = cv2.GaussianBlur(profile.astype(np.float64)[None, :], (0, 0),
                                SMOOTH_PX).ravel()
        step = np.abs(np.gradient(prof))  # band + 3 values; faces searched up to band + 1
        if step[: band + 2].max() <= 5 * noise / np.sqrt(image.shape[axis]):
            continue
        strong = [k for k in np.flatnonzero(step[: band + 2] >= 0.5 * step[: band + 2].max())
                  if k > 0 and step[k] >= step[k - 1] and step[k] >= step[k + 1]]
        if not strong:
            continue
        k = strong[-1]
        a, b, c = step[k - 1 : k + 2]
        k += 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c < 0 else 0.0
        if abs(k - limit) > 0.1 * min(scene.radii_px):
            k = limit
        walls[name] = float(size - 1 - k) if flip else float(k)
    return walls
