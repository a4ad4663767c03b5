"""Contacts from geometry, validated by the photoelastic signal.

Candidates: grain pairs whose rims are within a tolerance (centre distance
≤ r_i + r_j + tol, KD-tree) and grains within tol of a straight wall. The
tolerance is derived from the scene's radii and the image's own geometry: the
rim gap that touching looks like in this image (:func:`touching_gap`; soft rims
in a photo make touching disks look several px apart) plus ``tolerance`` (scene
``[detect]``) of the smallest radius (at least ``MIN_TOLERANCE_PX``).

Evidence, on each grain in a small square just inside the contact point (side
``REGION`` of that grain's radius, starting ``RIM_EXCLUDE_PX`` inside the rim):

- the **lit share** (``lit_i``, ``lit_j``; :func:`lit_levels`, :func:`lit_shares`):
  the share of the square's points whose local mean (a box a tenth of the smallest
  radius wide) departs from the grain's own unloaded level — its darkest (dark
  field) or brightest (bright field) local means — by at least ``contact_sigma`` ×
  the noise σ and ``contact_sigma`` × the texture of the flattest grains, that at
  most ``contact_level`` × the frame's fringe amplitude. It does not fall with
  load: resolved fringes, and fringes too dense to resolve (blur, aliasing, the
  source's bandwidth and JPEG wash them out to the mean level I0/2), depart from
  the unloaded level alike. A grain washed out all over is judged against the
  field's own unloaded level where the image shows it (:func:`_unloaded_levels`).
- the gradient-squared G² = |∇I|² of the fringe image (``g2_i``, ``g2_j``; I in
  full-scale fractions, central differences, 1/px²) averaged over the square: the
  classic measure, kept for QC and force ranks; near dense fringes it *falls*
  with load.

A contact side is loaded when its lit share is at least ``contact_share``; a pair
is ``valid`` when both sides are and the rims touch as touching looks in this
image (:func:`contact_gap_limit`): a near-touching pair of loaded grains is lit
on both sides anyway, but its fitted rims are farther apart than touching disks'
(a dark gap of a fraction of a px). Wall contacts are judged by the grain's side
alone (a wall face is located less precisely than a rim, so its gap says less).
The noise σ is that of the gaps beside the grains (:func:`background_noise`), so
what lies farther out (a black border, the room) does not change it. Invalid
candidates stay in the table with their evidence (over-detection is cheaper than
a missed contact: the solver can give a force of zero).

Neither measure tells an unloaded contact from a loaded one on a grain whose
other contacts fill it with fringes; the neighbour's side and the gap test do.
"""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from photoforce.config import Scene
from photoforce.imaging import (
    as_float_image,
    censored_noise,
    difference_noise,
    gradient_squared,
    quantisation_noise,
)
from photoforce.tables import WALL, check_grains

MIN_TOLERANCE_PX = 1.0
NEIGHBOUR_RANK = 3  # a jammed grain touches at least this many neighbours
REGION = 0.3  # side of the evidence square, fraction of the grain's radius
RIM_EXCLUDE_PX = 1.5  # the square starts this far inside the rim (the disk outline)
GAP_SIGMA_FLOOR_PX = 0.02  # the spread is at least this (sub-pixel precision of a rim fit)
GAP_RING = 0.25  # noise is judged in the gaps up to this fraction of the smallest radius out
IQR_TO_SIGMA = 1.349  # interquartile range of a normal distribution per unit σ
DISK_RINGS = 8  # a grain's levels are sampled on this many rings (about 200 points)
SQUARE_SAMPLES = 12  # an evidence square's lit share is judged on this many points a side
_WALL_BETA = {"left": np.pi, "right": 0.0, "top": -np.pi / 2, "bottom": np.pi / 2}


def _disk_mask(shape, x, y, r, grow):
    """uint8 mask of the disks (px arrays x, y, r) grown by ``grow`` px (may be negative)."""
    mask = np.zeros(shape, np.uint8)
    for cx, cy, cr in zip(x, y, r, strict=True):
        radius = int(np.ceil(cr + grow))
        if radius > 0:
            cv2.circle(mask, (int(round(cx)), int(round(cy))), radius, 1, -1)
    return mask


