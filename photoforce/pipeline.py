"""Run the stages a scene asks for over a folder of frames.

Per frame: read → walls (only when the scene has walls) → detect → contacts
→ solve (f_n only for a frictionless scene) → stress. Across frames: track
(only with more than one good frame). One bad frame is recorded in the
summary with its one-line error and the others go on. Outputs in OUT::

    scene.toml                the scene used (its TOML)
    frames/<frame>.h5         tables grains, contacts, frame (stress) + scene + stages
    tables/<frame>_grains.csv, tables/<frame>_contacts.csv
    tracks.csv                frame, id, track_id (several frames)
    summary.csv               one row per frame: status, message, counts, Γ, τ, seconds

Every file is written atomically; a rerun skips frames whose store exists and
was made with the same scene (``resume``), so an interrupted run loses nothing.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import pandas as pd

from photoforce import io, outdir, track
from photoforce.api import reduce_frame, summary_row
from photoforce.config import Scene
from photoforce.errors import InputError
from photoforce.executor import Executor, SerialExecutor
from photoforce.progress import RunProgress
from photoforce.store import read_store, write_store

log = logging.getLogger(__name__)


def frame_stages(scene: Scene) -> list[str]:
    """The per-frame stages this scene needs, in order."""
    stages = ["read"]
    if scene.walls:
        stages.append("walls")
    return stages + ["detect", "contacts", "solve", "stress"]


def process_frame(frame: io.Frame, scene: Scene, out_dir: Path, executor: Executor, *,
                  read_seconds: float = 0.0, progress=None) -> dict:
    """Reduce one frame (:func:`photoforce.api.reduce_frame`) and write its outputs.

    The tables are written first and the store last: a store that exists marks
    the frame's outputs complete (resume trusts it). Returns the summary row.
    """
    result = reduce_frame(frame, scene, executor=executor, progress=progress)
    result.stage_seconds["read"] = read_seconds
    row = result.summary()
    io.write_csv(out_dir / "tables" / f"{frame.name}_grains.csv", result.grains)
    io.write_csv(out_dir / "tables" / f"{frame.name}_contacts.csv", result.contacts)
    meta = {
        "scene_toml": scene.to_toml(),
        "stages": frame_stages(scene),
        "source": [str(p.resolve()) for p in frame.paths],
        "walls_px": result.walls,
        "stage_seconds": result.stage_seconds,
        "noise": result.noise,
        "summary": row,
    }
    write_store(
        out_dir / "frames" / f"{frame.name}.h5",
        {"grains": result.grains, "contacts": result.contacts, "frame": result.stress},
        meta,
    )
    return row


def _resumed_row(out_dir: Path, name: str, scene: Scene) -> dict | None:
    """The summary row of a frame done before with this scene, or None to redo it.

    Done means: the store exists, is readable, was made with the same scene, and the
    frame's tables exist beside it.
    """
    store = out_dir / "frames" / f"{name}.h5"
    tables = [out_dir / "tables" / f"{name}_{t}.csv" for t in ("grains", "contacts")]
    if not store.exists() or not all(t.exists() for t in tables):
        return None
    try:
        stored, meta = read_store(store)
    except ValueError:
        return None
    if meta.get("scene_toml") != scene.to_toml():
        return None
    row = meta.get("summary") or summary_row(name, stored["grains"], stored["contacts"],
                                             stored["frame"], meta.get("stage_seconds", {}),
                                             friction=scene.friction,
                                             noise=meta.get("noise", float("nan")))
    return {**row, "message": "resumed: done before"}


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line."""
    return " ".join(str(exc).split()) or type(exc).__name__


