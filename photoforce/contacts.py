"""Contacts from geometry, validated by the photoelastic signal.

Candidates: grain pairs whose rims are within a tolerance (centre distance
≤ r_i + r_j + tol, KD-tree) and grains within tol of a straight wall. The
tolerance is derived from the scene's radii and the image's own geometry: the
rim gap that touching looks like in this image (:func:`touching_gap`; soft rims
in a photo make touching disks look several px apart) plus ``TOLERANCE`` of the
smallest radius (at least ``MIN_TOLERANCE_PX``).

Evidence: the gradient-squared G² = |∇I|² of the fringe image (I in full-scale
fractions, central differences, 1/px²), averaged over a small square on each
grain just inside the contact point (side ``REGION`` of that grain's radius,
starting ``RIM_EXCLUDE_PX`` inside the rim). A loaded contact concentrates
fringes there. The threshold comes from the image itself: the noise σ of the
fringe image between the grains (:func:`background_noise`) makes a G² of about
σ² (1/px²) where there is no stress; a contact is ``valid`` when G² on both
grains (on the grain, for a wall) exceeds (``K_SIGMA`` σ)² and, for a grain
pair, the rims touch as touching looks in this image (:func:`contact_gap_limit`):
a near-touching pair of loaded grains has G² on both sides anyway, but its fitted
rims are farther apart than touching disks' (a dark gap of a fraction of a px).
Wall contacts are judged by G² alone (a wall face is located less precisely than
a rim, so its gap says less).
Invalid candidates stay in the table with their evidence (over-detection is
cheaper than a missed contact: the solver can give a force of zero).

G² at the contact compared with the same grain's G² elsewhere on its rim does not
tell a contact from a near miss in synthetic packings: strongly loaded contacts
carry fringes too dense to resolve, and their region's G² is often *below* the
grain's rim median (median ratio 0.7 for true contacts, 0.65 for near misses).
"""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from photoforce.config import Scene
from photoforce.imaging import as_float_image, difference_noise, gradient_squared
from photoforce.tables import WALL, check_grains

TOLERANCE = 0.04  # contact gap tolerance beyond the touching gap, fraction of the smallest radius
MIN_TOLERANCE_PX = 1.0
NEIGHBOUR_RANK = 3  # a jammed grain touches at least this many neighbours
REGION = 0.3  # side of the evidence square, fraction of the grain's radius
RIM_EXCLUDE_PX = 1.5  # the square starts this far inside the rim (the disk outline)
K_SIGMA = 3.0  # threshold: G² of a gradient K_SIGMA times the noise σ (per px)
K_GAP = 4.0  # a contact's rim gap is at most the touching gap + K_GAP robust spreads
GAP_SIGMA_FLOOR_PX = 0.02  # the spread is at least this (sub-pixel precision of a rim fit)
_WALL_BETA = {"left": np.pi, "right": 0.0, "top": -np.pi / 2, "bottom": np.pi / 2}


def background_noise(image: np.ndarray, x, y, r) -> float:
    """Noise σ (full-scale fraction) of the image between the grains (px arrays x, y, r).

    Robust (MAD) spread of pixel-to-pixel differences over √2, over pixel pairs that
    both lie outside every grain grown by 2 px (no stress there, only noise).
    """
    image = as_float_image(image)
    mask = np.zeros(image.shape, np.uint8)
    for cx, cy, cr in zip(x, y, r, strict=True):
        cv2.circle(mask, (int(round(cx)), int(round(cy))), int(np.ceil(cr + 2)), 1, -1)
    free = (mask[:, 1:] == 0) & (mask[:, :-1] == 0)
    diff = np.diff(image, axis=1)[free]
    if diff.size < 100:
        diff = np.diff(image, axis=1).ravel()
    return difference_noise(diff)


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


