"""Known-answer grain tables for the correlation stage (like trackpy's ``artificial``).

- :func:`field_in_region`: grains on the sites of a square lattice that lie
  inside a region, with Γ from a Gaussian field of known spectrum
  (:func:`photoforce.theory.airy_field`): S(q) of the full lattice has exactly
  that expectation, so what a taper does to it is measurable.
- :func:`annulus_tables`: a whole experiment-like data set, frames of a
  bidisperse packing filling a ring (a jittered square lattice), with contact
  forces whose Γ_i = R_i Σ f_n follow such a field plus a radial profile, wall
  rows on the boundary grains, and the faults real solved-force tables carry
  (f_n ≤ 0 rows, Coulomb violations, a frame whose total Γ is negative, a frame
  that fails QC). Write it with :func:`photoforce.pegs_format.write_pegs`.

Units: lattice spacing and positions in the caller's length unit (pixels for
:func:`annulus_tables`), forces in arbitrary units.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd

from photoforce.correlation import k_factor, z_iso
from photoforce.errors import InputError
from photoforce.tables import WALL
from photoforce.theory import airy_field, s_isotropic
from photoforce.windows import Region


def field_in_region(region: Region, *, spacing: float, spectrum: Callable, seed: int,
                    frames: int = 1, mean: float = 0.0, margin: float = 0.0) -> pd.DataFrame:
    """Lattice sites inside ``region`` with Γ from a field of known spectrum.

    Parameters
    ----------
    region
        Where the grains are kept.
    spacing
        Lattice spacing (length); the periodic lattice covers the region's bounding
        rectangle plus ``margin`` on every side.
    spectrum
        ``spectrum(qx, qy)``: S(q) of Γ on that lattice (see
        :func:`~photoforce.theory.airy_field`).
    seed, frames, mean
        Random seed, number of independent fields, mean of Γ.

    Returns
    -------
    pandas.DataFrame
        ``[frame,] id, x, y, r, psi, gamma`` (r = spacing/2) of the sites inside.
    """
    x0, y0, x1, y1 = region.bounds()
    shape = tuple(int(np.ceil((hi - lo + 2 * margin) / spacing)) + 1
                  for lo, hi in ((x0, x1), (y0, y1)))
    table = airy_field(shape, spacing=spacing, spectrum=spectrum, seed=seed, mean=mean,
                       frames=frames)
    table["x"] += x0 - margin
    table["y"] += y0 - margin
    return table[region.contains(table["x"], table["y"])].reset_index(drop=True)


def _ring_sites(n_grains: int, spacing: float, width: float):
    """Square-lattice sites (i, j) in a ring of the given width holding about n_grains.

    Sites lie at least half a spacing inside the walls r_in, r_out.
    """
    r_mid = n_grains * spacing ** 2 / (2 * np.pi * (width - spacing))
    r_in, r_out = r_mid - width / 2, r_mid + width / 2
    if r_in < 2 * spacing:
        raise InputError(f"annulus_tables: {n_grains} grains cannot fill a ring {width:g} wide "
                         "around a hole (use more grains or a narrower ring)")
    m = int(np.ceil(r_out / spacing)) + 1
    i, j = (a.ravel() for a in np.meshgrid(np.arange(-m, m + 1), np.arange(-m, m + 1),
                                          indexing="ij"))
    rho = spacing * np.hypot(i, j)
    keep = (rho > r_in + 0.5 * spacing) & (rho < r_out - 0.5 * spacing)
    return i[keep], j[keep], r_in, r_out, m


def annulus_tables(
    *,
    frames: int = 20,
    grains: int = 1800,
    spacing: float = 40.0,
    width_sites: float = 11.2,
    xi_sites: float = 1.5,
    friction: float = 0.5,
    seed: int = 0,
    negative_frame: int | None = 6,
    failed_frame: int | None = 13,
) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """An annular-shear-cell-like data set: (grains, contacts, info), all frames.

    About ``grains`` disks (half of radius 0.4 ``spacing``, half 0.5) on a square
    lattice jittered by 0.04 spacing, filling a ring ``width_sites`` spacings wide
    (11.2: 14 small diameters; centre at (m+1)·spacing in both axes, positions in
    px). Grain–grain contacts: the four lattice neighbours and every fourth diagonal
    line in both directions (z = 5 inside), so that every interior grain's normal
    forces balance in opposite pairs; f_n per grain from
    Γ_i = mean·(1 + 0.25((ρ_mid/ρ)² − 1) + δΓ_i), δΓ the theory's isotropic field
    S(q) = K⁻¹/(1 + ξ²q²) at γ = 1 (K = K(1) with the bulk's z = 5, c = 2.8;
    ξ = ``xi_sites`` spacings), the mean rising 2 % a frame;
    f_t = ±2 % of f_n. Grains next to a wall get one wall row (PeGS edge −1 inner,
    +1 outer) and ``edge`` True. Faults: 0.3 % of rows with f_n ≤ 0, 0.2 % with
    |f_t| = 2 μ f_n, every f_n negated in ``negative_frame`` and 30 % of the grains'
    forces negated in ``failed_frame`` (frame numbers 1 … frames; None: no such
    frame). ``info`` holds the geometry (px), D and the field's parameters (ξ, K, z).
    """
    rng = np.random.default_rng(seed)
    i, j, r_in, r_out, m = _ring_sites(grains, spacing, width_sites * spacing)
    n = len(i)
    centre = (m + 1) * spacing
    base_x, base_y = centre + spacing * i, centre + spacing * j
    radius = np.where(rng.random(n) < 0.5, 0.4, 0.5) * spacing
    site = {(a, b): k for k, (a, b) in enumerate(zip(i, j, strict=True))}
    pairs = []  # (k, l, kind): l the neighbour of k at +d; kind 0 along x, 1 along y, 2 diagonal
    diagonals = {d: np.arange(4 * m + 3) % 4 == 0 for d in ((1, 1), (1, -1))}  # z = 5
    for k, (a, b) in enumerate(zip(i, j, strict=True)):
        for kind, d in ((0, (1, 0)), (1, (0, 1)), (2, (1, 1)), (2, (1, -1))):
            other = site.get((a + d[0], b + d[1]))
            if other is None:
                continue
            if d in diagonals and not diagonals[d][(b - a if d == (1, 1) else a + b) + 2 * m]:
                continue
            pairs.append((k, other, kind))
    pairs = np.array(pairs)
    kinds, pairs = pairs[:, 2], pairs[:, :2]
    rho = np.hypot(base_x - centre, base_y - centre)
    edge_code = np.where(rho - r_in < spacing, -1, np.where(r_out - rho < spacing, 1, 0))
    r_mid = 0.5 * (r_in + r_out)
    profile = 1 + 0.25 * ((r_mid / rho) ** 2 - 1)
    box = 2 * m + 3
    xi = xi_sites * spacing
    z = 5.0  # the bulk's: 4 lattice neighbours and, on average, one diagonal pair
    k = float(k_factor(1.0, z=z, z_iso=z_iso(friction)))

    def spectrum(qx, qy):  # the theory's S(q) at γ = 1: S·K → 1 at small q
        return s_isotropic(np.hypot(qx, qy), k=k, xi=xi)

    field = airy_field((box, box), spacing=spacing, spectrum=spectrum, seed=seed + 1,
                       frames=frames)["gamma"].to_numpy().reshape(frames, box, box)
    grain_rows, contact_rows = [], []
    for f in range(frames):
        number = f + 1
        x = base_x + rng.normal(0, 0.04 * spacing, n)
        y = base_y + rng.normal(0, 0.04 * spacing, n)
        mean = 1.0 + 0.02 * f
        gamma = mean * (profile + field[f, i + m + 1, j + m + 1])
        grain_rows.append(pd.DataFrame({"frame": number, "id": np.arange(n), "x": x, "y": y,
                                        "r": radius, "pegs_edge": edge_code,
                                        "edge": edge_code != 0}))
        both = np.concatenate([pairs, pairs[:, ::-1]])
        is_row = np.concatenate([np.arange(len(pairs))] * 2)
        walls = np.flatnonzero(edge_code != 0)
        ci = np.concatenate([both[:, 0], walls])
        cj = np.concatenate([both[:, 1], np.full(len(walls), WALL)])
        dx = np.where(cj == WALL, 0.0, x[np.maximum(cj, 0)] - x[ci])
        dy = np.where(cj == WALL, 0.0, y[np.maximum(cj, 0)] - y[ci])
        # opposite contacts of a grain share their kind, hence their weight: balanced
        share = np.column_stack((0.5 + 0.15 * rng.standard_normal(n), np.zeros(n), np.full(n, 0.3)))
        share[:, 1] = 1 - share[:, 0]
        kind = np.concatenate([kinds, kinds])
        weight = np.concatenate([share[both[:, 0], kind], np.ones(len(walls))])
        per_grain = np.bincount(ci, weights=weight, minlength=n)
        f_n = gamma[ci] / radius[ci] * weight / per_grain[ci]
        f_t = 0.02 * f_n * rng.uniform(-1, 1, len(ci))
        bad = rng.random(len(ci))
        f_n = np.where(bad < 0.003, -np.abs(f_n) * (bad < 0.0015), f_n)
        f_t = np.where((bad > 0.5) & (bad < 0.502), 2 * friction * np.abs(f_n), f_t)
        if number == negative_frame:
            f_n = -f_n
        if number == failed_frame:
            f_n = np.where(rng.random(n)[ci] < 0.3, -np.abs(f_n), f_n)
        contact_id = np.concatenate([is_row, len(pairs) + np.arange(len(walls))])
        beta = np.arctan2(dy, dx)
        beta[cj == WALL] = np.where(edge_code[walls] < 0, np.pi, 0.0)
        contact_rows.append(pd.DataFrame({
            "frame": number, "contact_id": contact_id, "i": ci, "j": cj,
            "wall": np.where(cj == WALL, np.where(edge_code[ci] < 0, "left", "right"), ""),
            "beta": beta, "f_n": f_n, "f_t": f_t}))
    info = {"centre_px": [centre, centre], "r_in_px": r_in, "r_out_px": r_out,
            "spacing_px": spacing, "small_diameter_px": 0.8 * spacing, "xi_px": xi,
            "K_at_gamma_1": k, "z": z,
            "grains": n, "frames": frames, "friction": friction,
            "negative_frame": negative_frame, "failed_frame": failed_frame}
    return (pd.concat(grain_rows, ignore_index=True),
            pd.concat(contact_rows, ignore_index=True), info)
