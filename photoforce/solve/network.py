"""Balance rows of a grain and reciprocity over the contact network.

Reciprocity is enforced by a sparse covariance-weighted least-squares step: the
unknowns are one (f_n, f_t) per contact (both directed rows carry the same values in
:mod:`photoforce.tables`' convention), each solved grain contributing the quadratic
model of its pixel misfit (its Gauss–Newton information and gradient) and its balance
rows. Wall contacts are seen from one side only. The standard errors are the exact
diagonal of the normal matrix's inverse, by a block-tridiagonal recursion over
breadth-first levels of the network (:func:`inverse_diagonal`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse import csgraph
from threadpoolctl import threadpool_limits

from photoforce.solve.optimise import project_cone

if TYPE_CHECKING:
    from photoforce.solve.result import GrainFit

RIDGE = 1e-12  # × the largest diagonal, added to it: round-off never makes the system singular
MIN_BLOCK = 48  # unknowns: BFS levels merged into blocks at least this large (fewer, larger steps)
PERIPHERAL_SWEEPS = 1  # BFS sweeps to the farthest node before the levels are taken
BLAS_THREADS = 1  # for the dense blocks: OpenBLAS threads on a busy 2-core machine: 10-40x slower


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
        Compute the standard errors: the square roots of the diagonal of the normal
        matrix's inverse (:func:`inverse_diagonal`, exact).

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
        var[keep] = inverse_diagonal(mat)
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


def inverse_diagonal(mat) -> np.ndarray:
    """Diagonal of the inverse of a sparse symmetric positive-definite matrix, exactly.

    Exact to round-off (no sampling, no truncation; against a dense inverse ~1e-15
    relative on our frames): the unknowns are ordered by breadth-first levels of the
    matrix graph, each connected component from a pseudo-peripheral unknown, the
    components one after another. A nonzero joins a level to itself or to a
    neighbouring level, so consecutive levels, merged into blocks of at least
    :data:`MIN_BLOCK` unknowns, make the matrix block tridiagonal, with diagonal
    blocks D_l and couplings C_l = A[l, l+1]. Forward, the Schur complements
    S_l = D_l − C_{l−1}ᵀ S_{l−1}⁻¹ C_{l−1}; backward, the diagonal blocks of the
    inverse, G_l = S_l⁻¹ + X_l G_{l+1} X_lᵀ with X_l = S_l⁻¹ C_l.

    Cost: O(Σ_l b_l³) for blocks of b_l unknowns, in dense single-threaded BLAS
    steps. A 2D contact network's levels are about as wide as the packing (b ~ √N),
    so the flops grow as N², but with a small constant: 0.13 s for a 1228-disk
    frame (4740 unknowns, blocks ≤ 204), ~0.15 ms per grain at 5000 grains, against
    the ~23 ms per grain of the fits. The dense columns of the inverse that it
    replaces took ~50–140 s for the same frame.

    Parameters
    ----------
    mat : scipy.sparse matrix
        (n, n), symmetric positive definite (units u).

    Returns
    -------
    numpy.ndarray
        (n,) the diagonal of ``mat``⁻¹ (units 1/u).
    """
    mat = sp.csr_matrix(mat)
    level = _levels(sp.csr_matrix((np.ones(mat.nnz), mat.indices, mat.indptr), mat.shape))
    perm = np.argsort(level, kind="stable")
    bounds = _merged_blocks(np.bincount(level))
    ordered = mat[perm][:, perm].tocsr()
    with threadpool_limits(limits=BLAS_THREADS, user_api="blas"):
        return _block_tridiagonal_diagonal(ordered, bounds)[np.argsort(perm)]


def _block_tridiagonal_diagonal(mat, bounds: list[int]) -> np.ndarray:
    """Diagonal of the inverse of a block-tridiagonal SPD matrix (blocks at ``bounds``)."""
    inverses, steps = [], []  # S_l⁻¹ and X_l = S_l⁻¹ C_l
    coupling = None
    for lo, hi, nxt in zip(bounds[:-1], bounds[1:], [*bounds[2:], None], strict=True):
        schur = mat[lo:hi, lo:hi].toarray()
        if coupling is not None:
            schur -= coupling.T @ steps[-1]
        inverses.append(np.linalg.inv(schur))
        if nxt is not None:
            coupling = mat[lo:hi, hi:nxt].toarray()
            steps.append(inverses[-1] @ coupling)
    out = np.empty(mat.shape[0])
    block = inverses[-1]
    out[bounds[-2]:] = np.diag(block)
    for k in range(len(steps) - 1, -1, -1):
        block = inverses[k] + steps[k] @ block @ steps[k].T
        out[bounds[k]:bounds[k + 1]] = np.diag(block)
    return out


def _levels(graph) -> np.ndarray:
    """Breadth-first level of every node of a graph (unit weights), its components one
    after another.

    Each component's levels start at a pseudo-peripheral node (the farthest from its
    first node), which makes the levels few and narrow; the next component's levels
    follow the last level of the one before.
    """
    count, label = csgraph.connected_components(graph, directed=False)
    root = np.unique(label, return_index=True)[1]
    for _ in range(PERIPHERAL_SWEEPS):
        dist = _distances(graph, root)
        far = np.lexsort((-dist, label))  # per component, the farthest node first
        root = far[np.searchsorted(label[far], np.arange(count))]
    dist = _distances(graph, root)
    depth = np.zeros(count, int)
    np.maximum.at(depth, label, dist + 1)
    return (np.cumsum(depth) - depth)[label] + dist


def _distances(graph, roots: np.ndarray) -> np.ndarray:
    """Breadth-first distance of every node from the root of its component (ints)."""
    n = graph.shape[0]
    hub = sp.coo_matrix((np.ones(roots.size), (np.full(roots.size, n), roots)),
                        shape=(n + 1, n + 1))
    linked = sp.block_diag((graph, sp.csr_matrix((1, 1)))) + hub
    dist = csgraph.shortest_path(linked, directed=False, unweighted=True, indices=n)
    return dist[:n].astype(int) - 1


def _merged_blocks(counts: np.ndarray) -> list[int]:
    """Block boundaries (positions in level order): consecutive levels of ``counts``
    nodes merged until a block holds at least :data:`MIN_BLOCK` (the last may hold fewer)."""
    bounds, size = [0], 0
    for c in counts:
        size += int(c)
        if size >= MIN_BLOCK:
            bounds.append(bounds[-1] + size)
            size = 0
    if size:
        bounds.append(bounds[-1] + size)
    return bounds
