"""One frame from photograph to stresses, for notebooks: :func:`reduce_frame`.

The stages stay separate public functions (``photoforce.detect_frame``,
``find_contacts``, ``solve_frame``, ``measured_stress``); :func:`reduce_frame`
runs them in order on one frame, times and logs each stage, and returns a
:class:`FrameResult` that keeps the images, so that a grain's fit can be looked
at (:meth:`FrameResult.fit_images`). :func:`photoforce.pipeline.run_folder`
calls the same function for every frame of a folder.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from photoforce import contacts as contact_stage
from photoforce import detect, io, quality, solve, stress
from photoforce.camera import gaussian_blur
from photoforce.config import CHANNELS, Scene
from photoforce.executor import Executor
from photoforce.synth import render_light
from photoforce.tables import WALL

log = logging.getLogger(__name__)

RIM_BAND_PX = 1.0
"""Pixels at the rim left out of a grain's fit images (the refraction band)."""


@dataclass(frozen=True)
class FitImages:
    """A grain's fringe-image patch, its fitted model and the residual.

    ``observed``, ``model``, ``residual`` (observed − model): float (H, W) patches
    in fractions of full scale, NaN outside the disk (less a ``RIM_BAND_PX`` rim
    band) and, for ``model``/``residual``, everywhere when the grain has no fit.
    ``window``: (row0, row1, col0, col1) of the patch in the frame (px).
    """

    observed: np.ndarray
    model: np.ndarray
    residual: np.ndarray
    window: tuple[int, int, int, int]

    @property
    def rms(self) -> float:
        """RMS of the residual over the disk (fraction of full scale); NaN without a fit."""
        values = self.residual[np.isfinite(self.residual)]
        return float(np.sqrt(np.mean(values**2))) if values.size else float("nan")


@dataclass
class FrameResult:
    """One reduced frame: grain and contact tables, whole-frame stress, the images.

    ``grains``/``contacts``: the tables of ``photoforce.tables`` with every stage's
    columns (forces in N, stress in N·m; ``stress_valid`` says which grains' Σ_i is
    measured); ``stress``: the frame's Σ over those grains
    (:func:`photoforce.stress.frame_stress`, one row; empty when none);
    ``walls``: wall faces (px); ``noise``: the fringe image's pixel noise σ between
    the grains (fraction of full scale: the camera's floor; shot noise makes bright
    fringes noisier, so a perfect fit's residual is above it); ``stage_seconds``:
    wall-clock time per stage (s).
    """

    name: str
    scene: Scene
    grains: pd.DataFrame
    contacts: pd.DataFrame
    stress: pd.DataFrame
    walls: dict[str, float]
    frame: io.Frame
    noise: float = float("nan")
    stage_seconds: dict[str, float] = field(default_factory=dict)

    def fit_images(self, grain_id: int) -> FitImages:
        """Observed, fitted and residual fringe image of one grain (see :func:`fit_images`)."""
        return fit_images(self.frame.fringe, self.grains, self.contacts, self.scene, grain_id)

    def summary(self) -> dict:
        """The frame's summary row: counts, Γ, τ, τ/Γ (N·m), solved share, seconds."""
        return summary_row(self.name, self.grains, self.contacts, self.stress,
                           self.stage_seconds, friction=self.scene.friction, noise=self.noise)


