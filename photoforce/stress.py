"""Grain force-moment tensors and whole-frame stress (DESIGN.md §2).

Compression positive: ``Σ_i = −Σ_c r_ic ⊗ f_c`` with ``r_ic`` from grain i's
centre to contact c and ``f_c`` the force on i (:func:`photoforce.tables.force_vectors`),
so ``Γ_i = Tr Σ_i = Σ_c R_i f_n,c`` and ``τ_i = s1 − s2``. Units: N·m (force × length).

``r_ic`` is taken from the contact-point columns ``x, y`` of the contact table
where they are present and finite, else ``R_i (cos β, sin β)``. In a periodic
cell pass ``box=(Lx, Ly)`` so that contact points are taken by minimum image.

Every function works per frame when both tables carry a ``frame`` column.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pandas as pd

from .tables import WALL, TableError, check_contacts, check_grains, force_vectors


def frames(grains: pd.DataFrame, contacts: pd.DataFrame) -> Iterator[tuple]:
    """Yield ``(frame, grains, contacts)`` per frame (frame ``None`` without a frame column)."""
    if "frame" not in grains.columns:
        yield None, grains, contacts
        return
    if "frame" not in contacts.columns:
        raise TableError("grain table has a frame column but the contact table has none")
    by_frame = dict(tuple(contacts.groupby("frame", sort=False)))
    for frame, g in grains.groupby("frame", sort=True):
        c = by_frame.get(frame, contacts.iloc[:0])
        yield frame, g, c


def _principal(sxx, sxy, syy):
    """Eigenvalues s1 >= s2 and the angle (rad, in (−π/2, π/2]) of the s1 axis."""
    mean = 0.5 * (sxx + syy)
    half = np.hypot(0.5 * (sxx - syy), sxy)
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    return mean + half, mean - half, angle


def _lever_arms(grains: pd.DataFrame, contacts: pd.DataFrame, box) -> np.ndarray:
    """r_ic (m) per contact row: contact point minus centre, else R_i (cos β, sin β)."""
    gx = grains.set_index("id")
    cx = gx.loc[contacts["i"], "x"].to_numpy(dtype=float)
    cy = gx.loc[contacts["i"], "y"].to_numpy(dtype=float)
    radius = gx.loc[contacts["i"], "r"].to_numpy(dtype=float)
    beta = contacts["beta"].to_numpy(dtype=float)
    arm = np.column_stack((radius * np.cos(beta), radius * np.sin(beta)))
    if {"x", "y"} <= set(contacts.columns):
        point = np.column_stack((contacts["x"].to_numpy(dtype=float) - cx,
                                 contacts["y"].to_numpy(dtype=float) - cy))
        if box is not None:
            lengths = np.asarray(box, dtype=float)
            point -= lengths * np.round(point / lengths)
        ok = np.isfinite(point).all(axis=1)
        arm[ok] = point[ok]
    return arm


def _one_frame_stress(grains, contacts, box, source):
    check_grains(grains, source=f"{source} (grains)")
    check_contacts(contacts, grains, source=f"{source} (contacts)")
    arm = _lever_arms(grains, contacts, box)
    force = force_vectors(contacts)
    index = pd.Index(grains["id"]).get_indexer(contacts["i"])
    n = len(grains)
    tensor = np.zeros((n, 2, 2))
    np.add.at(tensor, index, -arm[:, :, None] * force[:, None, :])
    out = grains.loc[:, [c for c in grains.columns if c in ("frame", "id", "x", "y", "r")]].copy()
    out["sxx"], out["sxy"] = tensor[:, 0, 0], tensor[:, 0, 1]
    out["syx"], out["syy"] = tensor[:, 1, 0], tensor[:, 1, 1]
    sym = 0.5 * (out["sxy"].to_numpy() + out["syx"].to_numpy())
    s1, s2, angle = _principal(out["sxx"].to_numpy(), sym, out["syy"].to_numpy())
    out["gamma"] = out["sxx"] + out["syy"]
    out["tau"], out["s1"], out["s2"], out["angle"] = s1 - s2, s1, s2, angle
    out["n_contacts"] = np.bincount(index, minlength=n)
    for extra in ("rattler", "size_class", "edge"):
        if extra in grains.columns:
            out[extra] = grains[extra].to_numpy()
    return out.reset_index(drop=True)


def grain_stress(
    grains: pd.DataFrame,
    contacts: pd.DataFrame,
    *,
    box: tuple[float, float] | None = None,
    source: str = "stress",
) -> pd.DataFrame:
    """Per-grain force-moment tensor Σ_i and its invariants, one row per grain.

    Columns: ``[frame,] id, x, y, r`` (m), ``sxx, sxy, syx, syy`` (N·m, the full
    tensor ``Σ_i[a, b] = −Σ_c r_a f_b``), ``gamma`` = Tr Σ_i, ``s1 >= s2`` and
    ``tau = s1 − s2`` of the symmetric part (N·m), ``angle`` (rad, from +x towards
    +y, of the s1 axis), ``n_contacts`` (contact rows acting on the grain), and
    ``rattler``/``size_class``/``edge`` copied when present. For a torque-balanced
    grain ``sxy == syx`` and ``tau = sqrt(gamma² − 4 det Σ_i)``.
    A contact table without rows gives Σ_i = 0 for every grain (no contacts).
    Raises :class:`~photoforce.tables.TableError` (one line) for an empty grain
    table, missing columns, unknown grain ids or non-finite forces.
    """
    parts = [
        _one_frame_stress(g, c, box, source if f is None else f"{source} frame {f}")
        for f, g, c in frames(grains, contacts)
    ]
    return pd.concat(parts, ignore_index=True)


def stress_inputs(grains: pd.DataFrame, contacts: pd.DataFrame) -> tuple[np.ndarray, pd.DataFrame]:
    """The grains whose stress is measured, and the contact rows their stress is made of.

    The rule (``photoforce.tables``, "stage contract"): a grain's Σ_i is known when
    every one of its *valid* contacts is solved and the grain is not cut by the
    image border or a wall (``edge``: contacts may lie outside the image). Rejected
    candidates (``valid`` False) are not contacts and do not count; a grain with no
    valid contact carries no force (Σ_i = 0, a rattler: measured, not missing).
    Tables without ``valid``/``solved``/``edge`` (simulations, truth tables) count
    every row as valid and solved when its force is finite.

    Returns ``(known, used)``: a bool array over the grain rows, and the solved valid
    contact rows acting on those grains (input for :func:`grain_stress`).
    """
    n = len(contacts)
    valid = contacts["valid"].to_numpy(dtype=bool) if "valid" in contacts else np.ones(n, bool)
    finite = np.isfinite(contacts["f_n"].to_numpy(dtype=float)) & np.isfinite(
        contacts["f_t"].to_numpy(dtype=float))
    solved = finite & (contacts["solved"].to_numpy(dtype=bool) if "solved" in contacts else True)
    missing = contacts.loc[valid & ~solved, "i"]
    known = ~grains["id"].isin(missing).to_numpy()
    if "edge" in grains:
        known &= ~grains["edge"].to_numpy(dtype=bool)
    used = contacts[valid & solved & contacts["i"].isin(grains["id"][known]).to_numpy()]
    return known, used


def measured_stress(
    grains: pd.DataFrame, contacts: pd.DataFrame
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Σ_i of the grains whose stress is measured (:func:`stress_inputs`), and the frame's Σ.

    Returns the grain table with ``sxx, sxy, syx, syy, gamma, tau, angle`` (N·m; NaN
    where not measured) and ``stress_valid`` added, and the :func:`frame_stress` row(s)
    over the measured grains (an empty table when there are none). The frame sum
    leaves out unmeasured grains: compare ``n_grains`` of the frame row with the grain
    count before reading it as the whole packing's stress.
    """
    known, used = stress_inputs(grains, contacts)
    columns = [c for c in ("frame", "id", "x", "y", "r") if c in grains.columns]
    tensor = ["sxx", "sxy", "syx", "syy", "gamma", "tau", "angle"]
    out = grains.drop(columns=[c for c in tensor + ["stress_valid"] if c in grains.columns])
    if known.any():
        # every grain enters (a measured grain's neighbour may be unmeasured); only the
        # measured ones keep their tensor
        per_grain = grain_stress(grains[columns], used)
        per_grain.loc[~known, tensor] = np.nan
        out[tensor] = per_grain[tensor].to_numpy()
        whole = frame_stress(per_grain[known])
    else:
        out = out.assign(**{c: np.nan for c in tensor})
        whole = pd.DataFrame()
    out["stress_valid"] = known
    return out, whole


