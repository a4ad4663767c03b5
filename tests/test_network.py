"""Reciprocity over the contact network: forces and standard errors against dense algebra."""

import numpy as np
import pandas as pd
import pytest
import scipy.sparse as sp

from photoforce import solve
from photoforce.solve.network import RIDGE, inverse_diagonal
from photoforce.solve.optimise import project_cone
from photoforce.tables import WALL

EXACT = 1e-9  # relative: the block recursion and a dense inverse agree to round-off


def lattice_contacts(nx: int, ny: int) -> pd.DataFrame:
    """Directed contact rows of an nx × ny square lattice of grains, left column on a wall.

    Grain g = iy·nx + ix; a contact to the right (β = 0) and one up (β = π/2) neighbour,
    both rows with one ``contact_id``; the left column touches the left wall (β = π).
    """
    rows, cid = [], 0
    for iy in range(ny):
        for ix in range(nx):
            g = iy * nx + ix
            if ix == 0:
                rows.append((cid, g, WALL, "left", np.pi))
                cid += 1
            for dx, dy, beta in ((1, 0, 0.0), (0, 1, np.pi / 2)):
                if ix + dx < nx and iy + dy < ny:
                    h = (iy + dy) * nx + ix + dx
                    rows += [(cid, g, h, "", beta), (cid, h, g, "", beta + np.pi)]
                    cid += 1
    table = pd.DataFrame(rows, columns=["contact_id", "i", "j", "wall", "beta"])
    return table.sort_values(["i", "contact_id"], kind="stable").reset_index(drop=True)


def random_fits(contacts: pd.DataFrame, n_grains: int, frictionless: bool, rng,
                unsolved=()) -> tuple[list, list]:
    """One GrainFit per grain with random SPD information, gradient and balance rows.

    Grains in ``unsolved`` have no fit (θ None).
    """
    rows_of = contacts.groupby("i").indices
    d = 1 if frictionless else 2
    fits, rows = [], []
    for g in range(n_grains):
        rr = rows_of.get(g, np.array([], int))
        rows.append(rr)
        m = d * rr.size
        nan = np.full(rr.size, np.nan)
        if g in unsolved or not rr.size:
            fits.append(solve.GrainFit(nan, nan.copy(), nan.copy(), nan.copy()))
            continue
        a = rng.normal(size=(m + 3, m))
        theta = rng.uniform(0.5, 2.0, m)
        if not frictionless:
            theta[1::2] *= 0.1
        fits.append(solve.GrainFit(
            nan, nan.copy(), nan.copy(), nan.copy(), theta=theta, information=a.T @ a,
            gradient=0.1 * rng.normal(size=m),
            balance_rows=0.3 * solve.balance_matrix(contacts["beta"].to_numpy()[rr],
                                                     frictionless)))
    return fits, rows


def dense_reference(fits, rows, contacts, frictionless, mu):
    """The reconciled forces and errors by dense algebra on the whole normal system."""
    units, unit_of_row = np.unique(contacts["contact_id"], return_inverse=True)
    d = 1 if frictionless else 2
    n = units.size * d
    mat, rhs = np.zeros((n, n)), np.zeros(n)
    for fit, rr in zip(fits, rows, strict=True):
        if fit.theta is None:
            continue
        index = (d * unit_of_row[rr][:, None] + np.arange(d)).ravel()
        mat[np.ix_(index, index)] += fit.information + fit.balance_rows.T @ fit.balance_rows
        rhs[index] += fit.information @ fit.theta - fit.gradient
    seen = np.flatnonzero(np.diag(mat) != 0)
    sub = mat[np.ix_(seen, seen)]
    sub += np.eye(seen.size) * RIDGE * np.abs(np.diag(sub)).max()
    x, var = np.full(n, np.nan), np.full(n, np.nan)
    x[seen] = np.linalg.solve(sub, rhs[seen])
    var[seen] = np.diag(np.linalg.inv(sub))
    seen_units = np.isfinite(x.reshape(-1, d)[:, 0])
    x = project_cone(np.nan_to_num(x), mu, frictionless).reshape(-1, d)
    err = np.sqrt(var).reshape(-1, d)
    f_n = np.where(seen_units, x[:, 0], np.nan)
    f_t = np.where(seen_units, 0.0 if frictionless else x[:, 1], np.nan)
    e_t = np.where(seen_units, 0.0, np.nan) if frictionless else err[:, 1]
    return f_n[unit_of_row], f_t[unit_of_row], err[:, 0][unit_of_row], e_t[unit_of_row]


