"""One frame's contact forces: calibration, the per-grain fits, then the network.

:func:`solve_frame` runs named steps: :func:`_calibrate` (levels and radius offset on
the grains with the most fringes, :mod:`photoforce.solve.calibrate`), :func:`_main_pass`
(every grain), :func:`_limit_refits` (the poor-fit limit lowered to the frame's noise,
grains above it refitted with the rescue), :func:`_network_rounds` (poor fits restarted
from their neighbours' reconciled forces), then the radius offset applied to the output
radii and the tables assembled (:mod:`photoforce.solve.assemble`, reciprocity by
:func:`photoforce.solve.network.reconcile`). Grains run through one
:class:`~photoforce.executor.Executor` (serial, processes, dask) with identical results.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from photoforce.config import Scene
from photoforce.executor import Executor, make_executor
from photoforce.solve.assemble import frame_tables
from photoforce.solve.calibrate import (
    calibrate_levels,
    calibration_order,
    fit_radius_offset,
    mark_poor,
    misfit_limit,
)
from photoforce.solve.grain import GrainFit, solve_grain
from photoforce.solve.model import WINDOW_MARGIN_PX, blur_half_width, grain_window, saturated_pixels
from photoforce.solve.network import reconcile
from photoforce.solve.options import SolveOptions, solve_options
from photoforce.tables import check_contacts, check_grains

PATCH_SLACK_PX = 1  # a task's patch is a pixel wider than solve_grain's window: never clips it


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
    scene, options, gain, background, keep_model, start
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


def run_task(task: GrainTask) -> GrainFit:
    """Fit one task's grain; its window is returned in frame coordinates."""
    fit = solve_grain(task.patch, task.x_px, task.y_px, task.r_px, task.beta, task.scene,
                      options=task.options, gain=task.gain, background=task.background,
                      saturated=task.saturated, edge=task.edge, keep_model=task.keep_model,
                      start=task.start)
    if fit.window is not None:
        r0, r1, c0, c1 = fit.window
        dr, dc = task.offset
        fit.window = (r0 + dr, r1 + dr, c0 + dc, c1 + dc)
    return fit


