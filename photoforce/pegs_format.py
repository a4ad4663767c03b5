"""Reader and writer for PeGS's text output (PhotoElastic Grain Solver, PeGS / PeGS2).

Two comma-separated files without header (MATLAB ``writematrix``):

``particle_positions.txt`` (or ``centers_tracked.txt``): ``frame, particleID, x, y, r, edge``
    in pixels, image frame (x = column, y = row, y down). ``edge`` is PeGS's
    boundary flag: 0 interior, −1 left, 1 right, 2 the wall at large y (PeGS calls
    it "upper", the *bottom* of the image), −2 the wall at small y (image top).
``Adjacency_list.txt``: ``frame, particleID1, particleID2, tangential, normal``
    one row per solved contact of particle 1, forces in N acting on particle 1;
    ``particleID2 = −1`` is a load-bearing wall contact (at most one per particle
    and frame: PeGS keeps one wall column per particle).

Mapping to photoforce's tables (:mod:`photoforce.tables`):

- a row becomes the directed contact ``i = particleID1``, ``j = particleID2`` (or
  ``WALL`` with the wall named by particle 1's edge flag; a wall row on a grain with
  edge 0 is an error); both rows of a pair share ``contact_id``. A pair that PeGS
  solved on one side only stays one row: the other grain's stress lacks it.
- ``beta`` is the direction of the line of centres from i to j (the contact lies on
  it), for a wall the outward wall normal (left π, right 0, image bottom π/2, top −π/2).
- ``f_n = normal``: PeGS writes |F| cos α with |α| < π/2, > 0 compressive, as ours.
- ``f_t = tangential_sign · tangential``. PeGS writes |F| sin α. From the geometry
  of PeGS's forward model (``StressEngine.m`` called by ``joForceImg.m`` with the
  image row as first coordinate: the force acts along the chord at angle α from the
  inward normal, and that frame is a rotation, not a reflection, of the image
  frame), α > 0 tilts the force towards +t̂ = (−sin β, cos β), so the default is
  ``tangential_sign=+1``. This is derived from the code, not checked against solved
  experimental data; pass −1 if your data says otherwise. Γ_i does not depend on
  it; τ_i and Σ_i do.

In an annular cell PeGS's edge flags −1/+1 mark the inner/outer wall; they still
map to "left"/"right" here, so those wall rows' β is not radial. Their grains are
``edge`` and never measured (:func:`photoforce.stress.stress_inputs`), so Γ_i and
S(q) do not depend on it.

Reading is vectorised (one pandas parse a file, array lookups): 20 frames of
1800 grains take a fraction of a second. Malformed rows raise
:class:`~photoforce.tables.TableError` naming file and line.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np
import pandas as pd

from photoforce.errors import InputError

from .io import atomic_write_text
from .tables import WALL, TableError, check_contacts, check_grains

EDGE_WALLS = {-1: "left", 1: "right", 2: "bottom", -2: "top"}
WALL_EDGES = {name: code for code, name in EDGE_WALLS.items()}
WALL_BETA = {"left": np.pi, "right": 0.0, "bottom": np.pi / 2, "top": -np.pi / 2}
POSITION_FILES = ("particle_positions.txt", "centers_tracked.txt")
ADJACENCY_FILE = "Adjacency_list.txt"


def _line_error(path: Path, number: int, line: str, ncols: int,
                integer_cols: tuple[int, ...], sep: str | None) -> str | None:
    """The one-line message for a malformed data line, or None when it is fine."""
    fields = line.split(sep)
    if len(fields) != ncols:
        kind = "comma-separated " if sep == "," else ""
        return f"{path}:{number}: expected {ncols} {kind}values, got {len(fields)}"
    try:
        values = [float(v) for v in fields]
    except ValueError:
        return f"{path}:{number}: not a number in {line.strip()!r}"
    if not np.isfinite(values).all():
        return f"{path}:{number}: non-finite value in {line.strip()!r}"
    for c in integer_cols:
        if values[c] != int(values[c]):
            return (f"{path}:{number}: column {c + 1} must be an integer, "
                    f"got {fields[c].strip()!r}")
    return None


def read_numbers(path: Path, ncols: int, integer_cols: tuple[int, ...] = (), *,
                 sep: str | None = ",") -> tuple[np.ndarray, np.ndarray]:
    """Parse a headerless table of numbers; returns the (n, ncols) array and line numbers.

    Vectorised (pandas' C parser); a malformed line — wrong column count, not a
    number, non-finite, a non-integer in ``integer_cols`` — is a one-line
    :class:`~photoforce.tables.TableError` naming file and line. ``sep`` is a
    character, or None for runs of whitespace.
    """
    try:
        text = path.read_text()
    except OSError as exc:
        raise TableError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise TableError(f"{path}: not a text file") from None
    data = text.encode("utf-8", "surrogateescape")
    raw = np.frombuffer(data, dtype=np.uint8)
    ends = np.flatnonzero(raw == 10)
    if len(raw) and raw[-1] != 10:
        ends = np.append(ends, len(raw))
    blank = np.zeros(len(ends), dtype=bool)
    starts = np.r_[0, ends[:-1] + 1]
    for match in re.finditer(rb"^[ \t\r]*$", data, re.M):
        line = np.searchsorted(starts, match.start(), side="right") - 1
        if 0 <= line < len(ends) and match.start() <= ends[line]:  # a line, not the end
            blank[line] = True
    numbers = np.flatnonzero(~blank) + 1
    if not len(numbers):
        raise TableError(f"{path}: no data rows")
    if sep is None:
        space = np.zeros(256, dtype=bool)
        space[[9, 10, 13, 32]] = True
        solid = ~space[raw]
        marks = np.flatnonzero(solid & np.r_[True, ~solid[:-1]])  # first character of a field
        counts = np.bincount(np.searchsorted(ends, marks), minlength=len(ends))[~blank]
    else:
        counts = np.bincount(np.searchsorted(ends, np.flatnonzero(raw == ord(sep))),
                             minlength=len(ends))[~blank] + 1
    values = None
    if (counts == ncols).all():
        try:
            values = pd.read_csv(io.StringIO(text), header=None, names=range(ncols),
                                 dtype=float, sep=r"\s+" if sep is None else sep,
                                 engine="c").to_numpy()
        except (ValueError, pd.errors.ParserError):
            values = None
    if values is not None and values.shape == (len(numbers), ncols):
        bad = ~np.isfinite(values).all(axis=1)
        for c in integer_cols:
            bad |= values[:, c] != np.round(values[:, c])
        if not bad.any():
            return values, numbers
        candidates = np.flatnonzero(bad)
    else:
        candidates = range(len(numbers))
    lines = text.split("\n")
    for k in candidates:
        message = _line_error(path, int(numbers[k]), lines[numbers[k] - 1], ncols,
                              integer_cols, sep)
        if message:
            raise TableError(message)
    raise TableError(f"{path}: unreadable table")  # pandas refused lines that parse alone


def find_pegs_files(directory: str | Path) -> tuple[Path, Path]:
    """(positions, adjacency) paths in a PeGS output folder."""
    directory = Path(directory)
    for name in POSITION_FILES:
        if (directory / name).is_file():
            positions = directory / name
            break
    else:
        raise TableError(f"{directory}: none of {', '.join(POSITION_FILES)} found")
    adjacency = directory / ADJACENCY_FILE
    if not adjacency.is_file():
        raise TableError(f"{directory}: {ADJACENCY_FILE} not found")
    return positions, adjacency


def read_pegs(
    positions: str | Path,
    adjacency: str | Path,
    *,
    meters_per_pixel: float,
    tangential_sign: float = 1.0,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Read PeGS positions and adjacency list into (grains, contacts), all frames.

    Grains: ``frame, id, x_px, y_px, r_px, x, y, r`` (m), ``edge`` (bool), ``pegs_edge``
    (PeGS's code). Contacts: ``frame, contact_id, i, j, wall, beta, f_n, f_t`` (N).
    See the module docstring for the sign conventions.
    """
    if not meters_per_pixel > 0:
        raise InputError(f"read_pegs: meters_per_pixel must be > 0, got {meters_per_pixel}")
    if tangential_sign not in (1.0, -1.0):
        raise InputError(f"read_pegs: tangential_sign must be +1 or -1, got {tangential_sign}")
    positions, adjacency = Path(positions), Path(adjacency)
    p, p_lines = read_numbers(positions, 6, (0, 1, 5))
    bad_radius = p[:, 4] <= 0
    bad_edge = ~np.isin(p[:, 5].astype(int), (0, *EDGE_WALLS))
    if (bad_radius | bad_edge).any():
        k = int(np.flatnonzero(bad_radius | bad_edge)[0])
        where = f"{positions}:{p_lines[k]}"
        if bad_radius[k]:
            raise TableError(f"{where}: radius must be > 0, got {p[k, 4]}")
        raise TableError(f"{where}: edge flag must be -2..2, got {int(p[k, 5])}")
    grains = pd.DataFrame({
        "frame": p[:, 0].astype(int), "id": p[:, 1].astype(int),
        "x_px": p[:, 2], "y_px": p[:, 3], "r_px": p[:, 4],
    })
    for c in ("x", "y", "r"):
        grains[c] = grains[f"{c}_px"] * meters_per_pixel
    grains["pegs_edge"] = p[:, 5].astype(int)
    grains["edge"] = grains["pegs_edge"] != 0
    duplicated = grains.duplicated(["frame", "id"]).to_numpy()
    if duplicated.any():
        k = int(np.flatnonzero(duplicated)[0])
        raise TableError(f"{positions}:{p_lines[k]}: particle {grains['id'].iloc[k]} appears "
                         f"twice in frame {grains['frame'].iloc[k]}")

    a, a_lines = read_numbers(adjacency, 5, (0, 1, 2))
    frame, i, j = (a[:, c].astype(int) for c in (0, 1, 2))
    lookup = pd.MultiIndex.from_arrays([grains["frame"], grains["id"]])
    gi = lookup.get_indexer(pd.MultiIndex.from_arrays([frame, i]))
    gj = lookup.get_indexer(pd.MultiIndex.from_arrays([frame, j]))
    wall_row = j == WALL
    edge = grains["pegs_edge"].to_numpy()[np.maximum(gi, 0)]
    repeats = pd.DataFrame({"f": frame, "i": i, "j": j}).duplicated().to_numpy()

    def first(k):  # the line where row k's contact first appeared
        return a_lines[np.flatnonzero((frame == frame[k]) & (i == i[k]) & (j == j[k]))[0]]

    problems = [  # (rows, message) in the order a reader meets them on one line
        (gi < 0, lambda k: f"particle {i[k]} is not in {positions.name} frame {frame[k]}"),
        (repeats, lambda k: f"contact {i[k]}-{j[k]} repeats line {first(k)}"),
        (wall_row & (edge == 0), lambda k: f"wall contact on particle {i[k]}, whose edge flag "
                                           "is 0 (which wall is it?)"),
        (~wall_row & (gj < 0), lambda k: f"particle {j[k]} is not in {positions.name} "
                                         f"frame {frame[k]}"),
        (~wall_row & (j == i), lambda k: f"particle {i[k]} in contact with itself"),
    ]
    bad = np.logical_or.reduce([rows for rows, _ in problems])
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        message = next(text for rows, text in problems if rows[k])
        raise TableError(f"{adjacency}:{a_lines[k]}: {message(k)}")
    wall = np.where(wall_row, pd.Series(edge).map(EDGE_WALLS).fillna("").to_numpy(), "")
    xy = grains[["x_px", "y_px"]].to_numpy()
    contacts = directed_contacts(frame, i, j, wall, xy[gi], xy[np.maximum(gj, 0)],
                                 a[:, 4], tangential_sign * a[:, 3])
    for frame_number, g in grains.groupby("frame"):
        source = f"{positions} frame {frame_number}"
        check_grains(g, source=source)
        check_contacts(contacts[contacts["frame"] == frame_number], g, source=source)
    return grains, contacts


def directed_contacts(frame, i, j, wall, at_i, at_j, f_n, f_t) -> pd.DataFrame:
    """A directed contact table from per-row arrays (photoforce's conventions).

    ``at_i``, ``at_j``: (n, 2) centres of i and j (any unit; unused for wall rows);
    ``wall``: "" or a wall name per row. β is the line of centres from i to j, for a
    wall its outward normal (:data:`WALL_BETA`); both rows of a pair share
    ``contact_id`` (numbered in order of first appearance).
    """
    frame, i, j = (np.asarray(v, dtype=int) for v in (frame, i, j))
    wall = np.asarray(wall, dtype=object)
    wall_row = j == WALL
    delta = np.asarray(at_j, dtype=float) - np.asarray(at_i, dtype=float)
    beta = np.arctan2(delta[:, 1], delta[:, 0])
    beta[wall_row] = [WALL_BETA[w] for w in wall[wall_row]]
    low = np.where(wall_row, i, np.minimum(i, j))
    high = np.where(wall_row, WALL, np.maximum(i, j))
    keys = pd.DataFrame({"frame": frame, "a": low, "b": high})
    contact_id = keys.groupby(["frame", "a", "b"], sort=False).ngroup().to_numpy()
    return pd.DataFrame({"frame": frame, "contact_id": contact_id, "i": i, "j": j,
                         "wall": wall, "beta": beta, "f_n": np.asarray(f_n, dtype=float),
                         "f_t": np.asarray(f_t, dtype=float)})


def write_pegs(
    directory: str | Path,
    grains: pd.DataFrame,
    contacts: pd.DataFrame,
    *,
    meters_per_pixel: float,
    tangential_sign: float = 1.0,
) -> tuple[Path, Path]:
    """Write (grains, contacts) as PeGS ``particle_positions.txt`` and ``Adjacency_list.txt``.

    Positions are written in pixels (metres / ``meters_per_pixel``); tables without a
    ``frame`` column are written as frame 1. A grain's edge flag comes from its wall
    contact (or from ``pegs_edge`` when it has none); more than one wall contact on
    one grain cannot be written in PeGS's format (ValueError). Each file is written
    atomically; returns their paths.
    """
    if not meters_per_pixel > 0:
        raise InputError(f"write_pegs: meters_per_pixel must be > 0, got {meters_per_pixel}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    g = grains if "frame" in grains.columns else grains.assign(frame=1)
    c = contacts if "frame" in contacts.columns else contacts.assign(frame=1)
    if (g["id"] < 0).any():
        raise InputError("write_pegs: PeGS ids must be >= 0 (−1 marks a wall)")
    walls = c[c["j"] == WALL]
    twice = walls.duplicated(["frame", "i"])
    if twice.any():
        row = walls[twice].iloc[0]
        raise InputError(f"write_pegs: grain {row['i']} has more than one wall contact in frame "
                         f"{row['frame']}; PeGS stores one")
    edge = g["pegs_edge"].to_numpy() if "pegs_edge" in g.columns else np.zeros(len(g), int)
    wall_of = dict(zip(zip(walls["frame"], walls["i"], strict=True), walls["wall"], strict=True))
    codes = [WALL_EDGES[wall_of[k]] if k in wall_of else int(e)
             for k, e in zip(zip(g["frame"], g["id"], strict=True), edge, strict=True)]
    px = g[["x", "y", "r"]].to_numpy(dtype=float) / meters_per_pixel
    lines = [f"{f},{i},{float(x)!r},{float(y)!r},{float(r)!r},{e}"
             for f, i, (x, y, r), e in zip(g["frame"], g["id"], px, codes, strict=True)]
    positions = directory / POSITION_FILES[0]
    atomic_write_text(positions, "\n".join(lines) + "\n")
    forces = c[["f_t", "f_n"]].to_numpy(dtype=float)
    lines = [f"{f},{i},{j},{float(tangential_sign * ft)!r},{float(fn)!r}"
             for f, i, j, (ft, fn) in zip(c["frame"], c["i"], c["j"], forces, strict=True)]
    adjacency = directory / ADJACENCY_FILE
    atomic_write_text(adjacency, "\n".join(lines) + "\n")
    return positions, adjacency