def _gap_mask(shape, x, y, r) -> np.ndarray:
    """The gaps beside the grains (px arrays x, y, r): pixels outside every grain grown by
    2 px and within ``GAP_RING`` of the smallest radius (at least 3 px) beyond some grain's
    grown rim."""
    x, y, r = (np.asarray(v, dtype=float) for v in (x, y, r))
    ring = max(3.0, GAP_RING * float(np.min(r))) if len(r) else 0.0
    return (_disk_mask(shape, x, y, r, 2.0) == 0) & (_disk_mask(shape, x, y, r, 2.0 + ring) == 1)


def background_noise(image: np.ndarray, x, y, r, *, gaps=None, floor=None,
                     censored: bool = False) -> float:
    """Noise σ (full-scale fraction) of the image in the gaps between the grains.

    Robust (MAD) spread of pixel-to-pixel differences over √2, at least the
    quantisation noise, over pixel pairs that both lie outside every grain grown by
    2 px and within ``GAP_RING`` of the smallest radius (at least 3 px) beyond some
    grain's grown rim: the gaps of the packing, where there is no stress, only noise.
    What lies farther out (a black border, the room beside the packing) is left out.
    Falls back to the whole image where the gaps hold under 100 pixel pairs. ``gaps``:
    that mask, ``floor``: the quantisation noise, where the caller has them already.
    ``censored``: at least the noise that the clipped gap pixels hide
    (:func:`censored_noise`: what a fit's residual meets in the lit pixels, where the
    camera does not clip).
    """
    floor = quantisation_noise(image) if floor is None else floor
    image = as_float_image(image)
    free = _gap_mask(image.shape, x, y, r) if gaps is None else gaps
    pairs = free[:, 1:] & free[:, :-1]
    diff = np.diff(image, axis=1)[pairs]
    if diff.size < 100:
        diff, free = np.diff(image, axis=1).ravel(), np.ones(image.shape, bool)
    sigma = difference_noise(diff, floor)
    return max(sigma, censored_noise(image[free])) if censored else sigma



def nearest_gaps(a, b, gap, n, rank=NEIGHBOUR_RANK) -> np.ndarray:
    """Each grain's ``rank`` smallest rim gaps (px), an (m, rank) array, ascending per row,
    over the m grains with at least ``rank`` neighbours among the pairs a, b (gaps ``gap``).
    """
    grain = np.concatenate((a, b)).astype(int)
    gaps = np.concatenate((gap, gap)).astype(float)
    order = np.lexsort((gaps, grain))
    grain, gaps = grain[order], gaps[order]
    first = np.searchsorted(grain, np.arange(n))
    count = np.bincount(grain, minlength=n)
    rows = np.flatnonzero(count >= rank)
    return gaps[first[rows, None] + np.arange(rank)[None, :]].reshape(len(rows), rank)


def touching_gap(a, b, gap, n) -> float:
    """Rim gap (px, ≥ 0) that touching looks like: median over grains of their
    ``NEIGHBOUR_RANK``-th smallest gap to a neighbour (pairs a, b with gaps ``gap``).

    A grain of a jammed packing touches at least three neighbours, so this is a gap
    between touching disks as the detection sees them (0 if too few grains).
    """
    ranked = nearest_gaps(a, b, gap, n)
    return max(float(np.median(ranked[:, -1])), 0.0) if len(ranked) else 0.0