def summary_row(name: str, grains: pd.DataFrame, contacts: pd.DataFrame,
                whole: pd.DataFrame, stage_seconds: dict[str, float], *,
                friction: float, noise: float) -> dict:
    """One frame's row of ``summary.csv`` from its output tables.

    ``n_contacts`` counts valid contacts once each (a grain–grain contact is two
    rows); ``n_solvable`` the grains with at least two valid contacts and
    ``solved_share`` the fraction of them whose fit is solved; ``n_stress`` the
    grains with measured Σ_i; ``gamma``, ``tau``, ``tau_over_gamma`` of the frame's
    Σ (N·m; NaN when no grain is measured); ``z``: mean contact number of the
    non-rattlers over the solved contacts (rattlers: fewer than 3 contacts
    frictionless, 2 with ``friction`` > 0; :func:`photoforce.stress.contact_numbers`);
    the truth-free measures of :func:`photoforce.quality.frame_quality` (``noise``:
    the fringe image's σ); ``seconds``: the stages' total wall-clock time.
    """
    valid = contacts["valid"].to_numpy(dtype=bool) if "valid" in contacts else np.ones(
        len(contacts), bool)
    rows = contacts[valid]
    n_valid = int((rows["j"] != WALL).sum() // 2 + (rows["j"] == WALL).sum())
    per_grain = rows.groupby("i").size().reindex(grains["id"], fill_value=0).to_numpy()
    solvable = per_grain >= 2
    solved = grains["solved"].to_numpy(dtype=bool) if "solved" in grains else np.zeros(
        len(grains), bool)
    frame_row = whole.iloc[0] if len(whole) else {}
    return {
        "frame": name,
        "status": "ok",
        "message": "",
        "n_grains": len(grains),
        "n_contacts": n_valid,
        "n_candidates": int(contacts["contact_id"].nunique()),
        "n_solvable": int(solvable.sum()),
        "solved_share": float(solved[solvable].mean()) if solvable.any() else float("nan"),
        "n_flagged": int((grains["flag"] != "").sum()) if "flag" in grains else 0,
        "n_stress": int(grains["stress_valid"].sum()) if "stress_valid" in grains else 0,
        "z": _mean_z(grains, rows, friction),
        "gamma": float(frame_row.get("gamma", np.nan)),
        "tau": float(frame_row.get("tau", np.nan)),
        "tau_over_gamma": float(frame_row.get("tau_over_gamma", np.nan)),
        **quality.frame_quality(grains, contacts, noise),
        "seconds": round(float(sum(stage_seconds.values())), 3),
    }


def _mean_z(grains: pd.DataFrame, valid_rows: pd.DataFrame, friction: float) -> float:
    """z of non-rattlers over the solved valid contacts; NaN when all are rattlers."""
    solved = valid_rows[np.isfinite(valid_rows["f_n"].to_numpy(dtype=float))] if (
        "f_n" in valid_rows) else valid_rows.iloc[:0]
    table = stress.contact_numbers(grains, solved.assign(f_t=solved["f_t"].fillna(0.0)),
                                   min_contacts=3 if friction == 0 else 2)
    kept = table.loc[~table["rattler"], "z"]
    return float(kept.mean()) if len(kept) else float("nan")


def load_frame(source, scene: Scene, *, name: str | None = None) -> io.Frame:
    """A frame from what a notebook has at hand, in the scene's layout.

    ``source``: an :class:`photoforce.io.Frame`; a path (str or Path) of one RGB
    image (channel roles from the scene); a pair of paths (polarized, unpolarized);
    an RGB array (H, W, 3) of uint8/uint16 counts; or a pair of arrays (fringe,
    particle), uint8/uint16 counts or floats in [0, 1] (fractions of full scale).
    ``name``: the frame's name (default: the file's stem, or "frame").
    Raises :class:`photoforce.io.FrameError` (one line) for a file that cannot be read.
    """
    if isinstance(source, io.Frame):
        return source
    if isinstance(source, str | Path):
        path = Path(source)
        return io.read_frame(io.FrameRef(name or path.stem, path, path), scene)
    if isinstance(source, tuple | list) and len(source) == 2 and all(
            isinstance(s, str | Path) for s in source):
        fringe_path, particle_path = (Path(s) for s in source)
        pair_scene = scene.replace(layout="pair")
        return io.read_frame(io.FrameRef(name or fringe_path.stem, fringe_path, particle_path),
                             pair_scene)
    if isinstance(source, np.ndarray) and source.ndim == 3:
        fringe = source[..., CHANNELS.index(scene.fringe_channel)]
        particle = source[..., CHANNELS.index(scene.particle_channel)]
    elif isinstance(source, tuple | list) and len(source) == 2:
        fringe, particle = (np.asarray(s) for s in source)
    else:
        raise TypeError("reduce_frame: source must be a path, a pair of paths, an RGB array, "
                        f"a (fringe, particle) pair of arrays or a Frame, got {type(source)}")
    return io.frame_from_arrays(name or "frame", fringe, particle)


def reduce_frame(
    source,
    scene: Scene,
    *,
    executor: Executor | str | None = None,
    options: solve.SolveOptions | str | None = None,
    progress: Callable[[int, int], None] | None = None,
    name: str | None = None,
) -> FrameResult:
    """Detect, find contacts, solve and assemble the stress of one frame.

    Parameters
    ----------
    source
        The frame: a path, a (polarized, unpolarized) pair of paths, an RGB array,
        a (fringe, particle) pair of arrays or a :class:`photoforce.io.Frame`
        (see :func:`load_frame`).
    scene
        The scene (``photoforce.load_scene``): scale (m/px), material, size classes,
        walls, friction, polariscope, solver preset.
    executor
        Where the per-grain fits run: an :class:`~photoforce.executor.Executor` or a
        name ("serial", the default; "processes[:N]"; "dask[://address]").
    options
        Solver options or a preset name (default: the scene's preset).
    progress
        Called as ``progress(done, total)`` as the grains' fits finish (progress bars).
    name
        The frame's name in logs and outputs (default: the file's stem).

    Returns
    -------
    FrameResult
        Tables with forces (N) and stresses (N·m), the frame's Σ, the walls (px),
        time per stage (s) and the images.
    """
    seconds: dict[str, float] = {}

    def timed(stage, fn, *args, **kwargs):
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        seconds[stage] = time.perf_counter() - start
        log.info("%s: %s %.2f s", frame_name, stage, seconds[stage])
        return out

    if isinstance(source, io.Frame):
        frame = source
    else:
        frame_name = name or (Path(source).stem if isinstance(source, str | Path) else "frame")
        frame = timed("read", load_frame, source, scene, name=name)
    frame_name = frame.name
    particle_source = io.display(frame.paths[-1]) if frame.paths else frame.name
    grains, walls = timed("detect", detect.detect_frame, frame.particle, scene,
                          source=particle_source)
    found = timed("contacts", contact_stage.find_contacts, grains, frame.fringe, scene,
                  walls=walls or None)
    grains, contacts = timed("solve", solve.solve_frame, frame.fringe, grains, found, scene,
                             executor=executor, saturated=frame.saturated, options=options,
                             progress=progress)
    grains, whole = timed("stress", stress.measured_stress, grains, contacts)
    noise = contact_stage.background_noise(frame.fringe, grains["x_px"], grains["y_px"],
                                           grains["r_px"])
    grains["residual_over_noise"] = quality.residual_over_noise(grains, noise).to_numpy()
    return FrameResult(name=frame.name, scene=scene, grains=grains, contacts=contacts,
                       stress=whole, walls=walls, frame=frame, noise=noise,
                       stage_seconds=seconds)


def fit_images(fringe_image: np.ndarray, grains: pd.DataFrame, contacts: pd.DataFrame,
               scene: Scene, grain_id: int) -> FitImages:
    """Observed, fitted and residual fringe image of one grain of a solved frame.

    The model is the forward model of the grain's *own* fit (``f_n_fit``,
    ``f_t_fit``; reconciled ``f_n``, ``f_t`` where those columns are absent) through
    the camera model of the fit: the grain's fitted levels ``i0`` and ``background``
    and the scene's blur, sampled 2×2 per pixel. ``fringe_image``: float, fractions
    of full scale; ``grains``/``contacts``: the solver's output tables.
    Raises ``KeyError`` for an unknown ``grain_id``.
    """
    rows = grains.index[grains["id"] == grain_id]
    if len(rows) == 0:
        raise KeyError(f"grain {grain_id} is not in the grain table")
    grain = grains.loc[rows[0]]
    cx, cy, r_px = float(grain["x_px"]), float(grain["y_px"]), float(grain["r_px"])
    margin = int(np.ceil(3.5 * scene.blur_px)) + 2
    h, w = fringe_image.shape
    r0, r1 = max(int(np.floor(cy - r_px)) - margin, 0), min(int(np.ceil(cy + r_px)) + margin + 1, h)
    c0, c1 = max(int(np.floor(cx - r_px)) - margin, 0), min(int(np.ceil(cx + r_px)) + margin + 1, w)
    observed = np.asarray(fringe_image[r0:r1, c0:c1], dtype=float)
    yy, xx = np.mgrid[r0:r1, c0:c1]
    inside = np.hypot(xx - cx, yy - cy) < r_px - RIM_BAND_PX
    observed = np.where(inside, observed, np.nan)
    own = contacts[contacts["i"] == grain_id]
    if "valid" in own:  # rejected candidates are not contacts
        own = own[own["valid"].to_numpy(dtype=bool)]
    f_n = own["f_n_fit"] if "f_n_fit" in own else own["f_n"]
    f_t = own["f_t_fit"] if "f_t_fit" in own else own["f_t"]
    levels = (float(grain.get("i0", np.nan)), float(grain.get("background", np.nan)))
    fitted = len(own) > 0 and np.isfinite(f_n).all() and np.isfinite(f_t).all() and all(
        np.isfinite(levels))
    if not fitted:
        nothing = np.full(observed.shape, np.nan)
        return FitImages(observed, nothing, nothing.copy(), (r0, r1, c0, c1))
    local = pd.DataFrame({"id": [grain_id], "x_px": [cx - c0], "y_px": [cy - r0],
                          "r_px": [r_px]})
    mpp = scene.meters_per_pixel
    local = local.assign(x=local["x_px"] * mpp, y=local["y_px"] * mpp, r=r_px * mpp)
    # Only this grain is rendered: each contact enters as a wall contact of it.
    forces = pd.DataFrame({"contact_id": own["contact_id"].to_numpy(), "i": grain_id,
                           "j": WALL, "wall": "left", "beta": own["beta"].to_numpy(),
                           "f_n": f_n.to_numpy(), "f_t": f_t.to_numpy()})
    light, _ = render_light(local, forces, scene, observed.shape, oversample=2)
    model = levels[1] + levels[0] * gaussian_blur(light, scene.blur_px)
    model = np.where(inside, model, np.nan)
    return FitImages(observed, model, observed - model, (r0, r1, c0, c1))