def frame_stress(grain_table: pd.DataFrame, *, exclude_rattlers: bool = False) -> pd.DataFrame:
    """Whole-frame Σ = Σ_i Σ_i from a :func:`grain_stress` table, one row per frame.

    Columns: ``[frame,] n_grains, sxx, sxy, syy`` (N·m; ``sxy`` the symmetric
    part), ``gamma`` = Tr Σ, ``tau`` = s1 − s2 of Σ, ``gamma_per_grain`` (γ = ⟨Γ_i⟩),
    ``tau_per_grain`` (τ of Σ/N), ``tau_over_gamma`` and ``angle`` (rad, of the
    larger-eigenvalue, i.e. most compressed, axis). With ``exclude_rattlers`` grains
    flagged ``rattler`` are left out of N and of the sums.
    """
    table = grain_table
    if exclude_rattlers and "rattler" in table.columns:
        table = table[~table["rattler"].astype(bool)]
    keys = ["frame"] if "frame" in table.columns else []
    groups = table.groupby(keys) if keys else [((None,), table)]
    rows = []
    for key, g in groups:
        sxx, syy = g["sxx"].sum(), g["syy"].sum()
        sxy = 0.5 * (g["sxy"].sum() + g["syx"].sum())
        s1, s2, angle = _principal(sxx, sxy, syy)
        n = len(g)
        gamma = sxx + syy
        row = {"n_grains": n, "sxx": sxx, "sxy": sxy, "syy": syy, "gamma": gamma,
               "tau": s1 - s2, "gamma_per_grain": gamma / n,
               "tau_per_grain": (s1 - s2) / n,
               "tau_over_gamma": (s1 - s2) / gamma if gamma != 0 else float("nan"),
               "angle": angle}
        if keys:
            row = {"frame": key[0], **row}
        rows.append(row)
    return pd.DataFrame(rows)


