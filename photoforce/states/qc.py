"""Input QC of solved-force frames and their measured stress (DESIGN.md §5).

:func:`frame_qc` checks one frame's tables (f_n ≤ 0 rows, Coulomb violations,
net-force outliers; see :mod:`photoforce.states`) and measures its grains' stress;
:func:`prepare_frames` does so for every frame of an experiment.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from photoforce import stress
from photoforce.errors import InputError
from photoforce.tables import force_vectors

QC_KINDS = ("nonpositive", "coulomb", "imbalance")


@dataclasses.dataclass
class PreparedFrame:
    """One frame after :func:`frame_qc`.

    ``grains``: every grain (positions: the region the packing fills);
    ``table``: the measured grains, :func:`photoforce.stress.grain_stress` columns
    plus ``imbalance``, ``flags`` and ``excluded``; ``contacts``: its contact rows;
    ``qc``: the frame's row of the QC table (``status`` "ok" or "excluded").
    """

    label: str
    number: int
    grains: pd.DataFrame
    table: pd.DataFrame
    contacts: pd.DataFrame
    qc: dict

    @property
    def ok(self) -> bool:
        """True when the frame passed QC."""
        return self.qc["status"] == "ok"


def frame_qc(grains: pd.DataFrame, contacts: pd.DataFrame, *, friction: float,
             label: str = "", number: int = 0, max_imbalance: float = 0.5,
             exclude: tuple[str, ...] = (), max_flagged: float = 0.25,
             min_grains: int = 10) -> PreparedFrame:
    """QC and measured stress of one frame (see the module docstring for the rules).

    Parameters
    ----------
    grains, contacts
        One frame's grain and contact tables (:mod:`photoforce.tables`; m, N).
    friction
        μ; a row with |f_t| > μ f_n violates Coulomb's bound (μ = 0: any f_t ≠ 0).
    label, number
        The frame's name and number (for selection and messages).
    max_imbalance
        A grain whose |Σ f| / Σ |f_n| exceeds this is a net-force outlier.
    exclude
        QC kinds (a subset of :data:`QC_KINDS`) whose grains are left out.
    max_flagged
        The frame fails QC when a larger share of its measured grains is flagged.
    min_grains
        The frame is excluded with fewer measured grains kept.

    Returns
    -------
    PreparedFrame
        Its ``qc`` row counts ``n_fn_nonpositive`` and ``n_coulomb`` rows (and the
        largest |f_t|/f_n), ``n_imbalanced`` grains, ``n_flagged``/``n_excluded``
        measured grains, the frame's ``gamma_total`` (N·m, Σ Γ_i over the measured
        grains), ``status`` and ``reason``.
    """
    unknown = sorted(set(exclude) - set(QC_KINDS))
    if unknown:
        raise InputError(f"exclude: unknown QC kind(s) {unknown}; choose from {QC_KINDS}")
    f_n = contacts["f_n"].to_numpy(dtype=float)
    f_t = contacts["f_t"].to_numpy(dtype=float)
    finite = np.isfinite(f_n) & np.isfinite(f_t)
    nonpositive = finite & (f_n <= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(finite & (f_n > 0), np.abs(f_t) / f_n, 0.0)
    coulomb = finite & (f_n > 0) & (np.abs(f_t) > friction * f_n * (1 + 1e-9) + 1e-12 * f_n)
    counts = {"n_rows": len(f_n), "n_fn_nonpositive": int(nonpositive.sum()),
              "n_coulomb": int(coulomb.sum()),
              "max_ft_over_fn": float(ratio.max()) if len(ratio) else 0.0}
    known, used = stress.stress_inputs(grains, contacts)
    columns = ["id", "x", "y", "r"]
    # all grains as geometry (a measured grain's neighbour may be unmeasured), then keep
    table = stress.grain_stress(grains[columns], used)[known].reset_index(drop=True)
    index = pd.Index(table["id"]).get_indexer(used["i"])
    net = np.zeros((len(table), 2))
    np.add.at(net, index, force_vectors(used))
    load = np.bincount(index, weights=np.abs(used["f_n"].to_numpy(dtype=float)),
                       minlength=len(table))
    table["imbalance"] = np.hypot(net[:, 0], net[:, 1]) / np.where(load > 0, load, 1.0)
    flags = {kind: table["id"].isin(contacts.loc[rows, "i"]).to_numpy()
             for kind, rows in (("nonpositive", nonpositive), ("coulomb", coulomb))}
    flags["imbalance"] = table["imbalance"].to_numpy() > max_imbalance
    table["flags"] = [",".join(k for k in QC_KINDS if flags[k][n]) for n in range(len(table))]
    table["excluded"] = np.logical_or.reduce([flags[k] for k in exclude] or
                                             [np.zeros(len(table), bool)])
    kept = table[~table["excluded"]]
    flagged = float(np.mean(table["flags"] != "")) if len(table) else 0.0
    gamma_total = float(table["gamma"].sum())
    reason = ""
    if len(table) and gamma_total <= 0:
        reason = f"total Γ = {gamma_total:.4g} ≤ 0"
    elif len(kept) < min_grains:
        reason = f"{len(kept)} measured grain(s) kept, need {min_grains}"
    elif flagged > max_flagged:
        reason = (f"failed QC: {flagged:.0%} of the measured grains flagged "
                  f"(f_n ≤ 0 rows, Coulomb violations or net-force outliers; limit "
                  f"{max_flagged:.0%})")
    qc = {"frame": label, "number": number, "n_grains": len(grains),
          "n_measured": len(table), **counts, "n_imbalanced": int(flags["imbalance"].sum()),
          "n_flagged": int(np.count_nonzero(table["flags"] != "")),
          "n_excluded": int(table["excluded"].sum()), "gamma_total": gamma_total,
          "status": "excluded" if reason else "ok", "reason": reason}
    return PreparedFrame(label, number, grains, table, contacts, qc)


def prepare_frames(frames, labels, numbers, *, friction: float, **qc) -> list[PreparedFrame]:
    """:func:`frame_qc` of every (grains, contacts) pair, with its label and number.

    ``qc``: the keywords of :func:`frame_qc` (``max_imbalance``, ``exclude``, …).
    """
    return [frame_qc(g, c, friction=friction, label=str(label), number=int(n), **qc)
            for (g, c), label, n in zip(frames, labels, numbers, strict=True)]
