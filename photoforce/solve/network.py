"""Balance rows of a grain and reciprocity over the contact network.

Reciprocity is enforced by a sparse covariance-weighted least-squares step: the
unknowns are one (f_n, f_t) per contact (both directed rows carry the same values in
:mod:`photoforce.tables`' convention), each solved grain contributing the quadratic
model of its pixel misfit (its Gauss–Newton information and gradient) and its balance
rows. Wall contacts are seen from one side only.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from photoforce.solve.optimise import project_cone

if TYPE_CHECKING:
    from photoforce.solve.grain import GrainFit

RIDGE = 1e-12  # × the largest diagonal, added to it: round-off never makes the system singular
ERROR_COLUMNS = 512  # columns of the inverse solved at once for the standard errors (memory)


def balance_matrix(beta, frictionless: bool = False) -> np.ndarray:
    """Rows (ΣFx, ΣFy, Σf_t) (N) of a grain's contact forces as a linear map of θ.

    Parameters
    ----------
    beta : array_like
        Contact angles (rad).
    frictionless : bool
        θ = (f_n,0, f_n,1, …) and two rows (forces only); otherwise
        θ = (f_n,0, f_t,0, …) and the third row is the torque divided by the radius.

    Returns
    -------
    numpy.ndarray
        (2 or 3, len(θ)).
    """
    beta = np.atleast_1d(np.asarray(beta, dtype=float))
    c, s = np.cos(beta), np.sin(beta)
    if frictionless:
        return np.vstack((-c, -s))
    m = np.zeros((3, 2 * beta.size))
    m[0, 0::2], m[0, 1::2] = -c, -s
    m[1, 0::2], m[1, 1::2] = -s, c
    m[2, 1::2] = 1.0
    return m


def reconcile(fits: list[GrainFit], rows: list[np.ndarray], contacts: pd.DataFrame,
              frictionless: bool, mu: float, errors: bool = True):
    """Reciprocity over the network: one (f_n, f_t) per contact_id from all solved sides.

    Minimises Σ_grains [½ δᵀ H δ + gᵀ δ + ½ |W x_i|²] (δ = x_i − θ_i; H, g, W the
    grain's pixel information, gradient and balance rows) over the per-contact
    unknowns x, a sparse normal system.

    Parameters
    ----------
    fits : list of GrainFit
        One per grain; unsolved ones do not enter.
    rows : list of numpy.ndarray
        Each grain's directed rows of ``contacts`` (positions).
    contacts : pandas.DataFrame
        Directed contact rows with ``contact_id``.
    frictionless : bool
        One unknown (f_n) per contact.
    mu : float
        Friction coefficient: the result is projected onto the cone.
    errors : bool
        Compute the standard errors (the diagonal of the inverse is most of the cost).

    Returns
    -------
    f_n, f_t, f_n_err, f_t_err : numpy.ndarray
        Per directed row (N); NaN where no side was solved (errors also when not
        ``errors``).
    sides : numpy.ndarray
        Per directed row, the number of grain fits that entered (0–2).
    """
    ids = contacts["contact_id"].to_numpy()
    units, unit_of_row = np.unique(ids, return_inverse=True)
    d = 1 if frictionless else 2
    n_unk = units.size * d
    sides = np.zeros(units.size, int)
    blocks_i, blocks_j, blocks_v = [], [], []
    rhs = np.zeros(n_unk)
    for fit, rr in zip(fits, rows, strict=True):
        if not fit.solved:
            continue
        u = unit_of_row[rr]
        sides[u] += 1
        index = (u[:, None] * d + np.arange(d)[None, :]).ravel()
        mat = fit.information + fit.balance_rows.T @ fit.balance_rows
        rhs[index] += fit.information @ fit.theta - fit.gradient
        ii, jj = np.meshgrid(index, index, indexing="ij")
        blocks_i.append(ii.ravel())
        blocks_j.append(jj.ravel())
        blocks_v.append(mat.ravel())
    nan = np.full(len(contacts), np.nan)
    if not blocks_v:
        return nan, nan.copy(), nan.copy(), nan.copy(), sides[unit_of_row]
    seen = np.repeat(sides > 0, d)
    mat = sp.coo_matrix((np.concatenate(blocks_v), (np.concatenate(blocks_i),
                         np.concatenate(blocks_j))), shape=(n_unk, n_unk)).tocsc()
    keep = np.flatnonzero(seen)
    mat = mat[keep][:, keep]
    mat = mat + sp.identity(keep.size, format="csc") * RIDGE * abs(mat.diagonal()).max()
    lu = spla.splu(mat.tocsc(), permc_spec="MMD_AT_PLUS_A")
    x = np.full(n_unk, np.nan)
    x[keep] = lu.solve(rhs[keep])
    var = np.full(n_unk, np.nan)
    if errors:
        var[keep] = _inverse_diagonal(lu, keep.size)
    err = np.sqrt(np.clip(var, 0, None))
    x = x.reshape(-1, d)
    err = err.reshape(-1, d)
    if frictionless:
        f_n, f_t = np.maximum(x[:, 0], 0.0), np.where(sides > 0, 0.0, np.nan)
        e_n, e_t = err[:, 0], np.where(sides > 0, 0.0, np.nan)
    else:
        proj = project_cone(x.ravel(), mu, False).reshape(-1, 2)
        proj[sides == 0] = np.nan
        f_n, f_t, e_n, e_t = proj[:, 0], proj[:, 1], err[:, 0], err[:, 1]
    return (f_n[unit_of_row], f_t[unit_of_row], e_n[unit_of_row], e_t[unit_of_row],
            sides[unit_of_row])


def _inverse_diagonal(lu, size: int) -> np.ndarray:
    """Diagonal of the inverse of the LU-factored matrix, :data:`ERROR_COLUMNS` at a time."""
    out = np.empty(size)
    for start in range(0, size, ERROR_COLUMNS):
        cols = np.arange(start, min(start + ERROR_COLUMNS, size))
        e = np.zeros((size, cols.size))
        e[cols, np.arange(cols.size)] = 1.0
        out[cols] = lu.solve(e)[cols, np.arange(cols.size)]
    return out