def contact_gap_limit(a, b, gap, n, k_gap=4.0) -> tuple[float, float, float]:
    """Largest rim gap (px) a real contact shows in this image: (limit, centre, spread).

    The gaps of every grain to its ``NEIGHBOUR_RANK`` nearest neighbours are, in a
    jammed packing, mostly gaps of touching disks as the detection sees them: their
    median is the touching gap, their robust (MAD) spread the scatter of the fitted
    rims (and of the overlaps under load; at least ``GAP_SIGMA_FLOOR_PX``). A pair
    farther apart than median + ``k_gap`` spreads (scene ``[detect] gap_sigma``) is a
    near miss: a dark gap is seen between the rims. Without enough grains the limit is
    +inf (no gap test).
    """
    ranked = nearest_gaps(a, b, gap, n).ravel()
    if ranked.size < 3 * NEIGHBOUR_RANK:
        return np.inf, np.nan, np.nan
    centre = float(np.median(ranked))
    spread = max(1.4826 * float(np.median(np.abs(ranked - centre))), GAP_SIGMA_FLOOR_PX)
    return centre + k_gap * spread, centre, spread


def _region_means(cum, shape, cx, cy, r, beta):
    """Mean of an image (its integral ``cum``) over the evidence square on each grain
    (centre cx, cy, radius r px) inside angle β; NaN where the square leaves the image."""
    h, w = shape
    side = np.maximum(REGION * r, 3.0)
    depth = RIM_EXCLUDE_PX + side / 2  # square centre, inward from the rim
    sx = cx + (r - depth) * np.cos(beta)
    sy = cy + (r - depth) * np.sin(beta)
    x0 = np.clip(np.rint(sx - side / 2), 0, w).astype(int)
    x1 = np.clip(np.rint(sx + side / 2) + 1, 0, w).astype(int)
    y0 = np.clip(np.rint(sy - side / 2), 0, h).astype(int)
    y1 = np.clip(np.rint(sy + side / 2) + 1, 0, h).astype(int)
    area = (x1 - x0) * (y1 - y0)
    total = cum[y1, x1] - cum[y0, x1] - cum[y1, x0] + cum[y0, x0]
    return np.where(area > 0, total / np.maximum(area, 1), np.nan)


def _sample(image, xs, ys):
    """Bilinear samples of an image at points (n, m) px; NaN outside the image."""
    h, w = image.shape
    values = np.empty(xs.shape, np.float32)
    flat_x, flat_y = xs.reshape(1, -1).astype(np.float32), ys.reshape(1, -1).astype(np.float32)
    for a in range(0, flat_x.shape[1], 30000):  # remap maps stay below 32767 px a side
        b = min(a + 30000, flat_x.shape[1])
        values.reshape(-1)[a:b] = cv2.remap(image, flat_x[:, a:b], flat_y[:, a:b],
                                            cv2.INTER_LINEAR,
                                            borderMode=cv2.BORDER_REPLICATE)[0]
    outside = (xs < 0) | (xs > w - 1) | (ys < 0) | (ys > h - 1)
    return np.where(outside, np.nan, values)


def _row_quantiles(samples, qs):
    """Quantiles ``qs`` (lower values, no interpolation) of each row's finite samples:
    (n, len(qs)), NaN for a row without any."""
    ordered = np.sort(samples, axis=1)  # NaN last
    count = np.isfinite(samples).sum(axis=1)
    idx = np.floor(np.outer(np.maximum(count - 1, 0), qs)).astype(int)
    out = np.take_along_axis(ordered, idx, axis=1).astype(float)
    out[count == 0] = np.nan
    return out


def _disk_points(rings=DISK_RINGS):
    """Unit-disk sample points, about evenly spread: rings of radius (k + ½)/rings with
    points in proportion to their circumference. Returns (u, v), each (m,)."""
    u, v = [], []
    for k in range(rings):
        rho = (k + 0.5) / rings
        angle = np.linspace(0, 2 * np.pi, max(6, int(round(2 * np.pi * (k + 0.5)))),
                            endpoint=False)
        u.append(rho * np.cos(angle))
        v.append(rho * np.sin(angle))
    return np.concatenate(u), np.concatenate(v)


