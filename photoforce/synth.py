"""Known-answer scenes: render grains and contact forces into camera images.

A scene is a grain table and a directed contact table (``photoforce.tables``)
with forces in N. :func:`render_light` makes the two light images a biax
camera sees — the polarized (fringe) image from the forward model
(``photoelastic``) and the unpolarized (particle) image of bright disks with
a slightly dark rim — at sub-pixel accuracy; :func:`render_frame` passes them
through a :class:`~photoforce.camera.Camera` (blur, background, gain, noise,
bit depth, saturation); :func:`write_frame` writes the images in the scene's
layout (an RGB image with roles per channel, or a polarized/unpolarized
pair) and the truth next to them.

Pixel (row, col) has its centre at image coordinates (x, y) = (col, row).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from photoforce import photoelastic
from photoforce.camera import Camera
from photoforce.config import CHANNELS, Scene
from photoforce.io import write_csv, write_image, write_json
from photoforce.tables import check_contacts, check_grains

RIM_SHADE_DEPTH = 0.45  # particle image: fractional darkening at the rim
RIM_SHADE_WIDTH_PX = 1.5  # e-folding width of that darkening (px)
WALL_THICKNESS_PX = 6.0
WALL_LEVEL = 0.7


@dataclass
class SyntheticFrame:
    """A rendered frame: digitised images, the camera, and the truth tables."""

    fringe: np.ndarray
    particle: np.ndarray
    grains: pd.DataFrame
    contacts: pd.DataFrame
    camera: Camera
    walls_px: dict[str, float] = field(default_factory=dict)


def pixel_columns(grains: pd.DataFrame, meters_per_pixel: float) -> pd.DataFrame:
    """The grain table with x_px, y_px, r_px present (derived from metres where absent)."""
    grains = grains.copy()
    for col in ("x", "y", "r"):
        if f"{col}_px" not in grains:
            grains[f"{col}_px"] = grains[col] / meters_per_pixel
    return grains


def _grain_window(cx, cy, r, shape):
    """Pixel index ranges (rows, cols) that cover a disk, clipped to the image."""
    h, w = shape
    c0, c1 = max(int(np.floor(cx - r - 1)), 0), min(int(np.ceil(cx + r + 1)) + 1, w)
    r0, r1 = max(int(np.floor(cy - r - 1)), 0), min(int(np.ceil(cy + r + 1)) + 1, h)
    return r0, r1, c0, c1


def render_light(
    grains: pd.DataFrame,
    contacts: pd.DataFrame,
    scene: Scene,
    shape: tuple[int, int],
    oversample: int = 2,
    walls_px: dict[str, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Light images (I0 = 1) of a scene: (fringe, particle), each float (H, W).

    The fringe image averages the polariscope intensity over ``oversample²``
    sub-pixel samples (fringes near contacts are dense); pixels outside all
    disks are dark (dark field) or bright (bright field). The particle image
    is the disk's exact pixel coverage times a rim shading. ``walls_px`` draws
    walls (inner faces at those pixel positions) into the particle image.
    """
    check_grains(grains, "render_light grains")
    check_contacts(contacts, grains, "render_light contacts")
    if oversample < 1:
        raise ValueError(f"oversample must be >= 1, got {oversample}")
    grains = pixel_columns(grains, scene.meters_per_pixel)
    outside = 0.0 if scene.polariscope == "dark" else 1.0
    fringe = np.full(shape, outside)
    particle = np.zeros(shape)
    offsets = (np.arange(oversample) + 0.5) / oversample - 0.5
    rows_of = contacts.groupby("i").indices
    beta_all = contacts["beta"].to_numpy(dtype=float)
    fn_all = contacts["f_n"].to_numpy(dtype=float)
    ft_all = contacts["f_t"].to_numpy(dtype=float)
    mpp = scene.meters_per_pixel
    for gid, cx, cy, r_px in grains[["id", "x_px", "y_px", "r_px"]].itertuples(index=False):
        r0, r1, c0, c1 = _grain_window(cx, cy, r_px, shape)
        if r0 >= r1 or c0 >= c1:
            continue
        dx = np.arange(c0, c1) - cx
        dy = np.arange(r0, r1) - cy
        dist = np.hypot(dy[:, None], dx[None, :])
        coverage = np.clip(r_px - dist + 0.5, 0.0, 1.0)
        shade = 1.0 - RIM_SHADE_DEPTH * np.exp(-np.clip(r_px - dist, 0, None) / RIM_SHADE_WIDTH_PX)
        window = particle[r0:r1, c0:c1]
        np.maximum(window, coverage * shade, out=window)

        sx, sy = np.broadcast_arrays(
            dx[None, :, None, None] + offsets[None, None, None, :],
            dy[:, None, None, None] + offsets[None, None, :, None],
        )
        inside = sx**2 + sy**2 < r_px**2
        light = np.full(sx.shape, outside)
        rows = rows_of.get(gid)
        if rows is None:
            light[inside] = photoelastic.intensity_from_order(0.0, scene.polariscope)
        else:
            light[inside] = photoelastic.intensity(
                sx[inside] * mpp,
                sy[inside] * mpp,
                beta_all[rows],
                fn_all[rows],
                ft_all[rows],
                r_px * mpp,
                scene.fringe_value,
                scene.polariscope,
            )
        pixel = light.mean(axis=(2, 3))
        touched = coverage > 0
        fringe[r0:r1, c0:c1][touched] = pixel[touched]
    if walls_px:
        draw_walls(particle, walls_px)
    return fringe, particle


