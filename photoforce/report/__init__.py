"""The QC report of a ``photoforce run`` output: one self-contained HTML file.

:func:`write_report` reads a run output folder (``summary.csv``, ``scene.toml``,
``frames/*.h5`` and the photographs they name) and writes ``report.html`` beside
them: per ok frame the force network on the photograph, fit images of a sample of
grains and of the worst fits, the flags, distributions of f_n/⟨f_n⟩, of the fit
residual over the image noise and of the fits' force imbalance; over frames Γ,
τ/Γ, z, the solved share and the time; with truth files (synthetic scenes) the
fitted against the true forces and the error against run time of the solver
presets (also ``presets.csv``). Every image is embedded as a data URI, the CSS is
inline and there is no JavaScript, so the file opens anywhere, offline.

Modules: :mod:`~photoforce.report.data` reads the folder,
:mod:`~photoforce.report.quality` computes the numbers,
:mod:`~photoforce.report.figures` draws PNGs (matplotlib, optional),
:mod:`~photoforce.report.sections` and :mod:`~photoforce.report.page` make the HTML.
"""

from __future__ import annotations

import logging
from datetime import datetime
from pathlib import Path

import pandas as pd

from photoforce import __version__
from photoforce.errors import InputError
from photoforce.io import atomic_write_text, write_csv
from photoforce.pipeline import frame_stages
from photoforce.report import page, quality, sections
from photoforce.report.data import frame_source, read_frame_output, read_run_output

REPORT_NAME = "report.html"
PRESETS_NAME = "presets.csv"

log = logging.getLogger(__name__)

__all__ = ["PRESETS_NAME", "REPORT_NAME", "write_report"]


def write_report(out_dir: str | Path, *, presets: bool = True) -> Path:
    """Write ``OUT/report.html`` for the run output folder ``out_dir``; returns its path.

    Parameters
    ----------
    out_dir
        A :func:`photoforce.pipeline.run_folder` output folder.
    presets
        Re-solve the first frame with truth with each solver preset (serial; about
        three times that frame's solve time) for the error-against-run-time table,
        also written as ``OUT/presets.csv``. False skips it, and the report says so.

    Returns
    -------
    Path
        The report, written atomically.

    Raises
    ------
    photoforce.errors.InputError
        One line, when ``out_dir`` is not a run output (no ``summary.csv``); a broken
        ``scene.toml`` is a :class:`photoforce.config.ConfigError`.
    """
    run = read_run_output(out_dir)
    figs = sections.Figures()
    frame_parts, truth_rows, seconds, problems = [], [], {}, []
    preset_frame = None
    contents = [("overview", "Run overview"), ("truth", "Against the truth, presets")]
    for k, name in enumerate(run.ok_frames, start=1):
        contents.append((f"frame-{k}", f"Frame {name}"))
        try:
            frame = read_frame_output(run, name)
        except InputError as exc:
            frame_parts.append(sections.unreadable_frame(k, name, str(exc)))
            continue
        log.info("report: frame %s", name)
        part, truth_row = sections.frame_section(k, frame, run.scene, figs)
        frame_parts.append(part)
        seconds[name] = frame.stage_seconds
        if frame.image_problem:
            problems.append((name, frame.image_problem))
        if truth_row:
            truth_rows.append(truth_row)
            if preset_frame is None and frame.image is not None:
                preset_frame = (frame_source(frame.sources), frame.truth, name)
    contents.append(("scene", "Scene and method"))

    if not presets:
        presets_html = ("<p>Skipped (<code>--no-presets</code>): no frame was solved again "
                        "with the presets.</p>")
    elif preset_frame is None:
        presets_html = ("<p>Not made: it needs a frame with truth files and its photograph, and "
                        "this run has none.</p>")
    else:
        table = quality.preset_table(preset_frame[0], run.scene, preset_frame[1],
                                     preset_frame[2])
        csv_path = write_csv(run.folder / PRESETS_NAME, table)
        presets_html = sections.presets_table(table, csv_path)

    stage_order = frame_stages(run.scene)
    stage_seconds = pd.DataFrame.from_dict(seconds, orient="index", dtype=float)
    stage_seconds = stage_seconds.reindex(
        index=[n for n in run.ok_frames if n in seconds],
        columns=sorted(stage_seconds.columns, key=lambda s: (
            stage_order.index(s) if s in stage_order else len(stage_order), s)))
    body = [sections.overview(run, figs, stage_seconds),
            sections.truth_and_presets(truth_rows, presets_html), *frame_parts,
            sections.scene_and_method(run)]
    written = datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    head = sections.header(run, figs, problems, contents, written, __version__)
    text = page.document(f"photoforce report: {run.scene.name}", head + "".join(body))
    return atomic_write_text(run.folder / REPORT_NAME, text)