@dataclass(frozen=True)
class _FrameJob:
    """A frame's fixed inputs, which cut grain tasks and run them.

    ``rows``: each grain's directed rows of ``contacts`` (positions); ``beta``: the
    contacts' angles (rad); ``levels`` and the radius offset are arguments of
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

    @classmethod
    def of(cls, image, saturated, grains, contacts, scene, keep_model, runner) -> _FrameJob:
        """The job of a frame (``contacts`` with a fresh 0…n−1 index)."""
        rows_of = contacts.groupby("i").indices
        rows = [rows_of.get(gid, np.array([], int)) for gid in grains["id"]]
        beta = contacts["beta"].to_numpy(dtype=float)
        return cls(image, saturated, grains, contacts, rows, beta, scene, keep_model, runner)

    def tasks(self, which, levels, options: SolveOptions, radius_offset: float,
              starts=None) -> list[GrainTask]:
        """Tasks of the grains at positions ``which``.

        ``levels``: (gain, background) or None (fitted per grain); ``radius_offset`` (px)
        is added to every radius; ``starts``: {position: (f_n, f_t)} to start from.
        """
        gain, background = levels or (None, None)
        margin = blur_half_width(self.scene.blur_px) + WINDOW_MARGIN_PX + PATCH_SLACK_PX
        has_edge = "edge" in self.grains.columns
        out = []
        for g in which:
            row = self.grains.iloc[g]
            r_px = float(row["r_px"]) + radius_offset
            (r0, r1, c0, c1), _ = grain_window(row["x_px"], row["y_px"], r_px, margin,
                                               self.image.shape)
            out.append(GrainTask(
                patch=self.image[r0:r1, c0:c1], saturated=self.saturated[r0:r1, c0:c1],
                x_px=float(row["x_px"]) - c0, y_px=float(row["y_px"]) - r0,
                r_px=r_px, beta=self.beta[self.rows[g]],
                edge=bool(row["edge"]) if has_edge else False,
                offset=(r0, c0), scene=self.scene, options=options, gain=gain,
                background=background, keep_model=self.keep_model,
                start=None if starts is None else starts.get(g),
            ))
        return out

    def fit(self, tasks: list[GrainTask], progress=None) -> list[GrainFit]:
        """Run the tasks on the executor; ``progress(n)`` as n more finish."""
        return self.runner.map(run_task, tasks, progress=progress)


@dataclass(frozen=True)
class _Calibration:
    """What the calibration hands to the passes after it.

    ``levels``: frame (gain, background) or None; ``radius_offset`` (px); ``seeds``:
    {position: (f_n, f_t)} of the solved calibration grains; ``limit``: the first
    poor-fit limit (× gain), from their noise.
    """

    levels: tuple[float, float] | None
    radius_offset: float
    seeds: dict
    limit: float


def _calibrate(job: _FrameJob, opts: SolveOptions, levels, count: int) -> _Calibration:
    """Levels and radius offset fitted on the ``count`` grains with the most fringes.

    Skipped (``levels`` kept, no offset, limit ``opts.misfit``) when the levels are
    given and no radius offset is asked for.
    """
    if levels is not None and not opts.radius_range > 0:
        return _Calibration(levels, 0.0, {}, opts.misfit)
    order = calibration_order(job.image, job.grains, count)
    # Calibration only needs the grains that fit at once: no rescue here.
    quick = dataclasses.replace(opts, rescue_rounds=0)

    def fit_at(delta, which, options, starts=None):
        return job.fit(job.tasks(which, levels, options, delta, starts))

    fits = fit_at(0.0, order, quick)
    offset = 0.0
    if opts.radius_range > 0:
        offset, fits = fit_radius_offset(fit_at, order, fits, quick)
    seeds = {k: (f.f_n, f.f_t) for k, f in zip(order, fits, strict=True) if f.solved}
    # their noise: a first poor-fit limit
    return _Calibration(levels or calibrate_levels(fits), offset, seeds, misfit_limit(fits, opts))


def _main_pass(job: _FrameJob, cal: _Calibration, opts: SolveOptions,
               progress: Callable[[int, int], None] | None) -> list[GrainFit]:
    """Every grain at the calibration's levels, offset and limit; calibration grains from
    their fits. ``progress(done, total)`` as grains finish."""
    tasks = job.tasks(range(len(job.grains)), cal.levels,
                      dataclasses.replace(opts, misfit=cal.limit), cal.radius_offset, cal.seeds)
    done = [0]

    def advance(n):
        done[0] += n
        progress(done[0], len(tasks))

    return job.fit(tasks, progress=advance if progress else None)


def _limit_refits(job: _FrameJob, fits: list[GrainFit], cal: _Calibration,
                  opts: SolveOptions) -> tuple[list[GrainFit], SolveOptions]:
    """The poor-fit limit lowered to the frame's noise; fits between it and the first
    limit refitted (with the rescue), those above it flagged.

    A misfit well above the frame's own noise is a wrong fringe branch. Returns the
    fits and the options with the limit as ``misfit`` (as given if not lowered).
    """
    limit = misfit_limit(fits, opts)
    if not limit < opts.misfit:
        return fits, opts
    opts = dataclasses.replace(opts, misfit=limit)
    high = [k for k, f in enumerate(fits) if f.theta is not None
            and limit * f.gain < f.residual <= cal.limit * f.gain]
    refits = job.fit(job.tasks(high, cal.levels, opts, cal.radius_offset))
    fits = list(fits)
    for k, new in zip(high, refits, strict=True):
        fits[k] = new if new.cost < fits[k].cost else fits[k]
    return [mark_poor(f) if f.theta is not None and f.residual > limit * f.gain else f
            for f in fits], opts


def _network_rounds(job: _FrameJob, fits: list[GrainFit], cal: _Calibration,
                    opts: SolveOptions) -> list[GrainFit]:
    """Up to ``opts.network_rounds`` rounds: poor fits restarted from their neighbours'
    reconciled forces (unknown ones at the median of the known), a refit kept if better.

    Ends early when no fit is poor or no refit improved.
    """
    fits = list(fits)
    scene = job.scene
    for _ in range(opts.network_rounds):
        poor = [k for k, f in enumerate(fits) if f.theta is not None and not f.solved]
        if not poor:
            break
        f_n, f_t, *_ = reconcile(fits, job.rows, job.contacts, scene.frictionless,
                                 scene.friction, errors=False)
        starts = {}
        for k in poor:
            rr = job.rows[k]
            known = np.isfinite(f_n[rr])
            if known.any():  # else nothing from the network: the grain's own start
                typical = np.median(f_n[rr][known])
                starts[k] = (np.where(known, f_n[rr], typical), np.where(known, f_t[rr], 0.0))
        retry = job.fit(job.tasks(poor, cal.levels, opts, cal.radius_offset, starts))
        improved = False
        for k, new in zip(poor, retry, strict=True):
            if new.cost < fits[k].cost:
                fits[k], improved = new, True
        if not improved:
            break
    return fits


def _offset_radii(grains: pd.DataFrame, offset: float, scene: Scene) -> pd.DataFrame:
    """The grains with the radius offset (px) added to ``r_px`` (and ``r``, m), and recorded."""
    if offset:
        grains = grains.assign(r_px=grains["r_px"] + offset)
        if "r" in grains.columns:
            grains["r"] = grains["r"] + offset * scene.meters_per_pixel
    return grains.assign(radius_offset_px=offset)


def _with_unfitted(fitted: pd.DataFrame, invalid: pd.DataFrame) -> pd.DataFrame:
    """The fitted contact rows and the invalid candidates (NaN forces, a flag), by grain."""
    rest = invalid.assign(f_n=np.nan, f_t=np.nan, f_n_err=np.nan, f_t_err=np.nan,
                          sides=0, f_n_fit=np.nan, f_t_fit=np.nan, solved=False,
                          flag="not a contact (valid=False): not fitted")
    out = pd.concat([fitted, rest]).sort_values(["i", "contact_id"], kind="stable")
    return out.reset_index(drop=True)


def solve_frame(
    fringe_image: np.ndarray,
    grains: pd.DataFrame,
    contacts: pd.DataFrame,
    scene: Scene,
    *,
    executor: Executor | str | None = None,
    saturated: np.ndarray | None = None,
    bit_depth: int | None = None,
    options: SolveOptions | str | None = None,
    gain: float | None = None,
    background: float | None = None,
    calibration_grains: int = 12,
    keep_model: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Contact forces of one frame: per-grain fits, then reciprocity over the network.

    Long only for its documentation: the work is in the named steps of this module.

    Parameters
    ----------
    fringe_image : numpy.ndarray
        Float, fractions of full scale.
    grains : pandas.DataFrame
        id, x_px, y_px, r_px (+ x, y, r; optional ``edge``).
    contacts : pandas.DataFrame
        Directed rows (contact_id, i, j / WALL, wall, beta); rows with ``valid`` False
        are returned unfitted, NaN, with a flag.
    executor : Executor or str, optional
        Runs the grains (:func:`photoforce.executor.make_executor`; default serial).
    saturated : numpy.ndarray, optional
        Bool mask of clipped pixels (as read, e.g. ``Frame.saturated``).
    bit_depth : int, optional
        Without ``saturated``: the camera's bits per pixel; pixels within half a count
        of full scale are clipped (None: the 8-bit rule, ≥ 1 − 0.5/255).
    options : SolveOptions or str, optional
        Default: the scene's preset and ``radius_fit_px``.
    gain, background : float, optional
        Calibrated camera levels (fractions of full scale). When absent they are fitted
        on the ``calibration_grains`` (at most an eighth of the frame, at least 4)
        grains with the most fringes (largest G²) and their medians used for all.
    calibration_grains : int
        See ``gain``. On the same grains, unless the options' ``radius_range`` is 0,
        one radius offset for all disks is fitted to the fringe image
        (:func:`photoforce.solve.calibrate.fit_radius_offset`); the output's r_px (and
        r) include it. Then every grain is fitted; the poor-fit limit becomes
        ``misfit_noise`` × the frame's median misfit (not below ``misfit_floor``),
        grains above it are refitted with the rescue, and poor fits restart from their
        neighbours' reconciled forces (``network_rounds``).
    keep_model : bool
        Keep each grain's fitted model patch (:attr:`GrainFit.model`).
    progress : callable, optional
        ``progress(done, total)`` as grains finish their main-pass fit (a progress
        bar's hook: ``done`` of ``total = len(grains)``).

    Returns
    -------
    grains_out : pandas.DataFrame
        Columns added: solved, flag ("" or comma-separated reasons: no_contacts,
        one_contact, edge, saturated, too_few_pixels — unsolvable; poor_fit — the fit
        does not reproduce the image (RMS residual above ``misfit``·gain, a wrong fringe
        branch): its forces are kept in f_n_fit but not used; not_converged,
        ill_conditioned — solved, use with care), residual (RMS, full-scale
        fractions), converged, cond, n_contacts, n_pixels, i0 and background (levels
        used), net_force (|ΣF| / Σ f_n after reconciliation), radius_offset_px (the
        fitted offset, px; 0 when not fitted).
    contacts_out : pandas.DataFrame
        Columns added: f_n, f_t (N; both rows of a contact equal), f_n_err, f_t_err
        (standard errors, N), f_n_fit, f_t_fit (grain i's own fit), sides (grain fits
        that entered: 0–2), solved, flag ("" or why there is no force). Frictionless
        scenes: f_t ≡ 0 by assumption.
    """
    check_grains(grains, "solve_frame grains")
    check_contacts(contacts, grains, "solve_frame contacts", forces=False)
    if "valid" in contacts.columns and not contacts["valid"].all():
        keep = contacts["valid"].to_numpy(dtype=bool)
        g_out, c_out = solve_frame(fringe_image, grains, contacts[keep], scene,
                                   executor=executor, saturated=saturated, bit_depth=bit_depth,
                                   options=options, gain=gain, background=background,
                                   calibration_grains=calibration_grains,
                                   keep_model=keep_model, progress=progress)
        return g_out, _with_unfitted(c_out, contacts[~keep])
    opts = solve_options(scene if options is None else options)
    image = np.asarray(fringe_image, dtype=float)
    sat = saturated_pixels(image, saturated, bit_depth)
    contacts = contacts.reset_index(drop=True)
    own = not isinstance(executor, Executor)
    runner = make_executor(executor)
    try:
        job = _FrameJob.of(image, sat, grains, contacts, scene, keep_model, runner)
        levels = None if gain is None or background is None else (gain, background)
        cal = _calibrate(job, opts, levels, calibration_grains)
        fits = _main_pass(job, cal, opts, progress)
        fits, opts = _limit_refits(job, fits, cal, opts)
        fits = _network_rounds(job, fits, cal, opts)
    finally:
        if own:
            runner.close()
    return frame_tables(fits, _offset_radii(grains, cal.radius_offset, scene), contacts,
                        job.rows, scene)