def _square_points(cx, cy, r, beta, m=SQUARE_SAMPLES):
    """Sample points (n, m²) px of each evidence square (:func:`_region_means`'s square)."""
    side = np.maximum(REGION * r, 3.0)
    depth = RIM_EXCLUDE_PX + side / 2
    sx = cx + (r - depth) * np.cos(beta)
    sy = cy + (r - depth) * np.sin(beta)
    offs = (np.arange(m) + 0.5) / m - 0.5
    du, dv = (g.ravel() for g in np.meshgrid(offs, offs))
    return sx[:, None] + side[:, None] * du, sy[:, None] + side[:, None] * dv


def _unloaded_levels(local, x, y, r, dark, gap_level, opts):
    """Each grain's unloaded level in the local-mean image, the frame's 1st and 99th
    percentile of grain local means (lo, hi) and the texture of the flattest grains.

    Each grain is sampled at about 200 points inside r − 2 px (:func:`_disk_points`).
    Its unloaded level is the ``opts.unloaded_quantile`` (``[detect]``) of its samples
    from the dark end (dark field) or the bright end. A grain washed out all over is
    judged against the field's own unloaded level instead: in a dark field, lo (the
    extinction is uniform), where the grain's level is ``opts.washed`` A above it; in a
    bright field, the gaps' level, where the gaps show the full light (as bright as the
    brightest grains) and the grain's level is ``opts.washed`` A below it (a bright
    field behind dark gaps says nothing: a dim disk is not told from a washed-out one).
    The texture is the ``opts.flat_quantile`` of the grains' robust spreads.
    """
    u, v = _disk_points()
    inner = np.maximum(r - 2.0, 1.0)[:, None]
    samples = _sample(local, x[:, None] + inner * u, y[:, None] + inner * v)
    finite = samples[np.isfinite(samples)]
    lo, hi = np.percentile(finite, [1, 99]) if finite.size else (0.0, 0.0)
    quantile = opts.unloaded_quantile if dark else 1 - opts.unloaded_quantile
    q = _row_quantiles(samples, (quantile, 0.25, 0.75))
    amplitude = hi - lo
    if dark:
        refs = np.where(q[:, 0] - lo > opts.washed * amplitude, lo, q[:, 0])
    elif gap_level >= hi - opts.washed * amplitude:
        refs = np.where(gap_level - q[:, 0] > opts.washed * amplitude, gap_level, q[:, 0])
    else:
        refs = q[:, 0]
    spread = (q[:, 2] - q[:, 1]) / IQR_TO_SIGMA  # robust σ of each grain's local means
    texture = float(np.nanpercentile(spread, opts.flat_quantile * 100)) if len(x) else 0.0
    return refs, lo, hi, texture


