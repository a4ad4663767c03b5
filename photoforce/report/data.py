"""Read a ``photoforce run`` output folder back for the report: summary, scene, frames.

Everything the report shows comes from the folder itself: ``summary.csv`` (one row
per frame, ok or error), ``scene.toml`` and each ok frame's store
``frames/<frame>.h5`` (tables and the meta ``source``, ``walls_px``,
``stage_seconds``). The photographs are read again from the store's ``source``
paths, and a synthetic frame's truth from ``truth/`` beside them; either may be
gone, and the report then says so instead of failing.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from photoforce import io
from photoforce.api import load_frame
from photoforce.config import Scene, load_scene
from photoforce.errors import InputError
from photoforce.store import read_store
from photoforce.truth import read_truth

TEXT_COLUMNS = ("frame", "status", "message")
"""Columns of ``summary.csv`` read as text (a frame named "NA" stays "NA")."""


@dataclass
class RunOutput:
    """A run output folder: where it is, its scene (and TOML text) and its summary table."""

    folder: Path
    scene: Scene
    scene_toml: str
    summary: pd.DataFrame

    @property
    def ok_frames(self) -> list[str]:
        """Names of the frames whose status is ok, in the summary's order."""
        return self.summary.loc[self.summary["status"] == "ok", "frame"].tolist()

    @property
    def error_frames(self) -> pd.DataFrame:
        """The summary rows of the frames that failed (frame, message)."""
        return self.summary.loc[self.summary["status"] != "ok", ["frame", "message"]]

    def store_path(self, name: str) -> Path:
        """The frame's store ``frames/<name>.h5``."""
        return self.folder / "frames" / f"{name}.h5"


@dataclass
class FrameOutput:
    """One ok frame of a run: its tables, store meta, images and truth.

    ``grains``/``contacts``: the run's tables (forces in N); ``meta``: the store's
    metadata; ``sources``: the image paths the run read; ``image``: the frame read
    back from them (fractions of full scale), None when it cannot be read, with the
    one-line reason in ``image_problem``; ``truth``: the true (grains, contacts) of a
    synthetic frame, or None.
    """

    name: str
    grains: pd.DataFrame
    contacts: pd.DataFrame
    meta: dict
    sources: tuple[Path, ...]
    image: io.Frame | None
    image_problem: str
    truth: tuple[pd.DataFrame, pd.DataFrame] | None

    @property
    def walls_px(self) -> dict[str, float]:
        """Wall faces the run used (px): left/right are columns, top/bottom rows."""
        return dict(self.meta.get("walls_px") or {})

    @property
    def stage_seconds(self) -> dict[str, float]:
        """Wall-clock time per stage of this frame (s)."""
        return dict(self.meta.get("stage_seconds") or {})


def read_run_output(folder: str | Path) -> RunOutput:
    """The scene and summary of a run output folder.

    Raises
    ------
    photoforce.errors.InputError
        One line, when ``folder`` has no ``summary.csv`` (not a run output); a missing
        or broken ``scene.toml`` is a :class:`photoforce.config.ConfigError`.
    """
    folder = Path(folder)
    path = folder / "summary.csv"
    if not path.is_file():
        raise InputError(f"{folder}: no summary.csv (not a photoforce run output folder)")
    summary = pd.read_csv(path, keep_default_na=False, dtype={c: str for c in TEXT_COLUMNS})
    for column in summary.columns:
        if column not in TEXT_COLUMNS:
            summary[column] = pd.to_numeric(summary[column], errors="coerce")
    for column in TEXT_COLUMNS:
        if column not in summary:
            summary[column] = ""
    scene = load_scene(folder / "scene.toml")
    return RunOutput(folder, scene, (folder / "scene.toml").read_text(encoding="utf-8"),
                     summary)


def frame_source(sources: tuple[Path, ...]) -> Path | tuple[Path, Path]:
    """What :func:`photoforce.api.load_frame` takes for these paths: one RGB image or a pair."""
    return sources[0] if len(sources) == 1 else (sources[0], sources[1])


def read_frame_output(run: RunOutput, name: str) -> FrameOutput:
    """One ok frame's store, its photograph read back, and its truth when present.

    Raises :class:`~photoforce.errors.InputError` (one line) when the store cannot be
    read; an image that is gone is not an error (``image`` None, ``image_problem``
    says why).
    """
    tables, meta = read_store(run.store_path(name))
    sources = tuple(Path(p) for p in meta.get("source") or ())
    image, problem = None, ""
    if not sources:
        problem = "the store names no source image"
    else:
        try:
            image = load_frame(frame_source(sources), run.scene, name=name)
        except (ValueError, OSError) as exc:
            problem = f"photograph not read back: {exc}"
    truth = read_truth(sources[0], name) if sources else None
    return FrameOutput(name, tables["grains"], tables["contacts"], meta, sources, image,
                       problem, truth)

