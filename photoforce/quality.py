"""Truth-free quality of a solved frame: what real photographs allow to be checked.

No forces are known on a photograph, but a right answer shows itself:

- the model reproduces the image down to its noise (``residual_over_noise``);
- the two grains of a contact, fitted independently, agree on its force
  (``two_sided``: before reconciliation, from ``f_n_fit``/``f_t_fit``);
- each grain's own fit balances: net force and torque small against Σ f_n
  (``own_imbalance``);
- stronger contacts show more fringes: the fitted |f| ranks as the contact's G²
  evidence does (``rank_agreement``, Spearman).

:func:`frame_quality` gathers them into the numbers of a frame's summary row.
Forces in N; ratios dimensionless.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.stats import spearmanr

from photoforce.tables import WALL, force_vectors


def _own(contacts: pd.DataFrame) -> pd.DataFrame:
    """Contact rows with the grain's own fit as f_n, f_t (rows without one dropped)."""
    if "f_n_fit" not in contacts:
        return contacts.iloc[:0].assign(f_n=[], f_t=[])
    rows = contacts.assign(f_n=contacts["f_n_fit"], f_t=contacts["f_t_fit"])
    if "valid" in rows:
        rows = rows[rows["valid"].to_numpy(dtype=bool)]
    return rows[np.isfinite(rows["f_n"].to_numpy(float)) & np.isfinite(
        rows["f_t"].to_numpy(float))]


def pair_sides(rows: pd.DataFrame, columns: list[str]) -> pd.DataFrame:
    """The grain–grain contacts whose two directed rows are both in ``rows``: one row per
    contact, ``contact_id``, ``i``, ``j`` (i < j) and each of ``columns`` from grain i's
    row (suffix ``_i``) and grain j's (``_j``)."""
    rows = rows.loc[rows["j"] != WALL, ["contact_id", "i", "j", *columns]]
    first = rows[rows["i"] < rows["j"]]
    second = rows[rows["i"] > rows["j"]]
    return first.merge(second[["contact_id", *columns]], on="contact_id", suffixes=("_i", "_j"))


def residual_over_noise(grains: pd.DataFrame, noise: float) -> pd.Series:
    """Each grain's RMS fit residual over the image noise σ, indexed by grain id (NaN where
    it was not fitted, and all NaN for σ ≤ 0). A fit on block averages (``binning`` > 1)
    meets a block's noise, σ over the block side."""
    blocks = grains["binning"].to_numpy(float) if "binning" in grains else 1.0
    ratio = (grains["residual"].to_numpy(float) * blocks / noise if noise > 0
             else np.full(len(grains), np.nan))
    return pd.Series(ratio, index=grains["id"].to_numpy())


def frame_error_scale(grains: pd.DataFrame) -> float:
    """The frame's ``error_scale`` as the grain table holds it (one value for every row;
    :func:`photoforce.solve.assemble.error_scale`), NaN for a table without it."""
    if "error_scale" not in grains or not len(grains):
        return float("nan")
    return float(grains["error_scale"].iloc[0])


def two_sided(contacts: pd.DataFrame) -> pd.DataFrame:
    """Each grain–grain contact fitted from both sides: the two own-fit forces compared.

    Both rows of a contact carry (f_n, f_t) of the force on their grain i in i's own
    frame, and reciprocity makes the two equal (``photoforce.tables``). Returns one
    row per contact with both sides fitted: ``contact_id``, ``i``, ``j``, ``f_i``,
    ``f_j`` (|f| of each side's fit, N) and ``disagreement`` = |(f_n, f_t)_i −
    (f_n, f_t)_j| / ½(|f_i| + |f_j|).
    """
    both = pair_sides(_own(contacts), ["f_n", "f_t"])
    size_i = np.hypot(both["f_n_i"], both["f_t_i"])
    size_j = np.hypot(both["f_n_j"], both["f_t_j"])
    gap = np.hypot(both["f_n_i"] - both["f_n_j"], both["f_t_i"] - both["f_t_j"])
    mean = 0.5 * (size_i + size_j)
    return pd.DataFrame({"contact_id": both["contact_id"], "i": both["i"], "j": both["j"],
                         "f_i": size_i, "f_j": size_j,
                         "disagreement": np.where(mean > 0, gap / mean, np.nan)})