def run_folder(
    folder: str | Path,
    out_dir: str | Path,
    scene: Scene,
    *,
    executor: Executor | None = None,
    resume: bool = True,
    progress: RunProgress | None = None,
    strict: bool = False,
) -> pd.DataFrame:
    """Reduce every frame of ``folder`` into ``out_dir``; returns the summary table.

    ``progress``: where to show progress (:class:`photoforce.progress.RunProgress`);
    None shows nothing. Every frame has its full row in the summary, whether it was
    reduced now or resumed from an earlier run with the same scene. A frame whose
    input is bad (:class:`~photoforce.errors.InputError`, an OS error) gets status
    ``error`` and its one-line message, and the others go on; any other exception
    is a bug: logged with its traceback and recorded as an internal error, or
    raised with ``strict`` (tests run strict, so bugs surface as bugs).
    """
    folder, out_dir = Path(folder), Path(out_dir)
    outdir.check_out_dir(folder, out_dir)
    with outdir.RunLock(out_dir):
        return _run_locked(folder, out_dir, scene, executor or SerialExecutor(), resume,
                           progress, strict)


def _run_locked(folder, out_dir, scene, executor, resume, progress, strict) -> pd.DataFrame:
    """:func:`run_folder` once the output folder is locked."""
    outdir.remove_partials(out_dir)
    io.atomic_write_text(out_dir / "scene.toml", scene.to_toml())
    frames = io.iter_frames(folder, scene)  # an empty or missing folder fails here, first
    manifest = outdir.Manifest(out_dir, folder)
    rows = []
    while True:
        start = time.perf_counter()
        try:
            ref, frame = next(frames)
        except StopIteration:
            break
        read_seconds = time.perf_counter() - start
        row = _resumed_row(out_dir, ref.name, scene) if resume else None
        if row is not None:
            log.info("%s: done before, resumed", ref.name)
        else:
            try:
                if isinstance(frame, io.FrameError):
                    raise frame
                log.info("%s: read %.2f s", ref.name, read_seconds)
                row = process_frame(frame, scene, out_dir, executor, read_seconds=read_seconds,
                                    progress=progress.grains(ref.name) if progress else None)
            except (InputError, OSError) as exc:
                log.warning("%s: %s", ref.name, exc)
                row = {"frame": ref.name, "status": "error", "message": _one_line(exc)}
            except Exception as exc:  # a bug: recorded so that the batch goes on
                if strict:
                    raise
                log.exception("%s: internal error", ref.name)
                row = {"frame": ref.name, "status": "error",
                       "message": f"{ref.paths[0]}: internal error (a bug, please report it): "
                                  f"{type(exc).__name__}: {_one_line(exc)}"}
        rows.append(row)
        manifest.frame(ref.name, row["status"])
        if progress:
            progress.frame_done(row)
    summary = pd.DataFrame(rows)
    good = summary.loc[summary["status"] == "ok", "frame"].tolist()
    outdir.fence_stale(out_dir, good)
    if len(good) > 1:
        tables = [read_store(out_dir / "frames" / f"{name}.h5")[0]["grains"] for name in good]
        linked = track.link_frames(tables)
        tracks = pd.concat(
            [
                t.assign(frame=name)[["frame", "id", "track_id"]]
                for name, t in zip(good, linked, strict=True)
            ],
            ignore_index=True,
        )
        io.write_csv(out_dir / "tracks.csv", tracks)
    else:
        (out_dir / "tracks.csv").unlink(missing_ok=True)  # an older run's tracks
    io.write_csv(out_dir / "summary.csv", summary)
    manifest.complete()
    return summary


def read_run(out_dir: str | Path) -> list[tuple[pd.DataFrame, pd.DataFrame]]:
    """The (grains, contacts) of the frames a :func:`run_folder` output marks ok, in order.

    Only frames the latest run's manifest (``run.json``) marks ok are read: a frame
    that failed in that run is not read from an older store. Outputs without a
    manifest (older versions) give every store, in natural order.
    """
    out_dir = Path(out_dir)
    names = outdir.ok_frames(out_dir)
    if names is None:
        stores = sorted((out_dir / "frames").glob("*.h5"), key=lambda p: io.natural_key(p.name))
    else:
        stores = [out_dir / "frames" / f"{name}.h5" for name in names]
    if not stores:
        raise InputError(f"{io.display(out_dir)}: no frames/*.h5 stores of ok frames "
                         "(not a photoforce run output, or every frame failed)")
    tables = [read_store(p)[0] for p in stores]
    return [(t["grains"], t["contacts"]) for t in tables]
