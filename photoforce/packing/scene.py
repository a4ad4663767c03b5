"""A simulated packing as a synthetic scene: its tables in metres, pixels and newtons.

The bridge from simulation units (:mod:`photoforce.packing`) to the image frame of
:mod:`photoforce.tables` that :mod:`photoforce.synth` renders.
"""

from __future__ import annotations

import math

import pandas as pd

from photoforce.packing.result import Packing, PackingError, check_positive
from photoforce.photoelastic import fringe_number


def packing_to_scene(
    packing: Packing,
    *,
    radius_px_small: float,
    meters_per_pixel: float,
    fringe_value: float,
    mean_fringes: float = 1.0,
    margin_px: float | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """A packing as a synthetic scene: grain and contact tables in metres, pixels and N.

    One simulation length (the small diameter) becomes 2·radius_px_small pixels;
    pixel = margin_px + simulation coordinate (x = column, y = row; β unchanged).
    Forces are scaled so that the mean over directed contact rows with f_n > 0 of the
    fringe number N = 8 f_n/(π D_i f_σ) (D_i the diameter of grain i) is
    ``mean_fringes``.

    Parameters
    ----------
    packing : Packing
        In simulation units.
    radius_px_small : float
        Radius of a small grain, px.
    meters_per_pixel : float
        Image scale, m/px.
    fringe_value : float
        Material fringe value f_σ, N/m.
    mean_fringes : float
        Mean fringe number the forces are scaled to (dimensionless).
    margin_px : float, optional
        Offset of the simulation origin in the image, px; default ``radius_px_small``.

    Returns
    -------
    grains, contacts : pandas.DataFrame
        The packing's tables with x, y, r (and x, y of contacts) in m plus their ``_px``
        columns, overlap in m, f_n and f_t in N.
    info : dict
        width_px, height_px, meters_per_pixel, force_scale (N per simulation force
        unit), length_scale (m per simulation length), and for walled packings walls_px
        {left, right, top, bottom} (the walls' inner faces, px).

    Raises
    ------
    PackingError
        For a scale, fringe value or fringe number that is not > 0, or a negative margin.
    """
    radius_px_small = check_positive("radius_px_small", radius_px_small)
    meters_per_pixel = check_positive("meters_per_pixel", meters_per_pixel)
    fringe_value = check_positive("fringe_value", fringe_value)
    mean_fringes = check_positive("mean_fringes", mean_fringes)
    margin = radius_px_small if margin_px is None else float(margin_px)
    if margin < 0:
        raise PackingError(f"margin_px must be >= 0, got {margin_px!r}")
    px = 2.0 * radius_px_small  # pixels per simulation length
    length = px * meters_per_pixel
    g = packing.grains.copy()
    c = packing.contacts.copy()
    for table, cols in ((g, ("x", "y", "r")), (c, ("x", "y"))):
        for col in cols:
            offset = margin if col in ("x", "y") else 0.0
            table[f"{col}_px"] = offset + table[col] * px
            table[col] = table[f"{col}_px"] * meters_per_pixel
    c["overlap"] *= length
    diameter = 2.0 * g.set_index("id").loc[c["i"], "r"].to_numpy()
    loaded = c["f_n"].to_numpy() > 0
    unit = fringe_number(c["f_n"].to_numpy()[loaded], diameter[loaded], fringe_value).mean()
    force_scale = mean_fringes / unit if loaded.any() else 0.0
    c["f_n"] *= force_scale
    c["f_t"] *= force_scale
    meta = {
        "width_px": int(math.ceil(packing.box[0] * px + 2 * margin)),
        "height_px": int(math.ceil(packing.box[1] * px + 2 * margin)),
        "meters_per_pixel": meters_per_pixel,
        "force_scale": force_scale,
        "length_scale": length,
    }
    if not packing.periodic:
        meta["walls_px"] = {"left": margin, "right": margin + packing.box[0] * px,
                            "top": margin, "bottom": margin + packing.box[1] * px}
    return g, c, meta