def lit_levels(fringe_image: np.ndarray, x, y, r, scene: Scene, noise: float, *,
               gaps=None) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """The local-mean image, each grain's unloaded level and the lit threshold τ.

    ``x, y, r``: grains in px; ``noise``: σ of the fringe image (full-scale fraction).
    The local mean is a box of a tenth of the smallest radius (at least 3 px). A pixel of
    grain k is lit when its local mean departs from grain k's unloaded level
    (:func:`_unloaded_levels`) by at least τ = max(contact_sigma σ, min(contact_sigma t,
    contact_level A)): t the texture of the flattest grains (the ``flat_quantile`` of
    the grains' robust spreads of local means), A the frame's fringe amplitude (1st to
    99th percentile of all grains' local means). ``gaps``: the gaps' mask
    (:func:`background_noise`) where the caller has it. Returns the local-mean image,
    the levels (n,) and {"lit_threshold": τ, "fringe_amplitude": A, "texture": t}.
    """
    image = as_float_image(fringe_image)
    x, y, r = (np.asarray(v, dtype=float) for v in (x, y, r))
    box = max(3, int(0.1 * float(np.min(r))) | 1)
    local = cv2.blur(image, (box, box))
    gaps = local[_gap_mask(image.shape, x, y, r) if gaps is None else gaps]
    gap_level = float(np.median(gaps[::max(1, gaps.size // 250_000)])) if gaps.size else np.nan
    refs, lo, hi, texture = _unloaded_levels(local, x, y, r, scene.polariscope.endswith("dark"),
                                             gap_level, scene.detect)
    k = scene.detect.contact_sigma
    tau = max(k * noise, min(k * texture, scene.detect.contact_level * (hi - lo)))
    return local, refs, {"lit_threshold": float(tau), "fringe_amplitude": float(hi - lo),
                         "texture": texture}


def lit_shares(local, refs, tau, x, y, r, beta) -> np.ndarray:
    """Share of each evidence square (grain centre x, y, radius r px, angle β; arrays) that
    is lit (:func:`lit_levels`), from ``SQUARE_SAMPLES``² points; NaN outside the image."""
    xs, ys = _square_points(x, y, r, beta)
    samples = _sample(local, xs, ys)
    lit = np.abs(samples - np.asarray(refs)[:, None]) >= tau
    inside = np.isfinite(samples)
    with np.errstate(invalid="ignore"):
        return np.where(inside.any(axis=1), (lit & inside).sum(1) / inside.sum(1), np.nan)


def _pair_candidates(x, y, r, tol):
    """Grain pairs (a, b) within ``tol`` px of touching: indices, centre distance, angle."""
    pos = np.column_stack((x, y))
    reach = 2 * r.max() + max(r.min(), MIN_TOLERANCE_PX)
    pairs = cKDTree(pos).query_pairs(reach, output_type="ndarray")
    a, b = (pairs[:, 0], pairs[:, 1]) if len(pairs) else (np.zeros(0, int), np.zeros(0, int))
    d = np.hypot(x[b] - x[a], y[b] - y[a])
    return a, b, d


def _wall_candidates(x, y, r, walls, tol):
    """Grain–wall candidates: grain index, wall name, β (rad), gap (px), foot x, y (px)."""
    rows = []
    for name, face in (walls or {}).items():
        if name in ("left", "right"):
            dist = (x - face) if name == "left" else (face - x)
        else:
            dist = (y - face) if name == "top" else (face - y)
        for k in np.flatnonzero(dist - r <= tol):
            foot = (face, y[k]) if name in ("left", "right") else (x[k], face)
            rows.append((k, name, _WALL_BETA[name], dist[k] - r[k], *foot))
    columns = ("k", "wall", "beta", "gap", "x", "y")
    return pd.DataFrame(rows, columns=columns).astype({"k": int, "beta": float, "gap": float,
                                                       "x": float, "y": float})


def find_contacts(grains: pd.DataFrame, fringe_image: np.ndarray, scene: Scene, *,
                  walls: dict[str, float] | None = None) -> pd.DataFrame:
    """Directed contact table (``photoforce.tables``, no forces yet) with evidence.

    Parameters
    ----------
    grains
        Grain table with x_px, y_px, r_px (``detect.detect_disks``).
    fringe_image
        The fringe image (counts or full-scale fractions).
    scene
        Radii (px), polariscope, ``[detect]`` thresholds, scale (m/px).
    walls
        Wall faces in px (``detect.detect_walls``).

    Returns
    -------
    pandas.DataFrame
        contact_id, i, j (or WALL), wall, beta (rad, from i's centre, +x towards +y),
        x_px, y_px, x, y (contact point: the middle of the gap/overlap on the line of
        centres, or the foot on the wall face), gap_px (rim-to-rim distance, < 0 for
        overlap), lit_i, lit_j (lit share of i's and j's evidence square; NaN for a
        wall), g2_i, g2_j (mean G² there, 1/px²), valid (bool). ``attrs``: noise (σ),
        g2_noise (σ², the G² of pure noise, 1/px²), lit_threshold (τ), fringe_amplitude,
        contact_share, gap_touching_px, gap_spread_px and gap_limit_px
        (:func:`contact_gap_limit`; a valid pair has gap_px ≤ the limit).
    """
    check_grains(grains, "find_contacts grains")
    opts = scene.detect
    ids = grains["id"].to_numpy()
    x, y, r = (grains[c].to_numpy(dtype=float) for c in ("x_px", "y_px", "r_px"))
    a, b, d = _pair_candidates(x, y, r, 0.0)
    gap_all = d - r[a] - r[b]
    tol = touching_gap(a, b, gap_all, len(x)) + max(
        opts.tolerance * min(scene.radii_px), MIN_TOLERANCE_PX)
    gap_limit, gap_touch, gap_spread = contact_gap_limit(a, b, gap_all, len(x), opts.gap_sigma)
    near = d <= r[a] + r[b] + tol
    a, b, d = a[near], b[near], d[near]
    beta_ab = np.arctan2(y[b] - y[a], x[b] - x[a])
    gap = d - r[a] - r[b]
    wall = _wall_candidates(x, y, r, walls, tol)
    wg = wall["k"].to_numpy()

    image = as_float_image(fringe_image)
    gaps = _gap_mask(image.shape, x, y, r)
    noise = background_noise(image, x, y, r, gaps=gaps, floor=quantisation_noise(fringe_image))
    local, refs, levels = lit_levels(image, x, y, r, scene, noise, gaps=gaps)
    g2_cum = cv2.integral(gradient_squared(image).astype(np.float64))
    sides = ((a, beta_ab), (b, beta_ab + np.pi), (wg, wall["beta"].to_numpy()))
    evidence = {
        "lit": [lit_shares(local, refs[k], levels["lit_threshold"], x[k], y[k], r[k], beta)
                for k, beta in sides],
        "g2": [_region_means(g2_cum, image.shape, x[k], y[k], r[k], beta) for k, beta in sides],
    }
    loaded = [share >= opts.contact_share for share in evidence["lit"]]
    valid_pair = loaded[0] & loaded[1] & (gap <= gap_limit)

    along = r[a] + gap / 2
    pair_rows = _directed_pairs(ids[a], ids[b], beta_ab, x[a] + along * np.cos(beta_ab),
                                y[a] + along * np.sin(beta_ab), gap, evidence, valid_pair)
    wall_rows = pd.DataFrame({
        "contact_id": len(a) + np.arange(len(wg)),
        "i": ids[wg], "j": WALL, "wall": wall["wall"].astype(str), "beta": wall["beta"],
        "x_px": wall["x"], "y_px": wall["y"], "gap_px": wall["gap"],
        "lit_i": evidence["lit"][2], "lit_j": np.nan,
        "g2_i": evidence["g2"][2], "g2_j": np.nan, "valid": loaded[2],
    })
    table = pd.concat([t for t in (pair_rows, wall_rows) if len(t)] or [pair_rows],
                      ignore_index=True)
    mpp = scene.meters_per_pixel
    table.insert(7, "x", table["x_px"] * mpp)
    table.insert(8, "y", table["y_px"] * mpp)
    table = table.sort_values(["contact_id", "i"], ignore_index=True)
    table = table.astype({"contact_id": int, "i": int, "j": int, "valid": bool})
    table.attrs.update(noise=noise, g2_noise=noise**2, contact_share=opts.contact_share,
                       gap_touching_px=gap_touch, gap_spread_px=gap_spread,
                       gap_limit_px=gap_limit, **levels)
    return table


def _directed_pairs(i, j, beta, px, py, gap, evidence, valid) -> pd.DataFrame:
    """Both rows (i, j) and (j, i) of each grain pair, with evidence per side."""
    cid = np.arange(len(i))
    both = lambda u, v: np.concatenate((u, v))  # noqa: E731
    lit_i, lit_j, _ = evidence["lit"]
    g2_i, g2_j, _ = evidence["g2"]
    return pd.DataFrame({
        "contact_id": both(cid, cid), "i": both(i, j), "j": both(j, i), "wall": "",
        "beta": np.angle(np.exp(1j * both(beta, beta + np.pi))),
        "x_px": both(px, px), "y_px": both(py, py), "gap_px": both(gap, gap),
        "lit_i": both(lit_i, lit_j), "lit_j": both(lit_j, lit_i),
        "g2_i": both(g2_i, g2_j), "g2_j": both(g2_j, g2_i), "valid": both(valid, valid),
    })