def own_imbalance(grains: pd.DataFrame, contacts: pd.DataFrame) -> pd.DataFrame:
    """Net force and torque of each grain's own fit, relative to its Σ f_n.

    Returns ``id``, ``net_force`` |Σ f| / Σ f_n and ``net_torque`` |Σ f_t| / Σ f_n
    (the torque over R: contacts on the rim), for grains with ≥ 2 fitted contacts
    and Σ f_n > 0.
    """
    rows = _own(contacts)
    if rows.empty:
        return pd.DataFrame({"id": [], "net_force": [], "net_torque": []})
    vec = force_vectors(rows)
    table = pd.DataFrame({"id": rows["i"].to_numpy(), "fx": vec[:, 0], "fy": vec[:, 1],
                          "f_n": rows["f_n"].to_numpy(float),
                          "f_t": rows["f_t"].to_numpy(float)})
    sums = table.groupby("id").agg(fx=("fx", "sum"), fy=("fy", "sum"), f_n=("f_n", "sum"),
                                   f_t=("f_t", "sum"), k=("f_n", "size"))
    sums = sums[(sums["k"] >= 2) & (sums["f_n"] > 0)]
    sums = sums[sums.index.isin(grains["id"])]
    return pd.DataFrame({"id": sums.index.to_numpy(),
                         "net_force": np.hypot(sums["fx"], sums["fy"]).to_numpy() /
                         sums["f_n"].to_numpy(),
                         "net_torque": np.abs(sums["f_t"]).to_numpy() / sums["f_n"].to_numpy()})


def rank_agreement(contacts: pd.DataFrame) -> float:
    """Spearman correlation of the fitted |f| with the contact's G² on the grain's side.

    NaN with fewer than 5 solved grain contacts or without G² evidence.
    """
    if "g2_i" not in contacts or "solved" not in contacts:
        return float("nan")
    rows = contacts[contacts["solved"].to_numpy(dtype=bool) & np.isfinite(
        contacts["g2_i"].to_numpy(float))]
    if len(rows) < 5:
        return float("nan")
    size = np.hypot(rows["f_n"].to_numpy(float), rows["f_t"].to_numpy(float))
    return float(spearmanr(size, rows["g2_i"].to_numpy(float)).statistic)


def frame_quality(grains: pd.DataFrame, contacts: pd.DataFrame, noise: float) -> dict:
    """The truth-free numbers of one frame for its summary row.

    ``noise``: the fringe image's pixel noise σ between the grains (fraction of full
    scale). Returns ``noise``, ``residual_over_noise`` (median over solved grains of
    the fit's RMS residual over σ: about 1 for a model that describes the image where
    read noise dominates; above 1 where shot noise does, as on bright fringes),
    ``two_sided_median``
    (median disagreement), ``two_sided_n``,
    ``imbalance_median`` (median own-fit net force), ``torque_median``,
    ``rank_agreement`` and ``error_scale`` (the grain table's: how much larger the
    forces' errors are than the fits' noise alone says, from the two sides of each
    contact, :func:`photoforce.solve.assemble.error_scale`; NaN: not measured).
    """
    mask = grains["solved"].to_numpy(dtype=bool) if "solved" in grains else np.ones(
        len(grains), bool)
    solved = grains[mask]
    ratio = residual_over_noise(solved, noise).to_numpy()
    ratio = ratio[np.isfinite(ratio)]
    sides = two_sided(contacts)
    balance = own_imbalance(solved, contacts)
    return {
        "noise": float(noise),
        "residual_over_noise": float(np.median(ratio)) if len(ratio) else float("nan"),
        "two_sided_median": float(sides["disagreement"].median()) if len(sides) else
        float("nan"),
        "two_sided_n": int(len(sides)),
        "imbalance_median": float(balance["net_force"].median()) if len(balance) else
        float("nan"),
        "torque_median": float(balance["net_torque"].median()) if len(balance) else
        float("nan"),
        "rank_agreement": rank_agreement(contacts),
        "error_scale": frame_error_scale(grains),
    }