def stress_tensor(frame_row) -> np.ndarray:
    """The symmetric 2×2 Σ (N·m) of one :func:`frame_stress` row."""
    return np.array([[frame_row["sxx"], frame_row["sxy"]], [frame_row["sxy"], frame_row["syy"]]])


def contact_numbers(
    grains: pd.DataFrame,
    contacts: pd.DataFrame,
    *,
    min_contacts: int = 3,
    min_force: float = 0.0,
) -> pd.DataFrame:
    """Contact number and rattler flag per grain: columns ``[frame,] id, z, rattler``.

    A contact counts when its ``f_n > min_force`` (N); wall contacts count. Rattlers
    are removed iteratively: a grain with fewer than ``min_contacts`` counted
    contacts with non-rattlers (3 for frictionless disks, 2 is usual with friction)
    is a rattler. ``z`` is the final count (0 for rattlers).
    """
    parts = []
    for f, g, c in frames(grains, contacts):
        check_contacts(c, g, source="contact_numbers", forces=True)
        c = c[c["f_n"].to_numpy(dtype=float) > min_force]
        ids = pd.Index(g["id"])
        i, j = ids.get_indexer(c["i"]), ids.get_indexer(c["j"])
        wall = c["j"].to_numpy() == WALL
        alive = np.ones(len(g), dtype=bool)
        while True:
            counted = alive[i] & (wall | alive[j])
            z = np.bincount(i[counted], minlength=len(g))
            drop = alive & (z < min_contacts)
            if not drop.any():
                break
            alive &= ~drop
        out = pd.DataFrame({"id": g["id"].to_numpy(), "z": np.where(alive, z, 0),
                            "rattler": ~alive})
        if f is not None:
            out.insert(0, "frame", f)
        parts.append(out)
    return pd.concat(parts, ignore_index=True)


def mean_contact_number(
    grains: pd.DataFrame,
    contacts: pd.DataFrame,
    *,
    min_contacts: int = 3,
    min_force: float = 0.0,
) -> float:
    """Mean contact number z of non-rattlers (all frames pooled); see :func:`contact_numbers`."""
    table = contact_numbers(grains, contacts, min_contacts=min_contacts, min_force=min_force)
    kept = table[~table["rattler"]]
    if kept.empty:
        raise ValueError("mean_contact_number: every grain is a rattler")
    return float(kept["z"].mean())
