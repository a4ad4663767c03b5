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


def detect_frame(particle_image: np.ndarray,
                 scene: Scene) -> tuple[pd.DataFrame, dict[str, float]]:
    """Disks and walls of one particle image, in the order they depend on each other.

    The one detection entry point: disks first (their outermost rims bound the bands
    searched for walls), then the walls (only when the scene has walls), then the
    ``edge`` flags against the border (less its padding) and the walls. Returns
    ``(grains, walls)``; ``walls`` is {} for a scene without walls. Raises
    :class:`~photoforce.errors.InputError` naming the scene when no disk of the
    scene's size classes is found.
    """
    grains = detect_disks(particle_image, scene)
    if len(grains) == 0:
        raise InputError(f"no disks of radius {', '.join(f'{r:g}' for r in scene.radii_px)} px "
                         f"found (scene {scene.source})")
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
    the wall), smoothed, must have a step (either sign) well above the noise, else the
    side has no wall in the image and is left out. The face is the innermost strong
    step (at least half the band's strongest) where that lies within a tenth of the
    smallest radius of the outermost disks' tangent line, else that tangent line (a
    wall seen only as a dim band: the disks pressed against it mark its face).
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
    limits = {"left": np.min(x - r), "right": w - 1 - np.max(x + r),
              "top": np.min(y - r), "bottom": h - 1 - np.max(y + r)}
    walls = {}
    for name, limit in limits.items():
        face = wall_face(image, name, limit, noise, min(scene.radii_px))
        if face is not None:
            walls[name] = face + (c0 if name in ("left", "right") else r0)
    return walls