@pytest.mark.parametrize("frictionless", [False, True])
def test_reconcile_errors_are_the_exact_diagonal_of_the_inverse(frictionless):
    rng = np.random.default_rng(3 + frictionless)
    nx, ny = 9, 7
    contacts = lattice_contacts(nx, ny)
    # grain 0 unsolved: its wall contact is seen by no grain (NaN), its lattice contacts
    # from one side; a corner grain unsolved too.
    fits, rows = random_fits(contacts, nx * ny, frictionless, rng, unsolved={0, nx * ny - 1})
    got = solve.reconcile(fits, rows, contacts, frictionless, 0.5)
    want = dense_reference(fits, rows, contacts, frictionless, 0.5)
    for g, w, name in zip(got[:4], want, ("f_n", "f_t", "f_n_err", "f_t_err"), strict=True):
        assert np.array_equal(np.isnan(g), np.isnan(w)), name
        assert np.allclose(g, w, rtol=EXACT, atol=0, equal_nan=True), name
    wall_of_grain_0 = (contacts["i"] == 0) & (contacts["j"] == WALL)
    assert np.isnan(got[2][wall_of_grain_0]).all() and (got[4][wall_of_grain_0] == 0).all()
    assert set(np.unique(got[4])) == {0, 1, 2}


def test_errors_skipped_on_request_leave_the_forces_alone():
    rng = np.random.default_rng(5)
    contacts = lattice_contacts(4, 4)
    fits, rows = random_fits(contacts, 16, False, rng)
    full = solve.reconcile(fits, rows, contacts, False, 0.5)
    quick = solve.reconcile(fits, rows, contacts, False, 0.5, errors=False)
    assert np.array_equal(full[0], quick[0]) and np.array_equal(full[1], quick[1])
    assert np.isnan(quick[2]).all() and np.isnan(quick[3]).all()


def block_sparse_spd(n_blocks: int, size: int, couplings, rng) -> sp.csr_matrix:
    """SPD matrix of ``n_blocks`` unknown groups of ``size``; each coupling (a, b, ...)
    adds a random SPD block over those groups (like a grain over its contacts)."""
    n = n_blocks * size
    rows, cols, vals = [], [], []
    for groups in couplings:
        index = (np.asarray(groups)[:, None] * size + np.arange(size)).ravel()
        a = rng.normal(size=(index.size + 1, index.size))
        ii, jj = np.meshgrid(index, index, indexing="ij")
        rows.append(ii.ravel())
        cols.append(jj.ravel())
        vals.append((a.T @ a).ravel())
    mat = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(n, n))
    return (mat + sp.identity(n) * 1e-2).tocsr()


def grid_couplings(side: int):
    """Groups of a side × side grid coupled in 2 × 2 cells (a 2D network, levels ~ side)."""
    return [(iy * side + ix, iy * side + ix + 1, (iy + 1) * side + ix, (iy + 1) * side + ix + 1)
            for iy in range(side - 1) for ix in range(side - 1)]


@pytest.mark.parametrize("case", ["grid", "chain", "components", "one block", "diagonal"])
def test_inverse_diagonal_equals_the_dense_inverse(case):
    rng = np.random.default_rng(len(case))
    if case == "grid":  # wide levels: blocks of many BFS levels' worth
        mat = block_sparse_spd(18 * 18, 2, grid_couplings(18), rng)
    elif case == "chain":  # narrow levels merged into blocks
        mat = block_sparse_spd(300, 2, [(k, k + 1) for k in range(299)], rng)
    elif case == "components":  # disconnected pieces of many sizes, isolated unknowns too
        couplings = [(k, k + 1) for k in range(40)] + [(60, 61, 62)] + [
            (100 + iy * 8 + ix, 100 + iy * 8 + ix + 1, 108 + iy * 8 + ix) for iy in range(6)
            for ix in range(7)]
        mat = block_sparse_spd(160, 2, couplings, rng)
    elif case == "one block":
        mat = block_sparse_spd(5, 1, [(0, 1, 2, 3, 4)], rng)
    else:
        mat = sp.diags(rng.uniform(0.5, 2.0, 30)).tocsr()
    want = np.diag(np.linalg.inv(mat.toarray()))
    assert np.allclose(inverse_diagonal(mat), want, rtol=EXACT, atol=0)


def test_inverse_diagonal_of_an_ill_conditioned_network():
    # information spanning 9 decades, as grains with few and many fringes
    rng = np.random.default_rng(9)
    mat = block_sparse_spd(15 * 15, 2, grid_couplings(15), rng)
    scale = sp.diags(np.exp(rng.uniform(-10, 10, mat.shape[0])))
    mat = (scale @ mat @ scale).tocsr()
    want = np.diag(np.linalg.inv(mat.toarray()))
    assert np.allclose(inverse_diagonal(mat), want, rtol=1e-6, atol=0)
