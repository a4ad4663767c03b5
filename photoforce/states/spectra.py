"""One frame's S(q) in the geometry of its state's region (DESIGN.md §5).

:func:`analysis_setup` fixes, once a state, how its frames are analysed: the
geometry (``"polar"``: angular sectors of an annulus, each in its local radial and
azimuthal axes; ``"cartesian"``: the image axes), the Γ profile removed first, the
taper's width, the grid and the trusted q. :func:`frame_analysis` gives one frame's
tapered S(q), its mean stress tensor and its grains' Γ residuals.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from photoforce import correlation as co
from photoforce import windows as wi
from photoforce.errors import InputError
from photoforce.states.qc import PreparedFrame


def analysis_setup(region: wi.Region, diameter: float, *, geometry: str, profile: str,
                   taper: float | None, boundary_imbalance: float) -> dict:
    """How a state's frames are analysed in ``region``.

    Parameters
    ----------
    region
        The analysed region.
    diameter
        D, the small grain's diameter.
    geometry, profile, taper, boundary_imbalance
        As :func:`photoforce.states.correlate_prepared` takes them ("auto" resolved
        here).

    Returns
    -------
    dict
        ``geometry``, ``profile``, ``diameter``, ``boundary_imbalance``,
        ``taper_width`` (length units), the grid's ``lengths`` and ``shape``,
        ``q_trust`` and ``area`` of the region S is computed in (a sector for polar)
        and, for polar, the ``sectors`` and the local grid's ``origin``.
    """
    ring = region.kind == "annulus" and region.r_in > 0 and region.theta is None
    if geometry == "auto":
        geometry = "polar" if ring else "cartesian"
    if geometry not in ("polar", "cartesian") or (geometry == "polar" and not ring):
        raise InputError(f"geometry: {geometry!r} needs to be cartesian, or polar for an "
                         f"annulus (the region is a {region.kind})")
    profile = ("radial" if geometry == "polar" else "none") if profile == "auto" else profile
    if profile not in ("radial", "none") or (profile == "radial" and not ring):
        raise InputError(f"profile: {profile!r} needs to be none, or radial for an annulus")
    setup = {"geometry": geometry, "profile": profile, "diameter": diameter,
             "boundary_imbalance": boundary_imbalance,
             "taper_width": (taper * diameter if taper else
                             min(3 * diameter, region.width() / 4))}
    if geometry == "polar":
        setup["sectors"] = _sectors(region)
        setup["q_trust"], setup["area"] = (wi.trusted_q(setup["sectors"][0]),
                                           setup["sectors"][0].area())
        half = 0.5 * (setup["sectors"][0].theta[1] - setup["sectors"][0].theta[0])
        setup["origin"] = (region.r_in * np.cos(half), -region.r_out * np.sin(half))
        setup["lengths"] = (region.r_out - setup["origin"][0], 2 * region.r_out * np.sin(half))
    else:
        x0, y0, x1, y1 = region.bounds()
        setup["lengths"] = (x1 - x0, y1 - y0)
        setup["q_trust"], setup["area"] = wi.trusted_q(region), region.area()
    setup["shape"] = co.default_shape(setup["lengths"], diameter)
    return setup


def _radial_profile(rho: np.ndarray, gamma: np.ndarray, w: np.ndarray, region: wi.Region):
    """Γ(ρ) fitted by weighted least squares, quadratic in (ρ − ρ_mid)/width."""
    u = (rho - 0.5 * (region.r_in + region.r_out)) / (region.r_out - region.r_in)
    design = np.column_stack((np.ones_like(u), u, u * u)) * np.sqrt(w)[:, None]
    coef = np.linalg.lstsq(design, gamma * np.sqrt(w), rcond=None)[0]
    return coef[0] + coef[1] * u + coef[2] * u * u


def _sectors(region: wi.Region) -> list[wi.Region]:
    """Angular sectors of an annulus about as long (at mid radius) as the ring is wide."""
    n = max(4, int(round(np.pi * (region.r_in + region.r_out) / region.width())))
    edges = np.linspace(-np.pi, np.pi, n + 1)
    return [region.sector(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _local_tensor(table: pd.DataFrame, theta: np.ndarray) -> np.ndarray:
    """Σ_i in the basis (ρ̂, θ̂) at each grain's angle θ: (n, 2, 2)."""
    c, s = np.cos(theta), np.sin(theta)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # columns ρ̂, θ̂
    sym = 0.5 * (table["sxy"].to_numpy() + table["syx"].to_numpy())
    sig = np.stack([np.stack([table["sxx"].to_numpy(), sym], -1),
                    np.stack([sym, table["syy"].to_numpy()], -1)], -2)
    return np.einsum("nji,njk,nkl->nil", rot, sig, rot)


