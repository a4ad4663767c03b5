"""The detection stage of one frame: disks, then walls, then the edge flags.

Pixel (row, col) has its centre at (x, y) = (col, row).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from photoforce.config import Scene
from photoforce.detect.disks import detect_disks, image_levels
from photoforce.detect.walls import mark_edges, wall_face
from photoforce.errors import InputError
from photoforce.imaging import as_float_image, content_window

MAX_BEYOND = 2  # false disks beyond a wall face that may hide it (a wall's two corners)
GROW_PX = 1.5  # a disk's blurred rim reaches this far beyond its fitted radius (px)
FACE_CLEAR_PX = 3.0  # a line free of disks near a face: none within this beyond it (px)


def detect_frame(particle_image: np.ndarray, scene: Scene, *,
                 source: str | None = None) -> tuple[pd.DataFrame, dict[str, float]]:
    """Disks and walls of one particle image, in the order they depend on each other.

    The one detection entry point: disks first (their outermost rims bound the bands
    searched for walls), then the walls (only when the scene has walls), then the
    ``edge`` flags against the border (less its padding) and the walls. Returns
    ``(grains, walls)``; ``walls`` is {} for a scene without walls. Raises
    :class:`~photoforce.errors.InputError`, one line naming ``source`` (the image's
    file) and the scene, when no disk of the scene's size classes is found.
    """
    grains = detect_disks(particle_image, scene)
    if len(grains) == 0:
        raise InputError(f"{source or 'particle image'}: no disks of radius "
                         f"{', '.join(f'{r:g}' for r in scene.radii_px)} px found "
                         f"(scene {scene.source})")
    walls = detect_walls(particle_image, scene, grains=grains) if scene.walls else {}
    if walls:
        attrs = dict(grains.attrs)
        grains = mark_edges(grains, np.shape(particle_image), scene, walls,
                            bounds=attrs["content_px"])
        grains.attrs.update(attrs)
    return grains, walls


def detect_walls(particle_image: np.ndarray, scene: Scene, *, grains=None) -> dict[str, float]:
    """Inner faces (px) of the straight walls: {"left": x, "right": x, "top": y, "bottom": y}.

    ``scene.wall_positions_px``, where the config gives any, are returned as they are;
    a scene without walls gives {}. Otherwise, for each side, the band between the
    image border (less its padding) and the outermost disks (``grains``, detected when
    None) is searched for a straight step: the profile across the band (median along
    the wall, over the lines where no disk comes near the face: :func:`_free_lines`),
    smoothed, must have a step (either sign) well above the noise, else the side has no
    wall in the image and is left out. The band ends at the tangent line of the disks
    that touch the wall (:func:`_face_beside`). The face is the innermost strong step
    (at least half the band's strongest), refined to sub-pixel at its half-level
    crossing (:func:`photoforce.detect.walls.wall_face`), where that lies within a tenth
    of the smallest radius of that tangent line, else the tangent line (a wall seen only
    as a dim band: the disks pressed against it mark its face).
    """
    if not scene.walls:
        return {}
    if scene.wall_positions_px:
        return dict(scene.wall_positions_px)
    bounds = content_window(particle_image)
    if bounds is None:
        return {}
    if grains is None:
        grains = detect_disks(particle_image, scene)
    if len(grains) == 0:
        return {}
    r0, r1, c0, c1 = bounds
    image = np.ascontiguousarray(as_float_image(particle_image)[r0:r1, c0:c1])
    x = grains["x_px"].to_numpy(dtype=float) - c0
    y = grains["y_px"].to_numpy(dtype=float) - r0
    r = grains["r_px"].to_numpy(dtype=float)
    noise = image_levels(image)[2]
    h, w = image.shape
    across = {"left": x, "right": w - 1 - x, "top": y, "bottom": h - 1 - y}
    walls = {}
    for name, dist in across.items():
        n_lines = h if name in ("left", "right") else w
        face = _face_beside(image, name, y if name in ("left", "right") else x, dist, r,
                            noise, min(scene.radii_px), n_lines)
        if face is not None:
            walls[name] = face + (c0 if name in ("left", "right") else r0)
    return walls


def _face_beside(image, name, along, dist, r, noise, r_min, n_lines):
    """The face (px, from ``wall_face``) of the wall on one side, or None.

    The band ends at the tangent line of the outermost disk (``dist`` from that border,
    ``along`` the wall, radius ``r``; px). Where no wall is found there and that disk is
    cut by the border (by more than a tenth of ``r_min``, as ``edge`` is set), the next
    outermost disks' tangent lines are tried, leaving up to ``MAX_BEYOND`` disks cut by
    the border beyond it: a false disk beyond the face (a wall's bright corner read as a
    disk) must not hide the wall. A face found so is kept only where those disks'
    centres lie beyond it (they are then dropped with the other disks beyond a wall,
    :func:`mark_edges`).
    """
    tangents = np.sort(dist - r)
    cut = int(np.count_nonzero(tangents < -0.1 * r_min))  # as mark_edges flags ``edge``
    tries = 1 + (min(cut, MAX_BEYOND) if cut < tangents.size else 0)
    for k in range(tries):
        limit = float(tangents[k])
        free = _free_lines(along, dist, r, limit, n_lines)
        face = wall_face(image, name, limit, noise, r_min, free)
        if face is None:
            continue
        size = image.shape[1 if name in ("left", "right") else 0]
        local = face if name in ("left", "top") else size - 1 - face
        beyond = dist - r < limit
        return face if (dist[beyond] < local).all() else None
    return None


def _free_lines(along, dist, r, limit, n_lines):
    """Whether each of ``n_lines`` lines across a band (rows for a left or right wall) is
    free of disks near the face: no disk (position ``along`` the wall and ``dist`` from
    the border, radius ``r``, px; grown by ``GROW_PX``) comes nearer the border than
    ``FACE_CLEAR_PX`` beyond the tangent line ``limit`` on that line."""
    grown = r + GROW_PX
    near = dist - grown < limit + FACE_CLEAR_PX
    lines = np.arange(n_lines, dtype=float)[:, None]
    offset = lines - along[near][None, :]
    chord = np.sqrt(np.maximum(grown[near] ** 2 - offset**2, 0.0))
    edge = dist[near][None, :] - chord
    blocked = (np.abs(offset) < grown[near]) & (edge < limit + FACE_CLEAR_PX)
    return ~blocked.any(axis=1)
