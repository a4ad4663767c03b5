"""The two tables every stage passes on: grains and contacts.

Grain table, one row per grain:

=============  =====  ====================================================
column         unit   meaning
=============  =====  ====================================================
id             —      integer grain id, unique within a frame
x, y, r        m      centre (image frame: x = column, y = row, y down), radius
x_px, y_px,    px     the same at the image edge (absent for pure simulations)
r_px
=============  =====  ====================================================

Optional grain columns: ``size_class`` (str), ``z`` (contact number),
``rattler`` (bool), ``edge`` (bool: cut by the image border or a wall),
``frame`` (int).

Contact table, *directed*: one row per grain per contact. A grain–grain
contact appears twice, as (i, j) and (j, i), sharing ``contact_id``; a
grain–wall contact appears once with ``j = WALL`` and the wall's name in
``wall``.

=============  =====  ====================================================
column         unit   meaning
=============  =====  ====================================================
contact_id     —      id shared by both rows of one contact
i              —      grain the force acts on
j              —      neighbour grain id, or ``WALL`` (-1)
wall           —      wall name (``left``, ``right``, ``top``, ``bottom``) or ""
beta           rad    contact angle seen from i's centre, from +x towards +y
f_n            N      normal force on i, > 0 compressive (towards i's centre)
f_t            N      tangential force on i along t̂ = (−sin β, cos β)
=============  =====  ====================================================

The force on i is ``f = −f_n n̂_out + f_t t̂`` with ``n̂_out = (cos β, sin β)``.
With this convention both rows of a grain–grain contact carry the *same*
``f_n`` and ``f_t`` (reciprocity f_ji = −f_ij flips n̂_out and t̂ together).
Optional contact columns: ``x, y`` (m) and ``x_px, y_px`` of the contact
point, ``overlap`` (m), ``frame``, evidence and error columns added by stages.

Stage contract
--------------
Which rows each stage consumes, and the status columns that say so. Every
stage keeps the rows it does not use (nothing is silently dropped) and says
why in a column.

=================  =========================  ==========================================
stage              consumes                   adds
=================  =========================  ==========================================
detect             the particle image; in     grain rows; ``edge`` (bool: cut by the
                   the single layout the one  image border, less its padding, or a
                   image, fringes and all     wall), ``size_class``
contacts           every grain row; the       candidate contact rows, both directions;
                   fringe image               ``valid`` (bool: a contact, by its lit
                                              share and gap evidence), ``lit_i``,
                                              ``lit_j``, ``g2_i``, ``g2_j``, ``gap_px``
solve              grains; contact rows with  grain ``solved``, ``flag``, fit
                   ``valid`` True (the rest   quality and levels (``residual``,
                   are returned unfitted,     ``misfit`` and ``n_pixels`` per block of
                   ``solved`` False)          ``binning`` px), the frame's model
                                              terms (``model_terms``,
                                              ``response_gamma``, ``bandwidth``,
                                              ``leak``, ``blur_px``,
                                              ``contact_width_px``) and its
                                              ``error_scale``; contact
                                              ``f_n``, ``f_t`` (NaN when unknown),
                                              ``solved``, ``flag``, errors
                                              (``f_n_err``, ``f_t_err``: the
                                              fits' standard errors times
                                              ``error_scale`` where measured)
stress             grains with                grain ``sxx … angle`` (NaN when not
                   ``stress_valid``; their    measured) and ``stress_valid``; the
                   valid, solved contacts     frame's Σ over those grains
correlation        grains with                S(q), cuts, K(γ)
                   ``stress_valid`` (all of
                   them when absent)
=================  =========================  ==========================================

Status columns:

- contact ``valid``: the candidate is a contact (a lit share of its evidence
  squares — fringes departing from the grain's unloaded level by more than the
  image's own noise and a share of its fringe amplitude — and a touching gap;
  ``photoforce.contacts``). ``valid`` False rows are rejected candidates, kept
  for QC; they are not contacts and never count (not in ``n_contacts`` of the
  summary, not in a grain's stress).
- contact ``solved``: the row has a force (finite ``f_n``, ``f_t``) that the
  solver trusts; ``flag`` says why not otherwise.
- grain ``solved``: the grain's own fit reproduces its image (forces fitted);
  grain ``flag``: "" or comma-separated reasons — unsolvable (``no_contacts``,
  ``one_contact``, ``edge``, ``saturated``, ``too_few_pixels``), untrusted
  (``poor_fit``; with ``unresolved``: the fitted fringes are finer than the
  pixels, over 0.5 fringe/px, on most of the disk, where a branch a few fringes
  off fits about as well as the right one; with ``unbalanced``: the fit's own
  loads leave a net force and torque over half their sum; with ``residual``: the fit's
  residual birefringence, 0.1 fringe RMS or more, carries more fringes than its loads
  — Σ f_n / 2 over the one-fringe force — so the loads are not told apart from it; with
  ``levels``: a dark-field fit whose bright fringe, background + gain, lies beyond 1.5 ×
  full scale while no fitted pixel reaches 0.9 of it, so the loads trade off against
  the gain; with ``disagrees``: two or more of its grain–grain contacts are contested, the
  neighbour's own fit of each off from this grain's by over 5 % and 3 × the frame's
  median two-sided disagreement, ``photoforce.solve.agreement``),
  or solved with a caution
  (``not_converged``, ``ill_conditioned``).
- grain ``stress_valid``: Σ_i is measured — every *valid* contact of the grain
  is solved (from its own fit or its neighbour's, after reconciliation) and
  the grain is not ``edge``. A grain without valid contacts is a rattler:
  Σ_i = 0, measured. :func:`photoforce.stress.stress_inputs` is the one
  function that applies this rule.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from photoforce.errors import InputError

WALL = -1
WALL_NAMES = ("left", "right", "top", "bottom")
GRAIN_COLUMNS = ("id", "x", "y", "r")
CONTACT_COLUMNS = ("contact_id", "i", "j", "wall", "beta", "f_n", "f_t")


class TableError(InputError):
    """A grain or contact table that breaks the schema; the message names the source."""


def _require(df: pd.DataFrame, columns, what: str, source: str) -> None:
    if not isinstance(df, pd.DataFrame):
        raise TableError(f"{source}: {what} must be a pandas DataFrame, got {type(df).__name__}")
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise TableError(f"{source}: {what} lacks column(s) {', '.join(missing)}")


def _finite(df: pd.DataFrame, columns, what: str, source: str) -> None:
    for c in columns:
        values = df[c].to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise TableError(
                f"{source}: {what} column {c!r} has {int(bad.sum())} non-finite value(s), "
                f"first at row {row}"
            )


def check_grains(grains: pd.DataFrame, source: str = "grain table") -> pd.DataFrame:
    """Validate a grain table (see module docstring); return it unchanged."""
    _require(grains, GRAIN_COLUMNS, "grain table", source)
    if len(grains) == 0:
        raise TableError(f"{source}: grain table is empty")
    _finite(grains, ("x", "y", "r"), "grain table", source)
    if (grains["r"].to_numpy(dtype=float) <= 0).any():
        raise TableError(f"{source}: grain table has radius <= 0")
    if grains["id"].duplicated().any():
        dup = grains["id"][grains["id"].duplicated()].iloc[0]
        raise TableError(f"{source}: grain id {dup} appears more than once")
    return grains


def check_contacts(
    contacts: pd.DataFrame,
    grains: pd.DataFrame | None = None,
    source: str = "contact table",
    forces: bool = True,
) -> pd.DataFrame:
    """Validate a contact table; with ``grains``, also that every id it names exists.

    ``forces=False`` checks geometry only (before the solve, f_n/f_t may be absent).
    """
    columns = CONTACT_COLUMNS if forces else ("contact_id", "i", "j", "wall", "beta")
    _require(contacts, columns, "contact table", source)
    _finite(contacts, ("beta",) + (("f_n", "f_t") if forces else ()), "contact table", source)
    if grains is not None:
        known = set(grains["id"].to_numpy().tolist())
        named = set(contacts["i"].to_numpy().tolist())
        named |= set(contacts.loc[contacts["j"] != WALL, "j"].to_numpy().tolist())
        unknown = sorted(named - known)
        if unknown:
            raise TableError(
                f"{source}: contact table names {len(unknown)} unknown grain id(s), "
                f"e.g. {unknown[:5]}"
            )
    walls = contacts.loc[contacts["j"] == WALL, "wall"]
    odd = sorted(set(walls.astype(str)) - set(WALL_NAMES))
    if odd:
        raise TableError(f"{source}: wall contact(s) with unknown wall name(s) {odd}")
    return contacts


def force_vectors(contacts: pd.DataFrame) -> np.ndarray:
    """Force on grain i of each row as (n, 2) array in N: f = −f_n n̂_out + f_t t̂."""
    beta = contacts["beta"].to_numpy(dtype=float)
    f_n = contacts["f_n"].to_numpy(dtype=float)
    f_t = contacts["f_t"].to_numpy(dtype=float)
    c, s = np.cos(beta), np.sin(beta)
    return np.column_stack((-f_n * c - f_t * s, -f_n * s + f_t * c))