def frame_analysis(frame: PreparedFrame, region: wi.Region, setup: dict):
    """(factor, weighted mean tensor in the analysis basis, residual table) of one frame."""
    t = frame.table[~frame.table["excluded"]]
    x, y = t["x"].to_numpy(dtype=float), t["y"].to_numpy(dtype=float)
    d = region.distance(x, y)
    wall = (d < 2 * t["r"].to_numpy()) & (t["imbalance"].to_numpy()
                                          > setup["boundary_imbalance"])
    t, x, y = t[~wall], x[~wall], y[~wall]
    gamma = t["gamma"].to_numpy(dtype=float)
    w = wi.taper(region, x, y, width=setup["taper_width"])
    inside = w > 0
    t, x, y, gamma, w = t[inside], x[inside], y[inside], gamma[inside], w[inside]
    background = None
    if setup["profile"] == "radial":
        rho = np.hypot(x - region.centre[0], y - region.centre[1])
        background = _radial_profile(rho, gamma, w, region)
    if setup["geometry"] == "polar":
        theta = np.arctan2(y - region.centre[1], x - region.centre[0])
        tensor = _local_tensor(t, theta)
        parts = []
        for sector in setup["sectors"]:
            mid = 0.5 * (sector.theta[0] + sector.theta[1])
            near = np.flatnonzero(np.abs(np.angle(np.exp(1j * (theta - mid))))
                                  <= 0.5 * (sector.theta[1] - sector.theta[0]))
            ws = wi.taper(sector, x[near], y[near], width=setup["taper_width"])
            on = near[ws > 0]
            ws = ws[ws > 0]
            dx, dy = x[on] - region.centre[0], y[on] - region.centre[1]
            u = dx * np.cos(mid) + dy * np.sin(mid) - setup["origin"][0]
            v = -dx * np.sin(mid) + dy * np.cos(mid) - setup["origin"][1]
            parts.append(co.tapered_structure_factor(
                u, v, gamma[on], ws, lengths=setup["lengths"], shape=setup["shape"],
                diameter=setup["diameter"], q_trust=setup["q_trust"], area=setup["area"],
                background=None if background is None else background[on]))
        factor = co.average_frames(parts)
    else:
        x0, y0, _, _ = region.bounds()
        factor = co.tapered_structure_factor(
            x - x0, y - y0, gamma, w, lengths=setup["lengths"], shape=setup["shape"],
            diameter=setup["diameter"], q_trust=setup["q_trust"], area=setup["area"],
            background=background)
        sym = 0.5 * (t["sxy"].to_numpy() + t["syx"].to_numpy())
        tensor = np.stack([np.stack([t["sxx"].to_numpy(), sym], -1),
                           np.stack([sym, t["syy"].to_numpy()], -1)], -2)
    mean_tensor = np.tensordot(w ** 2, tensor, axes=1) / np.sum(w ** 2)
    residual = t[["id", "x", "y", "r"]].assign(
        dgamma=gamma - (background if background is not None else 0.0), w=w)
    return factor, mean_tensor, residual

