"""Reader for the solved-force matrix sets that RigidLibrary analyses (PeGS v1 output).

One frame is a set of files sharing a prefix (e.g. ``DSC05412_solved_Tracke_``)::

    <prefix>ParticleData.dlm               id, x, y, r[, extra]   (px, comma-separated)
    <prefix>NormWeightedAdjacencyMatrix.dlm  N × N normal forces
    <prefix>TanWeightedAdjacencyMatrix.dlm   N × N tangential forces
    <prefix>AbsWeightedAdjacencyMatrix.dlm   N × N force magnitudes (optional)
    <prefix>bonds.txt                       i, j, flag, f_t, f_n   (whitespace; optional)

Layout, as RigidLibrary's reader uses it: row k of ParticleData is particle k;
entry [k, l] of a matrix is the force on particle k at its contact with particle
l (zero where there is none), so a contact solved from both sides appears at
[k, l] and [l, k] (often with slightly different values: each grain is fitted on
its own), and one solved from one side only appears once. The fifth
ParticleData column, when present, is kept as ``extra`` (its meaning differs
between data sets). ``bonds.txt`` lists each contact once, by 0-based
ParticleData rows, with the force on the first particle (column order inferred
from the shipped examples: the tangential force is the signed one, the normal
the positive one; the flag column is kept as ``bond_flag``); it is read when the
matrices are absent, and both directed rows get the same f_n, f_t
(reciprocity, :mod:`photoforce.tables`). The sign of f_t follows PeGS
(:mod:`photoforce.pegs_format`): ``tangential_sign`` +1 by default.

Walls are not in this format: grains at the boundary carry unknown wall forces
(:mod:`photoforce.states` leaves out boundary grains whose net force is an
outlier). Malformed files raise a one-line
:class:`~photoforce.tables.TableError` naming the file (and line).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from photoforce.errors import InputError

from .io import natural_key
from .pegs_format import directed_contacts, read_numbers
from .tables import TableError, check_contacts, check_grains

PARTICLES = "ParticleData.dlm"
NORMAL = "NormWeightedAdjacencyMatrix.dlm"
TANGENTIAL = "TanWeightedAdjacencyMatrix.dlm"
ABSOLUTE = "AbsWeightedAdjacencyMatrix.dlm"
BONDS = "bonds.txt"


def find_rigid_sets(directory: str | Path) -> list[str]:
    """The frame prefixes in a folder: ParticleData plus the two matrices or a bonds file.

    Natural order (``DSC_2`` before ``DSC_10``); a prefix with particle data but
    neither forces is a one-line TableError naming the missing files.
    """
    directory = Path(directory)
    prefixes = sorted((p.name[: -len(PARTICLES)] for p in directory.glob(f"*{PARTICLES}")),
                      key=natural_key)
    for prefix in prefixes:
        matrices = all((directory / f"{prefix}{name}").is_file() for name in (NORMAL, TANGENTIAL))
        if not matrices and not (directory / f"{prefix}{BONDS}").is_file():
            raise TableError(f"{directory / (prefix + PARTICLES)}: no forces beside it "
                             f"({prefix}{NORMAL} and {prefix}{TANGENTIAL}, or {prefix}{BONDS})")
    return prefixes


def _columns(path: Path) -> int:
    """Comma-separated values on the first non-blank line of a file."""
    try:
        with path.open() as fh:
            for line in fh:
                if line.strip():
                    return line.count(",") + 1
    except OSError as exc:
        raise TableError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise TableError(f"{path}: not a text file") from None
    raise TableError(f"{path}: no data rows")


def _matrix(path: Path, n: int, particles: Path) -> np.ndarray:
    """An N × N force matrix (N: the particles of ``particles``)."""
    values, _ = read_numbers(path, n)
    if values.shape[0] != n:
        raise TableError(f"{path}: {values.shape[0]} rows of {n} values, expected {n} × {n} "
                         f"({particles.name} has {n} particles)")
    diagonal = np.flatnonzero(np.diag(values) != 0)
    if len(diagonal):
        raise TableError(f"{path}: particle row {diagonal[0] + 1} in contact with itself "
                         "(non-zero diagonal)")
    return values


def read_rigid_set(directory: str | Path, prefix: str, *, meters_per_pixel: float,
                   tangential_sign: float = 1.0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Read one frame's file set (module docstring: layout).

    Parameters
    ----------
    directory, prefix
        The folder and the file names' common prefix (e.g. ``DSC05412_solved_Tracke_``).
    meters_per_pixel
        Image scale (m/px).
    tangential_sign
        +1 (PeGS's convention, the default) or −1.

    Returns
    -------
    grains : pandas.DataFrame
        ``id, x_px, y_px, r_px, x, y, r`` (m) and ``extra`` when present.
    contacts : pandas.DataFrame
        Directed rows ``contact_id, i, j, wall, beta, f_n, f_t`` (N) and ``f_abs``
        (from the Abs matrix, NaN without it) or ``bond_flag`` (from bonds.txt).
    """
    if not meters_per_pixel > 0:
        raise InputError(f"read_rigid: meters_per_pixel must be > 0, got {meters_per_pixel}")
    if tangential_sign not in (1.0, -1.0):
        raise InputError(f"read_rigid: tangential_sign must be +1 or -1, got {tangential_sign}")
    directory = Path(directory)
    particles = directory / f"{prefix}{PARTICLES}"
    ncols = _columns(particles)
    if ncols not in (4, 5):
        raise TableError(f"{particles}: expected 4 or 5 comma-separated values (id, x, y, r"
                         f"[, extra]), got {ncols}")
    p, lines = read_numbers(particles, ncols, (0,))
    if (p[:, 3] <= 0).any():
        k = int(np.flatnonzero(p[:, 3] <= 0)[0])
        raise TableError(f"{particles}:{lines[k]}: radius must be > 0, got {p[k, 3]}")
    grains = pd.DataFrame({"id": p[:, 0].astype(int), "x_px": p[:, 1], "y_px": p[:, 2],
                           "r_px": p[:, 3]})
    if grains["id"].duplicated().any():
        k = int(np.flatnonzero(grains["id"].duplicated().to_numpy())[0])
        raise TableError(f"{particles}:{lines[k]}: particle {grains['id'][k]} appears twice")
    for c in ("x", "y", "r"):
        grains[c] = grains[f"{c}_px"] * meters_per_pixel
    if ncols == 5:
        grains["extra"] = p[:, 4]
    n = len(grains)
    ids, xy = grains["id"].to_numpy(), grains[["x_px", "y_px"]].to_numpy()
    if (directory / f"{prefix}{NORMAL}").is_file():
        f_n = _matrix(directory / f"{prefix}{NORMAL}", n, particles)
        f_t = _matrix(directory / f"{prefix}{TANGENTIAL}", n, particles)
        k, l = np.nonzero((f_n != 0) | (f_t != 0))
        absolute = directory / f"{prefix}{ABSOLUTE}"
        f_abs = _matrix(absolute, n, particles)[k, l] if absolute.is_file() else np.nan
        contacts = directed_contacts(np.zeros(len(k)), ids[k], ids[l], np.full(len(k), ""),
                                     xy[k], xy[l], f_n[k, l], tangential_sign * f_t[k, l])
        contacts["f_abs"] = f_abs
    else:
        bonds = directory / f"{prefix}{BONDS}"
        b, b_lines = read_numbers(bonds, 5, (0, 1), sep=None)
        k, l = b[:, 0].astype(int), b[:, 1].astype(int)
        pair = pd.DataFrame({"a": np.minimum(k, l), "b": np.maximum(k, l)})
        problems = [((k < 0) | (k >= n) | (l < 0) | (l >= n),
                     f"particle row out of range 0..{n - 1} ({particles.name} has {n})"),
                    (k == l, "particle in contact with itself"),
                    (pair.duplicated().to_numpy(), "contact listed twice")]
        bad = np.logical_or.reduce([rows for rows, _ in problems])
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            message = next(text for rows, text in problems if rows[first])
            raise TableError(f"{bonds}:{b_lines[first]}: {message}: {k[first]} {l[first]}")
        i, j = np.r_[k, l], np.r_[l, k]
        contacts = directed_contacts(np.zeros(len(i)), ids[i], ids[j], np.full(len(i), ""),
                                     xy[i], xy[j], np.r_[b[:, 4], b[:, 4]],
                                     tangential_sign * np.r_[b[:, 3], b[:, 3]])
        contacts["bond_flag"] = np.r_[b[:, 2], b[:, 2]]
    contacts = contacts.drop(columns="frame")
    source = str(directory / prefix)
    check_grains(grains, source=source)
    check_contacts(contacts, grains, source=source)
    return grains, contacts


def read_rigid(directory: str | Path, *, meters_per_pixel: float, tangential_sign: float = 1.0,
               ) -> tuple[list[tuple[pd.DataFrame, pd.DataFrame]], list[str]]:
    """Every frame set of a folder (:func:`find_rigid_sets`): ([(grains, contacts)], labels).

    Labels are the prefixes without a trailing ``_`` (``DSC05412_solved_Tracke``).
    """
    prefixes = find_rigid_sets(directory)
    if not prefixes:
        raise TableError(f"{directory}: no *{PARTICLES} files (not a RigidLibrary matrix set)")
    frames = [read_rigid_set(directory, p, meters_per_pixel=meters_per_pixel,
                             tangential_sign=tangential_sign) for p in prefixes]
    return frames, [re.sub(r"_+$", "", p) or p for p in prefixes]
