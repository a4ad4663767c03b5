"""A frame's grain work items: what each fit gets, and the frame's model they share.

:class:`FrameModel` is what the calibration hands on (levels, radius offset, model
terms, light field); :class:`FrameJob` cuts one :class:`GrainTask` per grain from it
and runs them on an :class:`~photoforce.executor.Executor` (serial, processes, dask)
with identical results.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from photoforce.config import Scene
from photoforce.executor import Executor
from photoforce.solve.grain import solve_grain
from photoforce.solve.model import WINDOW_MARGIN_PX, blur_half_width, grain_window
from photoforce.solve.options import SolveOptions
from photoforce.solve.photometry import Photometry
from photoforce.solve.result import GrainFit

PATCH_SLACK_PX = 1  # a task's patch is a pixel wider than solve_grain's window: never clips it


@dataclass(frozen=True)
class LightField:
    """The frame's light: gain g(x, y) = g0 + g_x X + g_y Y and one background, with the
    spread of the grains about it (the prior of each grain's own levels).

    (X, Y) = ((x, y) − ``centre``) / ``scale`` (px / px). ``weight``: residual units per
    level unit of the rows that pull a grain's (gain, background, g_x r/scale, g_y
    r/scale) towards the field (the pixel noise over each level's spread).
    """

    centre: tuple[float, float]
    scale: float
    coef: tuple[float, float, float]
    background: float
    weight: tuple[float, float, float, float]

    def prior(self, x_px: float, y_px: float, r_px: float):
        """(mean, weight) of (gain, background, g_x, g_y) for a grain at (x, y), radius r (px)."""
        g0, gx, gy = self.coef
        u, v = (x_px - self.centre[0]) / self.scale, (y_px - self.centre[1]) / self.scale
        mean = np.array([g0 + gx * u + gy * v, self.background, gx * r_px / self.scale,
                         gy * r_px / self.scale])
        return mean, np.array(self.weight)


@dataclass(frozen=True)
class FrameModel:
    """What the calibration hands to the passes after it.

    ``levels``: frame (gain, background) or None (fitted per grain); ``radius_offset``
    (px); ``photometry``: the model terms; ``field``: the light field that each grain's
    own levels are pulled towards (with the illumination term).
    """

    levels: tuple[float, float] | None = None
    radius_offset: float = 0.0
    photometry: Photometry = field(default_factory=Photometry)
    field: LightField | None = None


@dataclass
class GrainTask:
    """One grain's work item, small enough to ship to a worker.

    Attributes
    ----------
    patch, saturated : numpy.ndarray
        The grain's patch of the fringe image (fractions of full scale) and its
        saturation mask.
    x_px, y_px, r_px : float
        The disk in patch coordinates (px).
    beta : numpy.ndarray
        Contact angles (rad).
    edge : bool
        Cut by a wall or the border.
    offset : tuple of int
        (row, col) of the patch in the frame.
    scene, options, gain, background, keep_model, start, photometry, level_prior, noise
        As for :func:`photoforce.solve.grain.solve_grain`.
    """

    patch: np.ndarray
    saturated: np.ndarray
    x_px: float
    y_px: float
    r_px: float
    beta: np.ndarray
    edge: bool
    offset: tuple[int, int]
    scene: Scene
    options: SolveOptions
    gain: float | None
    background: float | None
    keep_model: bool
    start: tuple[np.ndarray, np.ndarray] | None = None
    photometry: Photometry = field(default_factory=Photometry)
    level_prior: tuple[np.ndarray, np.ndarray] | None = None
    noise: float | None = None

    def arguments(self) -> dict:
        """The keywords of :func:`~photoforce.solve.grain.solve_grain` (and of
        :func:`~photoforce.solve.grain.grain_fitting`) after the grain's geometry."""
        return dict(options=self.options, gain=self.gain, background=self.background,
                    saturated=self.saturated, edge=self.edge, keep_model=self.keep_model,
                    photometry=self.photometry, level_prior=self.level_prior)


def run_task(task: GrainTask) -> GrainFit:
    """Fit one task's grain; its window is returned in frame coordinates."""
    fit = solve_grain(task.patch, task.x_px, task.y_px, task.r_px, task.beta, task.scene,
                      start=task.start, noise=task.noise, **task.arguments())
    if fit.window is not None:
        r0, r1, c0, c1 = fit.window
        dr, dc = task.offset
        fit.window = (r0 + dr, r1 + dr, c0 + dc, c1 + dc)
    return fit


@dataclass(frozen=True)
class FrameJob:
    """A frame's fixed inputs, which cut grain tasks and run them.

    ``rows``: each grain's directed rows of ``contacts`` (positions); ``beta``: the
    contacts' angles (rad); ``noise``: the image's pixel noise (fractions of full scale,
    as recorded; None: unknown) for every task; the frame's model is an argument of
    :meth:`tasks`, never state.
    """

    image: np.ndarray
    saturated: np.ndarray
    grains: pd.DataFrame
    contacts: pd.DataFrame
    rows: list[np.ndarray]
    beta: np.ndarray
    scene: Scene
    keep_model: bool
    runner: Executor
    noise: float | None = None

    @classmethod
    def of(cls, image, saturated, grains, contacts, scene, keep_model, runner,
           noise=None) -> FrameJob:
        """The job of a frame (``contacts`` with a fresh 0…n−1 index)."""
        rows_of = contacts.groupby("i").indices
        rows = [rows_of.get(gid, np.array([], int)) for gid in grains["id"]]
        beta = contacts["beta"].to_numpy(dtype=float)
        return cls(image, saturated, grains, contacts, rows, beta, scene, keep_model, runner,
                   noise)

    def tasks(self, which, model: FrameModel, options: SolveOptions,
              starts=None) -> list[GrainTask]:
        """Tasks of the grains at positions ``which`` under the frame's ``model``.

        ``starts``: {position: (f_n, f_t)} to start from.
        """
        gain, background = model.levels or (None, None)
        blur = model.photometry.blur(self.scene)
        margin = blur_half_width(blur) + WINDOW_MARGIN_PX + PATCH_SLACK_PX
        has_edge = "edge" in self.grains.columns
        out = []
        for g in which:
            row = self.grains.iloc[g]
            r_px = float(row["r_px"]) + model.radius_offset
            x_px, y_px = float(row["x_px"]), float(row["y_px"])
            (r0, r1, c0, c1), _ = grain_window(x_px, y_px, r_px, margin, self.image.shape)
            prior = None if model.field is None else model.field.prior(x_px, y_px, r_px)
            g_start, b_start = (gain, background) if prior is None else prior[0][:2]
            out.append(GrainTask(
                patch=self.image[r0:r1, c0:c1], saturated=self.saturated[r0:r1, c0:c1],
                x_px=x_px - c0, y_px=y_px - r0, r_px=r_px, beta=self.beta[self.rows[g]],
                edge=bool(row["edge"]) if has_edge else False,
                offset=(r0, c0), scene=self.scene, options=options, gain=g_start,
                background=b_start, keep_model=self.keep_model,
                start=None if starts is None else starts.get(g),
                photometry=model.photometry, level_prior=prior, noise=self.noise,
            ))
        return out

    def fit(self, tasks: list[GrainTask], progress=None) -> list[GrainFit]:
        """Run the tasks on the executor; ``progress(n)`` as n more finish."""
        return self.runner.map(run_task, tasks, progress=progress)