def contact_gap_limit(a, b, gap, n) -> tuple[float, float, float]:
    """Largest rim gap (px) a real contact shows in this image: (limit, centre, spread).

    The gaps of every grain to its ``NEIGHBOUR_RANK`` nearest neighbours are, in a
    jammed packing, mostly gaps of touching disks as the detection sees them: their
    median is the touching gap, their robust (MAD) spread the scatter of the fitted
    rims (and of the overlaps under load; at least ``GAP_SIGMA_FLOOR_PX``). A pair
    farther apart than median + ``K_GAP`` spreads is a near miss: a dark gap is seen
    between the rims. Without enough grains the limit is +inf (no gap test).
    """
    ranked = nearest_gaps(a, b, gap, n).ravel()
    if ranked.size < 3 * NEIGHBOUR_RANK:
        return np.inf, np.nan, np.nan
    centre = float(np.median(ranked))
    spread = max(1.4826 * float(np.median(np.abs(ranked - centre))), GAP_SIGMA_FLOOR_PX)
    return centre + K_GAP * spread, centre, spread


def _region_means(g2_cum, g2_shape, cx, cy, r, beta):
    """Mean G² over the square on each grain (centre cx, cy, radius r px) inside angle β."""
    h, w = g2_shape
    side = np.maximum(REGION * r, 3.0)
    depth = RIM_EXCLUDE_PX + side / 2  # square centre, inward from the rim
    sx = cx + (r - depth) * np.cos(beta)
    sy = cy + (r - depth) * np.sin(beta)
    x0 = np.clip(np.rint(sx - side / 2), 0, w).astype(int)
    x1 = np.clip(np.rint(sx + side / 2) + 1, 0, w).astype(int)
    y0 = np.clip(np.rint(sy - side / 2), 0, h).astype(int)
    y1 = np.clip(np.rint(sy + side / 2) + 1, 0, h).astype(int)
    area = (x1 - x0) * (y1 - y0)
    total = g2_cum[y1, x1] - g2_cum[y0, x1] - g2_cum[y1, x0] + g2_cum[y0, x0]
    return np.where(area > 0, total / np.maximum(area, 1), np.nan)


