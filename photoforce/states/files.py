"""File I/O of the state analysis: solved-force frames in, correlation tables out.

:func:`load_solved` reads a ``photoforce run`` output, a PeGS output folder or a
RigidLibrary matrix set; :func:`write_results` writes every state's CSVs, JSON and
(optionally) figures.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from photoforce import io
from photoforce.errors import InputError
from photoforce.states.analysis import StateResult


def load_solved(source: str | Path, *, fmt: str = "auto", meters_per_pixel: float | None = None,
                friction: float | None = None, tangential_sign: float = 1.0):
    """Solved-force frames from a folder.

    Parameters
    ----------
    source
        A ``photoforce run`` output, a PeGS output folder or a RigidLibrary matrix set.
    fmt
        ``"run"`` (its ok frames, μ from its scene unless given), ``"pegs"``,
        ``"rigid"`` or ``"auto"`` (whichever the folder holds).
    meters_per_pixel, friction
        Image scale (m/px) and μ; required for PeGS and RigidLibrary folders.
    tangential_sign
        Sign of the tangential force of PeGS and RigidLibrary files (+1 or −1).

    Returns
    -------
    frames, labels, friction, scale
        (grains, contacts) pairs (m, N), the frames' names, μ and the tables' scale
        (m/px; positions given in pixels, e.g. ``--region``, are multiplied by it).
    """
    from photoforce import pegs_format, rigid_format

    source = Path(source)
    if fmt == "auto":
        fmt = ("run" if (source / "frames").is_dir() else "pegs" if any(
            (source / n).is_file() for n in pegs_format.POSITION_FILES) else "rigid"
            if any(source.glob(f"*{rigid_format.PARTICLES}")) else "")
        if not fmt:
            raise InputError(f"{source}: not a photoforce run output, a PeGS output folder or "
                             "a RigidLibrary matrix set")
    if fmt == "run":
        from photoforce import outdir
        from photoforce.config import load_scene
        from photoforce.pipeline import read_run

        frames = read_run(source)
        names = outdir.ok_frames(source)
        if names is None:  # the order read_run uses for outputs without a manifest
            names = sorted((p.stem for p in (source / "frames").glob("*.h5")),
                           key=io.natural_key)
        if friction is None:
            friction = load_scene(source / "scene.toml").friction
        g = frames[0][0]
        scale = float(np.median(g["x"] / g["x_px"])) if "x_px" in g else 1.0
        return frames, names, friction, scale
    if fmt not in ("pegs", "rigid"):
        raise InputError(f"format: {fmt!r} is not auto, run, pegs or rigid")
    if meters_per_pixel is None or friction is None:
        raise InputError(f"{source}: a {fmt} folder needs --meters-per-pixel and --friction")
    if fmt == "pegs":
        grains, contacts = pegs_format.read_pegs(
            *pegs_format.find_pegs_files(source), meters_per_pixel=meters_per_pixel,
            tangential_sign=tangential_sign)
        by_frame = dict(tuple(contacts.groupby("frame", sort=False)))
        frames = [(g, by_frame.get(f, contacts.iloc[:0])) for f, g in grains.groupby("frame")]
        labels = [str(f) for f in sorted(grains["frame"].unique())]
    else:
        frames, labels = rigid_format.read_rigid(source, meters_per_pixel=meters_per_pixel,
                                                 tangential_sign=tangential_sign)
    return frames, labels, friction, meters_per_pixel


def write_results(out: str | Path, results: list[StateResult], frames: pd.DataFrame, *,
                  source: str, plot: bool = False) -> list[Path]:
    """Write the states' tables, numbers and (with ``plot``) figures; atomic writes.

    Parameters
    ----------
    out
        Output folder: ``frames.csv`` (every frame, its status and reason) and, per
        state, ``radial.csv``, ``cuts.csv``, ``real_space.csv``, ``state_frames.csv``,
        ``correlation.json`` (and the four PNGs of
        :func:`photoforce.correlation_plots.write_state_figures`) — in ``out`` for one
        state, in ``out/<state>/`` (with ``states.csv`` and a summary
        ``correlation.json``) for several.
    results, frames
        What :func:`correlate_frames` returns.
    source
        The input, recorded in every JSON.
    plot
        Write the figures (needs matplotlib).

    Returns
    -------
    list of Path
        The files written.
    """
    out = Path(out)
    paths = [io.write_csv(out / "frames.csv", frames)]
    for r in results:
        folder = out if len(results) == 1 else out / r.name
        paths += [io.write_csv(folder / f"{name}.csv", r.tables[key]) for name, key in
                  (("radial", "radial"), ("cuts", "cuts"), ("real_space", "real_space"),
                   ("state_frames", "frames"))]
        if plot:
            from photoforce import correlation_plots

            figures = correlation_plots.write_state_figures(folder, r)
            r.numbers["figures"] = [str(p) for p in figures]
            paths += figures
        paths.append(io.write_json(folder / "correlation.json", {"input": source, **r.numbers}))
    if len(results) > 1:
        summary = pd.DataFrame([{
            "state": r.name, "frames": " ".join(r.numbers["frame_labels"]),
            "gamma_per_grain": r.numbers["gamma_per_grain"],
            "tau_over_gamma": r.numbers["tau_over_gamma"], "z": r.numbers["z"],
            "K": r.k, "xi": r.numbers["isotropic_fit_at_K_gamma"].get("xi", np.nan),
            "xi_err": r.numbers["isotropic_fit_at_K_gamma"].get("xi_err", np.nan),
            "fit_status": r.numbers["isotropic_fit_at_K_gamma"]["status"]} for r in results])
        paths.append(io.write_csv(out / "states.csv", summary))
        paths.append(io.write_json(out / "correlation.json", {
            "input": source, "c": results[0].numbers["c"], "D": results[0].numbers["D"],
            "states": summary.to_dict(orient="records"),
            "excluded_frames": results[0].numbers["excluded_frames"]}))
    return paths
