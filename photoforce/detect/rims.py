"""Rim fits: rim points along rays from candidate centres, and robust circle fits.

Along each ray the rim is a half-level crossing of the profile (linear
interpolation between samples): where the profile falls through the half level
between the disk's own level and the gap level, steeply, with a drop that reaches
from the disk towards the gap level. A plain disk's rim (a particle image) is the
first such crossing from the inside; the circle is an algebraic fit, refitted once
without outliers. With ``local`` (the single layout: fringes and shading inside the
disks) the levels are judged ray by ray and a ray may show two crossings: the first
and the outermost one (the rim of a disk whose dark fringes cross the half level
inside it). Both are kept; where a disk's rays disagree, a consensus circle (the
three-point circle, over a fixed set of ray triples, that most rays agree with)
says which one is the rim on each ray, and rays that agree with neither (a
neighbour, an occluding bar, a drawn marker) are dropped before the final fit.

Pixel (row, col) has its centre at (x, y) = (col, row); angles from +x towards +y.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

N_RAYS = 72  # rays per rim fit
PAD_PX = 3.0  # px sampled beyond the window to judge the levels on each side
N_TRIPLES = 48  # ray triples tried by the consensus fit


@dataclass(frozen=True)
class RimTest:
    """What a rim crossing must show: a ``slope`` (full-scale fraction per px) at the
    crossing, and a disk level at least ``step`` (full-scale fraction) above the gap;
    with per-ray levels, where candidates are sought (``low`` of the way from the gap to
    the disk's level) and how near a consensus circle its points lie (``inlier_px``, or
    1 % of the radius where that is more)."""

    slope: float
    step: float
    low: float = 0.25
    inlier_px: float = 1.0

    def reach(self, radius):
        """Consensus inlier distance (px) for disks of ``radius`` (px, array)."""
        return np.maximum(self.inlier_px, 0.01 * np.asarray(radius))


@dataclass
class RimFit:
    """One rim fit of n disks: centres (n, 2) and radii (px), rim coverage (share of
    in-image rays that saw the rim), RMS residual (px), the gap level (full-scale
    fraction) and the rim width (px: median over rays of the half step's drop over
    the slope at the crossing)."""

    centres: np.ndarray
    radii: np.ndarray
    coverage: np.ndarray
    rms: np.ndarray
    gap: float
    rim_width: float


def _profiles(image, centres, radii, offsets, n_rays, bounds):
    """Samples along rays: profiles, x, y (n, rays, S) and ``inside`` (n, rays).

    All rays of all disks are sampled in one ``cv2.remap`` per 30 000 disks (remap
    maps stay below 32 767 px a side). ``inside``: both ends of the ray lie in
    ``bounds`` (row0, row1, col0, col1: the image less its padding).
    """
    n, n_s = len(centres), offsets.size
    theta = np.linspace(0, 2 * np.pi, n_rays, endpoint=False)
    cos, sin = np.cos(theta).astype(np.float32), np.sin(theta).astype(np.float32)
    dist = (radii[:, None, None] + offsets[None, None, :]).astype(np.float32)  # (n, 1, S)
    xs = (centres[:, 0, None, None].astype(np.float32) + dist * cos[None, :, None]).reshape(n, -1)
    ys = (centres[:, 1, None, None].astype(np.float32) + dist * sin[None, :, None]).reshape(n, -1)
    prof = np.empty((n, n_rays * n_s), np.float32)
    for a in range(0, n, 30000):
        b = min(a + 30000, n)
        prof[a:b] = cv2.remap(image, xs[a:b], ys[a:b], cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
    shape3 = (n, n_rays, n_s)
    xs, ys = xs.reshape(shape3), ys.reshape(shape3)
    r0, r1, c0, c1 = bounds
    inside = np.ones((n, n_rays), bool)
    for end in (0, n_s - 1):  # a ray is a segment: both ends in the image
        inside &= ((xs[:, :, end] >= c0) & (xs[:, :, end] <= c1 - 1)
                   & (ys[:, :, end] >= r0) & (ys[:, :, end] <= r1 - 1))
    return prof.reshape(shape3), inside, cos, sin


def _local_half(prof, i, j, k, gap, m):
    """Per candidate crossing (disk i, ray j, sample k) of a low threshold: the local level
    (brightest of the ``m`` samples inside it and itself), its half level with the gap, and
    the last crossing of that half level at or before k + 1 (``ok`` False where none)."""
    n_s = prof.shape[2]
    idx = np.clip(k[:, None] + np.arange(-m, 2), 0, n_s - 1)
    w = prof[i[:, None], j[:, None], idx]
    local = w[:, :m + 1].max(axis=1)
    half = 0.5 * (local + gap)
    above = w >= half[:, None]
    cross = above[:, :-1] & ~above[:, 1:]
    last = m - np.argmax(cross[:, ::-1], axis=1)
    return idx[np.arange(len(k)), last], local, half, cross.any(axis=1)


def _crossings(prof, level, gap, test, step, k_pad, local):
    """First and outermost qualifying rim crossing per ray.

    Candidates are the falling crossings of the half level between the disk's level and
    the gap; with ``local`` (fringes and shading inside the disks), of the level
    ``test.low`` of the way from the gap to the disk's level, each then moved to the half level
    between the gap and the brightest of the ``2 PAD_PX`` inside it: the rim's own step,
    not the shading before it. A crossing between samples k and k + 1 qualifies when the
    slope there is at least ``test.slope``, the step (disk level less gap level) at least
    ``test.step``, and the drop from ``k_pad`` samples inside it to the darkest of the
    ``k_pad + 1`` samples beyond it at least half the step.
    Returns the fractional sample index ``edge`` (n, rays, 2), ``found`` (n, rays), and
    per crossing the slope, that darkest value and the step (n, rays, 2).
    """
    n, n_rays, n_s = prof.shape
    frac_level = test.low if local else 0.5
    threshold = (gap + frac_level * (level - gap)).astype(np.float32)[..., None]  # (n, 1, 1)
    above = prof >= threshold
    i, j, k = np.nonzero(above[:, :, k_pad:n_s - k_pad - 1] & ~above[:, :, k_pad + 1:n_s - k_pad])
    k = k + k_pad
    lev, half = level[i, 0], threshold[i, 0, 0]
    if local:
        k, lev, half, found = _local_half(prof, i, j, k, gap, 2 * k_pad)
        keep = found & (k >= k_pad) & (k < n_s - k_pad - 1)
        i, j, k, lev, half = (v[keep] for v in (i, j, k, lev, half))
    p0, p1 = prof[i, j, k], prof[i, j, k + 1]
    slope = (p0 - p1) / step
    outer = np.min(prof[i[:, None], j[:, None], k[:, None] + np.arange(k_pad + 1)], axis=1)
    good = ((slope >= test.slope) & (lev - gap >= test.step)
            & (prof[i, j, k - k_pad] - outer >= 0.5 * (lev - gap)))
    i, j, k, p0, p1, slope, outer, lev, half = (
        v[good] for v in (i, j, k, p0, p1, slope, outer, lev, half))
    frac = np.clip((p0 - half) / np.maximum(p0 - p1, 1e-9), 0.0, 1.0)
    ray = i * n_rays + j  # nonzero's order: by ray, then by sample (first to outermost)
    found = np.zeros(n * n_rays, bool)
    found[ray] = True
    rays, first = np.unique(ray, return_index=True)
    last = ray.size - 1 - np.unique(ray[::-1], return_index=True)[1]
    edge, sl, out, drop = (np.zeros((n * n_rays, 2), np.float32) for _ in range(4))
    for col, pick in ((0, first), (1, last)):
        edge[rays, col] = (k + frac)[pick]
        sl[rays, col] = slope[pick]
        out[rays, col] = outer[pick]
        drop[rays, col] = (lev - gap)[pick]
    shape = (n, n_rays, 2)
    return (edge.reshape(shape), found.reshape(n, n_rays), sl.reshape(shape),
            out.reshape(shape), drop.reshape(shape))


def rim_points(image, centres, radii, half_window, test, gap, bounds,
               n_rays=N_RAYS, step=0.5, measure_gap=False, local=False):
    """Candidate rim points along rays (module docstring, :func:`_crossings`).

    Samples lie ``step`` px apart, ``half_window`` + ``PAD_PX`` either side of each
    radius. The disk's own level is the median over its rays of the innermost sample
    (well inside the rim); with ``local`` (fringes cross the disks) of each ray's
    brightest sample inside the radius. Returns x, y (n, rays, 2: first and outermost
    crossing), ``ok`` (n, rays, 2), ``inside`` (n, rays), the gap level (with
    ``measure_gap``: the median over the ok rays of the darkest point within ``PAD_PX``
    beyond the first crossing, most rays of a packing face a gap; with ``local`` the
    lower quartile beyond the outermost one; else ``gap``) and the
    rim width (n, rays, 2; px, NaN where not ok: the half step's drop over the slope at
    the crossing).
    """
    k_pad = int(round(PAD_PX / step))
    offsets = np.arange(-half_window - PAD_PX, half_window + PAD_PX + step / 2, step)
    prof, inside, cos, sin = _profiles(image, centres, radii, offsets, n_rays, bounds)
    inner = prof[:, :, : offsets.size // 2].max(axis=2) if local else prof[:, :, 0]
    level = np.median(inner, axis=1)[:, None]  # (n, 1)
    edge, found, slope, outer, drop = _crossings(prof, level, gap, test, step,
                                                 k_pad, local)
    ok = np.repeat((found & inside)[..., None], 2, axis=2)
    if measure_gap and ok[..., 0].any():
        # local: the outermost crossings, and the lower quartile (rays that run into a
        # neighbour's fringes find brighter values beyond, never darker ones)
        beyond = outer[..., 1 if local else 0][ok[..., 0]]
        gap = float(np.percentile(beyond, 25) if local else np.median(beyond))
    r_edge = radii[:, None, None] + offsets[0] + edge * step
    width = np.where(ok, 0.5 * drop / np.maximum(slope, 1e-9), np.nan)
    return (centres[:, 0, None, None] + r_edge * cos[None, :, None],
            centres[:, 1, None, None] + r_edge * sin[None, :, None], ok, inside, gap, width)


def fit_circles(x, y, ok):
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
        solvable = good & (np.abs(np.linalg.det(a)) > 1e-12)
        sol[solvable] = np.linalg.solve(a[solvable], b[solvable][..., None])[..., 0]
    cx, cy = x0 - sol[:, 0] / 2, y0 - sol[:, 1] / 2
    r = np.sqrt(np.maximum(sol[:, 0] ** 2 / 4 + sol[:, 1] ** 2 / 4 - sol[:, 2], 0))
    return cx, cy, r


def _triples(n_rays, count, seed=0):
    """``count`` fixed ray triples spread round the circle (about 120° apart)."""
    rng = np.random.default_rng(seed)
    a = rng.integers(0, n_rays, count)
    spread = n_rays / 3
    b = (a + np.round(spread * rng.uniform(0.7, 1.3, count))).astype(int) % n_rays
    c = (a + np.round(2 * spread * rng.uniform(0.85, 1.15, count))).astype(int) % n_rays
    return np.stack((a, b, c), axis=1)


def _circle3(p):
    """Circles through three points p (..., 3, 2): centres (..., 2), radii (nan if collinear)."""
    ax, ay, bx, by, cx, cy = (p[..., k, j] for k in range(3) for j in range(2))
    d = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
    return np.stack((ux, uy), -1), np.hypot(ax - ux, ay - uy)


def consensus(x, y, ok, r_range, test):
    """One rim point per ray, chosen by the circle most rays agree with.

    ``x, y, ok``: (n, rays, 2) candidate points (first, outermost crossing). Each
    fixed ray triple, with the first or the outermost crossings, gives a circle (radius
    within ``r_range``); the one with the most rays having a candidate within
    ``test.reach`` wins. Returns x, y (n, rays),
    ``ok`` (n, rays) and which candidate was taken: per ray the one nearest that circle,
    where within three times that reach (the final fit trims the outliers further).
    Disks without a usable triple keep their first crossings.
    """
    parts = [_consensus_block(x[a:a + 512], y[a:a + 512], ok[a:a + 512], r_range, test)
             for a in range(0, len(x), 512)]  # blocks bound the (n, T, rays, 2) arrays
    return tuple(np.concatenate(p) for p in zip(*parts, strict=True))


def _consensus_block(x, y, ok, r_range, test):
    """:func:`consensus` of one block of disks."""
    n, n_rays, _ = x.shape
    tri = _triples(n_rays, N_TRIPLES)
    pts = np.stack((x, y), -1)  # (n, rays, 2, 2)
    best_n = np.zeros(n, int)
    best_c, best_r = np.full((n, 2), np.nan), np.full(n, np.nan)
    for which in (0, 1):
        p = pts[:, tri, which]  # (n, T, 3, 2)
        usable = ok[:, tri, which].all(-1)
        centre, radius = _circle3(p)
        usable &= np.isfinite(radius) & (radius >= r_range[0]) & (radius <= r_range[1])
        d = np.abs(np.hypot(pts[:, None, :, :, 0] - centre[:, :, None, None, 0],
                            pts[:, None, :, :, 1] - centre[:, :, None, None, 1])
                   - radius[:, :, None, None])  # (n, T, rays, 2)
        reach = test.reach(radius)[:, :, None, None]
        votes = ((d <= reach) & ok[:, None]).any(-1).sum(-1)
        votes = np.where(usable, votes, -1)
        k = np.argmax(votes, axis=1)
        top = votes[np.arange(n), k]
        better = top > best_n
        best_n = np.where(better, top, best_n)
        best_c[better] = centre[better, k[better]]
        best_r[better] = radius[better, k[better]]
    found = best_n >= 3
    d = np.abs(np.hypot(x - best_c[:, None, None, 0], y - best_c[:, None, None, 1])
               - best_r[:, None, None])
    d = np.where(ok, d, np.inf)
    pick = np.argmin(d, axis=2)  # (n, rays)
    near = np.take_along_axis(d, pick[..., None], 2)[..., 0]
    reach = 3 * test.reach(best_r)[:, None]  # the final fit trims further
    pick = np.where(found[:, None], pick, 0)
    keep = np.where(found[:, None], near <= reach, ok[..., 0])
    take = lambda a: np.take_along_axis(a, pick[..., None], 2)[..., 0]  # noqa: E731
    return take(x), take(y), keep, pick


def _choose(x, y, ok, width, r_range, test, robust):
    """One candidate per ray: the first crossing, unless ``robust`` and the disk's rays
    disagree (two crossings more than half a px apart, or first crossings off a circle by
    more than the consensus reach): then the :func:`consensus` choice. Returns x, y, ok,
    width (n, rays)."""
    x0, y0, ok0, w0 = x[..., 0], y[..., 0], ok[..., 0].copy(), width[..., 0]
    cx, cy, r = fit_circles(x0, y0, ok0)
    resid = np.abs(np.hypot(x0 - cx[:, None], y0 - cy[:, None]) - r[:, None])
    rms = np.sqrt(np.where(ok0, resid**2, 0).sum(1) / np.maximum(ok0.sum(1), 1))
    split = np.hypot(x[..., 1] - x0, y[..., 1] - y0) > 0.5
    hard = robust & ((split & ok0).any(1) | ~(rms <= test.reach(r)))
    if hard.any():
        xs, ys, keep, pick = consensus(x[hard], y[hard], ok[hard], r_range, test)
        x0, y0, w0 = x0.copy(), y0.copy(), w0.copy()
        x0[hard], y0[hard], ok0[hard] = xs, ys, keep
        w0[hard] = np.take_along_axis(width[hard], pick[..., None], 2)[..., 0]
    return x0, y0, ok0, w0


def refine(image, centres, radii, half_window, test, gap, bounds, r_range,
           n_rays=N_RAYS, measure_gap=False, local=False) -> RimFit:
    """One rim fit of every disk (module docstring): rim points, one per ray
    (:func:`_choose`; the consensus with ``local``), circle fit, one pass without
    outliers beyond max(3 robust spreads, 1 px), circle fit again. ``test``: a
    :class:`RimTest`; ``r_range``: (min, max) radius (px) a consensus circle may have;
    ``local``: rim levels per ray (:func:`_crossings`)."""
    if len(centres) == 0:
        return RimFit(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), gap, np.nan)
    x, y, ok, inside, gap, width = rim_points(image, centres, radii, half_window,
                                              test, gap, bounds, n_rays,
                                              measure_gap=measure_gap, local=local)
    x, y, ok, width = _choose(x, y, ok, width, r_range, test, local)
    cx, cy, r = fit_circles(x, y, ok)
    resid = np.abs(np.hypot(x - cx[:, None], y - cy[:, None]) - r[:, None])
    fitted = np.isfinite(r)
    spread = np.full(len(x), np.inf)
    spread[fitted] = 1.4826 * np.nanmedian(np.where(ok, resid, np.nan)[fitted], axis=1)
    ok &= resid <= np.maximum(3 * spread, 1.0)[:, None]
    cx, cy, r = fit_circles(x, y, ok)
    resid = np.hypot(x - cx[:, None], y - cy[:, None]) - r[:, None]
    n_ok = ok.sum(1)
    rms = np.sqrt(np.where(ok, resid**2, 0).sum(1) / np.maximum(n_ok, 1))
    coverage = n_ok / np.maximum(inside.sum(1), 1)
    width = np.where(ok, width, np.nan)
    rim_width = float(np.nanmedian(width)) if np.isfinite(width).any() else np.nan
    return RimFit(np.column_stack((cx, cy)), r, coverage, rms, gap, rim_width)