def find_contacts(grains: pd.DataFrame, fringe_image: np.ndarray, scene: Scene, *,
                  walls: dict[str, float] | None = None) -> pd.DataFrame:
    """Directed contact table (``photoforce.tables``, no forces yet) with evidence.

    ``grains``: table with x_px, y_px, r_px (``detect.detect_disks``); ``walls``: wall
    faces in px (``detect.detect_walls``). Columns: contact_id, i, j (or WALL), wall,
    beta (rad, from i's centre, +x towards +y), x_px, y_px, x, y (contact point: the
    middle of the gap/overlap on the line of centres, or the foot on the wall face),
    gap_px (rim-to-rim distance, < 0 for overlap), g2_i, g2_j (mean G² on i's and
    j's side, 1/px²; NaN for a wall), valid (bool). ``attrs`` holds g2_noise (the
    G² of pure noise, σ²), g2_threshold (1/px²), gap_touching_px, gap_spread_px and
    gap_limit_px (:func:`contact_gap_limit`; a valid pair has gap_px ≤ the limit).
    """
    check_grains(grains, "find_contacts grains")
    g2 = gradient_squared(fringe_image)
    g2_cum = cv2.integral(g2.astype(np.float64))
    ids = grains["id"].to_numpy()
    x, y, r = (grains[c].to_numpy(dtype=float) for c in ("x_px", "y_px", "r_px"))
    pos = np.column_stack((x, y))
    reach = 2 * r.max() + max(r.min(), MIN_TOLERANCE_PX)
    pairs = cKDTree(pos).query_pairs(reach, output_type="ndarray")
    a, b = (pairs[:, 0], pairs[:, 1]) if len(pairs) else (np.zeros(0, int), np.zeros(0, int))
    d = np.hypot(x[b] - x[a], y[b] - y[a])
    gap_all = d - r[a] - r[b]
    tol = touching_gap(a, b, gap_all, len(x)) + max(
        TOLERANCE * min(scene.radii_px), MIN_TOLERANCE_PX)
    gap_limit, gap_touch, gap_spread = contact_gap_limit(a, b, gap_all, len(x))
    near = d <= r[a] + r[b] + tol
    a, b, d = a[near], b[near], d[near]
    beta_ab = np.arctan2(y[b] - y[a], x[b] - x[a])
    gap = d - r[a] - r[b]
    along = r[a] + gap / 2
    px = x[a] + along * np.cos(beta_ab)
    py = y[a] + along * np.sin(beta_ab)

    w_grain, w_name, w_gap, w_px, w_py = [], [], [], [], []
    for name, face in (walls or {}).items():
        if name in ("left", "right"):
            dist = (x - face) if name == "left" else (face - x)
        else:
            dist = (y - face) if name == "top" else (face - y)
        hit = np.flatnonzero(dist - r <= tol)
        w_grain.append(hit)
        w_name += [name] * hit.size
        w_gap.append(dist[hit] - r[hit])
        w_px.append(np.full(hit.size, face) if name in ("left", "right") else x[hit])
        w_py.append(y[hit] if name in ("left", "right") else np.full(hit.size, face))
    wg = np.concatenate(w_grain).astype(int) if w_grain else np.zeros(0, int)
    w_beta = np.array([_WALL_BETA[n] for n in w_name], dtype=float)

    g2_a = _region_means(g2_cum, g2.shape, x[a], y[a], r[a], beta_ab)
    g2_b = _region_means(g2_cum, g2.shape, x[b], y[b], r[b], beta_ab + np.pi)
    g2_w = _region_means(g2_cum, g2.shape, x[wg], y[wg], r[wg], w_beta)
    noise = background_noise(fringe_image, x, y, r)
    threshold = (K_SIGMA * noise) ** 2
    valid_pair = (g2_a > threshold) & (g2_b > threshold) & (gap <= gap_limit)

    n_pair = len(a)
    cid = np.arange(n_pair)
    mpp = scene.meters_per_pixel
    pair_rows = pd.DataFrame({
        "contact_id": np.concatenate((cid, cid)),
        "i": np.concatenate((ids[a], ids[b])),
        "j": np.concatenate((ids[b], ids[a])),
        "wall": "",
        "beta": np.angle(np.exp(1j * np.concatenate((beta_ab, beta_ab + np.pi)))),
        "x_px": np.concatenate((px, px)), "y_px": np.concatenate((py, py)),
        "gap_px": np.concatenate((gap, gap)),
        "g2_i": np.concatenate((g2_a, g2_b)), "g2_j": np.concatenate((g2_b, g2_a)),
        "valid": np.concatenate((valid_pair, valid_pair)),
    })
    wall_rows = pd.DataFrame({
        "contact_id": n_pair + np.arange(wg.size),
        "i": ids[wg], "j": WALL, "wall": w_name, "beta": w_beta,
        "x_px": np.concatenate(w_px) if w_px else np.zeros(0),
        "y_px": np.concatenate(w_py) if w_py else np.zeros(0),
        "gap_px": np.concatenate(w_gap) if w_gap else np.zeros(0),
        "g2_i": g2_w, "g2_j": np.nan, "valid": g2_w > threshold,
    })
    table = pd.concat([t for t in (pair_rows, wall_rows) if len(t)] or [pair_rows],
                      ignore_index=True)
    table.insert(7, "x", table["x_px"] * mpp)
    table.insert(8, "y", table["y_px"] * mpp)
    table = table.sort_values(["contact_id", "i"], ignore_index=True)
    table = table.astype({"contact_id": int, "i": int, "j": int, "valid": bool})
    table.attrs.update(g2_noise=noise**2, g2_threshold=threshold, gap_touching_px=gap_touch,
                       gap_spread_px=gap_spread, gap_limit_px=gap_limit)
    return table
