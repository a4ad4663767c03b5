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

Malformed rows raise :class:`~photoforce.tables.TableError` naming file and line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .io import atomic_write_text
from .tables import WALL, TableError, check_contacts, check_grains

EDGE_WALLS = {-1: "left", 1: "right", 2: "bottom", -2: "top"}
WALL_EDGES = {name: code for code, name in EDGE_WALLS.items()}
WALL_BETA = {"left": np.pi, "right": 0.0, "bottom": np.pi / 2, "top": -np.pi / 2}
POSITION_FILES = ("particle_positions.txt", "centers_tracked.txt")
ADJACENCY_FILE = "Adjacency_list.txt"


def _read_rows(path: Path, ncols: int, integer_cols: tuple[int, ...]) -> tuple[np.ndarray, list]:
    """Parse a headerless CSV of numbers; returns the (n, ncols) array and line numbers."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise TableError(f"{path}: cannot read ({exc.strerror})") from None
    rows, lines = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) != ncols:
            raise TableError(f"{path}:{number}: expected {ncols} comma-separated values, "
                             f"got {len(fields)}")
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise TableError(f"{path}:{number}: not a number in {line.strip()!r}") from None
        if not np.isfinite(values).all():
            raise TableError(f"{path}:{number}: non-finite value in {line.strip()!r}")
        for c in integer_cols:
            if values[c] != int(values[c]):
                raise TableError(f"{path}:{number}: column {c + 1} must be an integer, "
                                 f"got {fields[c].strip()!r}")
        rows.append(values)
        lines.append(number)
    if not rows:
        raise TableError(f"{path}: no data rows")
    return np.array(rows), lines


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
        raise ValueError(f"read_pegs: meters_per_pixel must be > 0, got {meters_per_pixel}")
    if tangential_sign not in (1.0, -1.0):
        raise ValueError(f"read_pegs: tangential_sign must be +1 or -1, got {tangential_sign}")
    positions, adjacency = Path(positions), Path(adjacency)
    p, p_lines = _read_rows(positions, 6, (0, 1, 5))
    for row, number in zip(p, p_lines, strict=True):
        if row[4] <= 0:
            raise TableError(f"{positions}:{number}: radius must be > 0, got {row[4]}")
        if int(row[5]) not in (0, *EDGE_WALLS):
            raise TableError(f"{positions}:{number}: edge flag must be -2..2, got {int(row[5])}")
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

    a, a_lines = _read_rows(adjacency, 5, (0, 1, 2))
    lookup = grains.set_index(["frame", "id"])
    seen: dict[tuple, int] = {}
    rows = []
    for (frame, i, j, tangential, normal), number in zip(a, a_lines, strict=True):
        frame, i, j = int(frame), int(i), int(j)
        where = f"{adjacency}:{number}"
        if (frame, i) not in lookup.index:
            raise TableError(f"{where}: particle {i} is not in {positions.name} frame {frame}")
        if (frame, i, j) in seen:
            raise TableError(f"{where}: contact {i}-{j} repeats line {seen[frame, i, j]}")
        seen[frame, i, j] = number
        gi = lookup.loc[(frame, i)]
        if j == WALL:
            wall = EDGE_WALLS.get(int(gi["pegs_edge"]))
            if wall is None:
                raise TableError(f"{where}: wall contact on particle {i}, whose edge flag is 0 "
                                 "(which wall is it?)")
            beta, key = WALL_BETA[wall], (frame, i, WALL)
        else:
            if (frame, j) not in lookup.index:
                raise TableError(f"{where}: particle {j} is not in {positions.name} "
                                 f"frame {frame}")
            if j == i:
                raise TableError(f"{where}: particle {i} in contact with itself")
            gj = lookup.loc[(frame, j)]
            wall = ""
            beta = float(np.arctan2(gj["y_px"] - gi["y_px"], gj["x_px"] - gi["x_px"]))
            key = (frame, min(i, j), max(i, j))
        rows.append((frame, key, i, j, wall, beta, normal, tangential_sign * tangential))
    contacts = pd.DataFrame(rows, columns=["frame", "key", "i", "j", "wall", "beta", "f_n", "f_t"])
    contacts.insert(1, "contact_id", pd.factorize(contacts.pop("key"))[0])
    for frame, g in grains.groupby("frame"):
        source = f"{positions} frame {frame}"
        check_grains(g, source=source)
        check_contacts(contacts[contacts["frame"] == frame], g, source=source)
    return grains, contacts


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
        raise ValueError(f"write_pegs: meters_per_pixel must be > 0, got {meters_per_pixel}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    g = grains if "frame" in grains.columns else grains.assign(frame=1)
    c = contacts if "frame" in contacts.columns else contacts.assign(frame=1)
    if (g["id"] < 0).any():
        raise ValueError("write_pegs: PeGS ids must be >= 0 (−1 marks a wall)")
    walls = c[c["j"] == WALL]
    twice = walls.duplicated(["frame", "i"])
    if twice.any():
        row = walls[twice].iloc[0]
        raise ValueError(f"write_pegs: grain {row['i']} has more than one wall contact in frame "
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