def draw_walls(particle: np.ndarray, walls_px: dict[str, float]) -> None:
    """Bright bars of WALL_THICKNESS_PX behind each wall's inner face, anti-aliased."""
    h, w = particle.shape
    cols, rows = np.arange(w), np.arange(h)
    t = WALL_THICKNESS_PX
    for name, pos in walls_px.items():
        if name in ("left", "right"):
            depth = (pos - cols) if name == "left" else (cols - pos)
            bar = np.clip(np.minimum(depth + 0.5, t - depth + 0.5), 0, 1)[None, :]
        else:
            depth = (pos - rows) if name == "top" else (rows - pos)
            bar = np.clip(np.minimum(depth + 0.5, t - depth + 0.5), 0, 1)[:, None]
        np.maximum(particle, WALL_LEVEL * bar * np.ones_like(particle), out=particle)


def render_frame(
    grains: pd.DataFrame,
    contacts: pd.DataFrame,
    scene: Scene,
    shape: tuple[int, int],
    camera: Camera | None = None,
    seed: int = 0,
    oversample: int = 2,
    walls_px: dict[str, float] | None = None,
) -> SyntheticFrame:
    """Render and expose a scene; deterministic for a given seed."""
    camera = camera or Camera()
    fringe_light, particle_light = render_light(
        grains, contacts, scene, shape, oversample=oversample, walls_px=walls_px
    )
    rng = np.random.default_rng(seed)
    return SyntheticFrame(
        fringe=camera.expose(fringe_light, rng),
        particle=camera.expose(particle_light, rng),
        grains=pixel_columns(grains, scene.meters_per_pixel),
        contacts=contacts.copy(),
        camera=camera,
        walls_px=dict(walls_px or {}),
    )


def compose_rgb(frame: SyntheticFrame, scene: Scene) -> np.ndarray:
    """One RGB image with particles and fringes in the scene's channels (others black)."""
    rgb = np.zeros(frame.fringe.shape + (3,), dtype=frame.fringe.dtype)
    rgb[..., CHANNELS.index(scene.particle_channel)] = frame.particle
    rgb[..., CHANNELS.index(scene.fringe_channel)] = frame.fringe
    return rgb


def write_frame(frame: SyntheticFrame, folder: str | Path, stem: str, scene: Scene) -> list[Path]:
    """Write a frame's images in the scene's layout and its truth under ``truth/``.

    rgb layout: ``<stem>.png``; pair layout: ``<stem>_pol.png`` and
    ``<stem>_unpol.png``. Truth: ``truth/<stem>_grains.csv``,
    ``truth/<stem>_contacts.csv``, ``truth/<stem>_camera.json``.
    """
    folder = Path(folder)
    if scene.layout == "rgb":
        paths = [write_image(folder / f"{stem}.png", compose_rgb(frame, scene))]
    else:
        paths = [
            write_image(folder / f"{stem}_pol.png", frame.fringe),
            write_image(folder / f"{stem}_unpol.png", frame.particle),
        ]
    truth = folder / "truth"
    paths += [
        write_csv(truth / f"{stem}_grains.csv", frame.grains),
        write_csv(truth / f"{stem}_contacts.csv", frame.contacts),
        write_json(
            truth / f"{stem}_camera.json", {**frame.camera.to_dict(), "walls_px": frame.walls_px}
        ),
    ]
    return paths
