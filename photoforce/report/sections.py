"""The report's sections as HTML: run overview, truth and presets, one per frame, scene.

Each function takes what :mod:`photoforce.report.data` read and
:mod:`photoforce.report.quality` computed, draws its figures through
:class:`Figures` and returns escaped HTML (:mod:`photoforce.report.page`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from photoforce.api import RIM_BAND_PX, fit_images
from photoforce.config import Scene
from photoforce.quality import (
    frame_error_scale,
    own_imbalance,
    residual_over_noise,
    two_sided,
)
from photoforce.report import figures, quality
from photoforce.report.data import FrameOutput, RunOutput
from photoforce.report.page import esc, facts, figure, number, row, section, table
from photoforce.truth import compare_forces

SUMMARY_COLUMNS = ("frame", "status", "n_grains", "n_contacts", "n_solvable", "solved_share",
                   "n_flagged", "n_stress", "z", "gamma", "tau_over_gamma", "seconds")
SUMMARY_HEADERS = {"n_grains": "grains", "n_contacts": "contacts", "n_solvable": "solvable",
                   "solved_share": "solved share", "n_flagged": "flagged", "n_stress": "Σ_i known",
                   "gamma": "Γ (N·m)", "tau_over_gamma": "τ/Γ", "seconds": "seconds"}
ERROR_HEADERS = {"median_error": "median error", "p95_error": "p95 error",
                 "solved_share": "solved", "n_true": "true contacts"}
ERROR_FORMATS = {"median_error": ".2%", "p95_error": ".2%", "solved_share": ".1%"}


class Figures:
    """Draws the figures when matplotlib is there, and otherwise lists what it left out.

    ``missing``: None, or the one line why no figure is drawn; ``left_out``: the
    figures not drawn.
    """

    def __init__(self) -> None:
        self.missing = figures.unavailable()
        self.left_out: list[str] = []

    def draw(self, what: str, function, *args) -> bytes | None:
        """PNG bytes of ``function(*args)``, or None (recorded as ``what``) without matplotlib."""
        if self.missing:
            self.left_out.append(what)
            return None
        return function(*args)

    def show(self, png: bytes | None, caption: str) -> str:
        """The figure's HTML, or the line saying it was left out."""
        return figure(png, caption, missing=self.missing or "")


def header(run: RunOutput, figs: Figures, image_problems: list[tuple[str, str]],
           contents: list[tuple[str, str]], written: str, version: str) -> str:
    """Title, where the run is, notices (figures left out, photographs gone), contents."""
    summary = run.summary
    ok = len(run.ok_frames)
    parts = [
        "<h1>photoforce QC report</h1>",
        f'<p class="meta">Run output <code>{esc(run.folder.resolve())}</code> · scene '
        f"“{esc(run.scene.name)}” · {len(summary)} frame(s): {ok} ok, {len(summary) - ok} "
        f"failed · written {esc(written)} by photoforce {esc(version)}</p>",
    ]
    if figs.left_out:
        items = "".join(f"<li>{esc(what)}</li>" for what in figs.left_out)
        parts.append(f'<div class="notice"><b>{len(figs.left_out)} figure(s) left out</b>: '
                     f"{esc(figs.missing)}. Tables and numbers are complete.<ul>{items}</ul>"
                     "</div>")
    if image_problems:
        items = "".join(f"<li>{esc(name)}: {esc(why)}</li>" for name, why in image_problems)
        parts.append('<div class="notice"><b>Photographs not found</b> (their network is drawn '
                     "on white; fit images and the noise estimate are left out):"
                     f"<ul>{items}</ul></div>")
    links = "".join(f'<li><a href="#{anchor}">{esc(title)}</a></li>' for anchor, title in contents)
    parts.append(f"<nav><ul>{links}</ul></nav>")
    return "".join(parts)


def overview(run: RunOutput, figs: Figures, stage_seconds: pd.DataFrame) -> str:
    """The summary table of every frame, the failed frames' messages, plots over frames."""
    summary = run.summary
    columns = [c for c in SUMMARY_COLUMNS if c in summary]
    parts = [table(summary[columns], formats={"solved_share": ".1%", "z": ".3f",
                                              "seconds": ".2f"}, headers=SUMMARY_HEADERS)]
    errors = run.error_frames
    if len(errors):
        items = "".join(f"<li><b>{esc(name)}</b>: {esc(message)}</li>"
                        for name, message in errors.itertuples(index=False))
        parts.append(f'<div class="error"><b>Frames that failed</b><ul>{items}</ul></div>')
    ok = summary[summary["status"] == "ok"]
    if len(ok):
        png = figs.draw("Γ, τ/Γ, z, solved share and time over frames", figures.over_frames,
                        ok, stage_seconds)
        parts.append(figs.show(png, "Over the ok frames: the frame's Γ = Tr Σ (N·m) and τ/Γ "
                               "over the grains whose Σ_i is known, z of the non-rattlers, share "
                               "of the grains with ≥ 2 contacts whose fit is solved, flagged "
                               "grains, and wall-clock seconds per stage (from each store's "
                               "stage_seconds)."))
        seconds = stage_seconds.rename_axis("frame").reset_index()
        parts.append("<h3>Seconds per stage</h3>"
                     + table(seconds, formats={c: ".2f" for c in stage_seconds.columns}))
    return section("overview", "Run overview", "".join(parts))


def truth_and_presets(truth_rows: list[dict], presets_html: str) -> str:
    """Force errors against the truth per frame, and the preset table (or why not)."""
    if truth_rows:
        body = ("<p>Vector error |f − f_true| / |f_true| (median, p95) of the true contacts "
                f"with load |f_true| / median true f_n &gt; {quality.LOAD_MIN} (directed rows, "
                "counted in “true contacts”; truth/ beside the images), over the solved ones; "
                "“solved”: the share of them that has a force. The same in every frame's "
                "section and in the preset table.</p>"
                + table(pd.DataFrame(truth_rows), formats=ERROR_FORMATS, headers=ERROR_HEADERS))
    else:
        body = ("<p>No truth files (<code>truth/&lt;frame&gt;_grains.csv</code>, "
                "<code>_contacts.csv</code> beside the images): not a synthetic scene, so "
                "no comparison with true forces.</p>")
    return section("truth", "Against the truth, and error against run time",
                   body + "<h3>Error against run time of the presets</h3>" + presets_html)


def presets_table(presets: pd.DataFrame, csv_path: Path) -> str:
    """The preset table (:func:`photoforce.report.quality.preset_table`) as HTML, and its CSV."""
    name = str(presets["frame"].iloc[0])
    shown = presets.drop(columns=["frame"])
    if not (shown["problem"] != "").any():
        shown = shown.drop(columns=["problem"])
    formats = {**ERROR_FORMATS, "seconds": ".2f", "seconds_per_grain": ".4f"}
    headers = {**ERROR_HEADERS, "n_grains": "grains", "seconds_per_grain": "seconds per grain"}
    return (f"<p>Frame <b>{esc(name)}</b> reduced again from its photograph with each preset "
            "(<code>photoforce.api.reduce_frame</code>, serial executor, one core), timed "
            "from reading the image to the stress; errors against its truth as above. "
            f"Also in <code>{esc(csv_path.name)}</code>.</p>"
            + table(shown, formats=formats, headers=headers))


def _grain_title(grain: pd.Series, residuals: pd.Series) -> str:
    ratio = residuals.get(grain["id"], np.nan)
    flag = str(grain["flag"]).split(",")[0] or "ok"
    return f"grain {grain['id']}: {number(float(ratio), '.2g')} σ\n{flag}"


def _fit_panel_png(frame: FrameOutput, scene: Scene, ids: list[int], residuals: pd.Series,
                   noise: float) -> bytes:
    by_id = frame.grains.set_index("id", drop=False)
    # only the valid rows: fit_images draws no model when a rejected candidate (NaN) is there
    valid = quality.valid_rows(frame.contacts)
    panels = [(_grain_title(by_id.loc[g], residuals),
               fit_images(frame.image.fringe, frame.grains, valid, scene, g))
              for g in ids]
    return figures.fit_panel(panels, noise)


def _fit_panels(frame: FrameOutput, scene: Scene, figs: Figures, residuals: pd.Series,
                noise: float) -> list[str]:
    worst = quality.worst_grains(frame.grains)
    sample = quality.sample_grains(frame.grains, exclude=worst)
    parts = []
    for ids, what in ((sample, f"a sample of {len(sample)} grains (evenly over the ids)"),
                      (worst, f"the {len(worst)} worst fits (largest residual)")):
        if not ids:
            continue
        png = figs.draw(f"{frame.name}: fit images of {what}", _fit_panel_png, frame, scene, ids,
                        residuals, noise)
        parts.append(figs.show(png, f"Observed, fitted model and residual (observed − model) of "
                               f"{what}; fractions of full scale, disk less a "
                               f"{RIM_BAND_PX:g} px rim band; "
                               "titles: RMS fit residual over the image noise σ, and the "
                               "grain's first flag."))
    return parts


def _flag_tables(grains: pd.DataFrame, contacts: pd.DataFrame) -> str:
    groups = quality.contact_flag_groups(contacts)
    groups["valid"] = np.where(groups["valid"], "contact", "rejected candidate")
    contact_html = (table(groups, headers={"valid": "kind"}) if len(groups)
                    else "<p>Every valid contact has a force.</p>")
    return ("<h3>Flags</h3><p>Grains per flag (a grain with several flags counts under "
            "each):</p>" + table(quality.grain_flag_counts(grains))
            + "<p>Contacts without a force, each contact once, by reason (grain ids left out "
            "of the reasons):</p>" + contact_html)


def frame_section(k: int, frame: FrameOutput, scene: Scene, figs: Figures) -> tuple[str, dict]:
    """One frame: facts, force network, fit images, flags, distributions, truth.

    Returns the section's HTML and the frame's row of the truth table (empty without
    truth).
    """
    grains, contacts = frame.grains, frame.contacts
    image = frame.image
    noise = quality.fringe_noise(image.fringe, grains) if image is not None else np.nan
    residuals = residual_over_noise(grains, noise).dropna() if image is not None else None
    imbalance = own_imbalance(grains, contacts)["net_force"]
    sides = two_sided(contacts)["disagreement"]
    ratios = quality.force_ratios(contacts)
    offset = grains["radius_offset_px"].iloc[0] if "radius_offset_px" in grains else np.nan
    items = [("images", ", ".join(str(p) for p in frame.sources) or "none named"),
             ("photograph", frame.image_problem or "read back"),
             ("grains / valid contacts (each once)",
              f"{len(grains)} / {quality.valid_rows(contacts)['contact_id'].nunique()}"),
             ("grains solved", f"{int(grains['solved'].sum())}"),
             ("image noise σ (gaps, full scale)", number(noise, ".3g")),
             ("radius offset fitted (px)", number(float(offset), "+.2f")),
             ("fit residual / σ: median, p90",
              "–" if residuals is None or residuals.empty else
              f"{np.median(residuals):.3g}, {np.percentile(residuals, 90):.3g}"),
             ("own-fit imbalance |Σ f| / Σ f_n: median, p95",
              "–" if imbalance.empty else
              f"{np.median(imbalance):.3g}, {np.percentile(imbalance, 95):.3g}"),
             ("two-sided disagreement of a contact's own fits: median, p95 (contacts)",
              "–" if sides.empty else f"{np.median(sides):.3g}, "
              f"{np.percentile(sides, 95):.3g} ({len(sides)})"),
             ("error scale: the forces' errors over the fits' noise-only errors, from the "
              "two sides of each contact",
              number(frame_error_scale(grains), ".3g"))]
    png = figs.draw(f"{frame.name}: force network", figures.force_network,
                    image.fringe if image is not None else None, grains, contacts,
                    frame.walls_px)
    where = "the fringe channel of the photograph" if image is not None else (
        "white (the photograph is gone)")
    network = figs.show(png, f"Force network on {where}: grains as circles (flagged ones "
                        "orange, with their flags), a line between the centres of grains in "
                        "contact (to the contact point for a wall) with width ∝ f_n; valid "
                        "contacts without a force dotted; rejected candidates not drawn.")
    parts = [row(network, facts(items) + _flag_tables(grains, contacts)), "<h3>Fits</h3>"]
    if image is not None:
        parts.append(row(*_fit_panels(frame, scene, figs, residuals, noise)))
    else:
        parts.append(f'<p class="missing">Fit images left out: {esc(frame.image_problem)}</p>')
    png = figs.draw(f"{frame.name}: distributions", figures.distributions, ratios,
                    None if residuals is None else residuals.to_numpy(), imbalance.to_numpy())
    cells = ["<h3>Distributions</h3>" + figs.show(
        png, f"Left: f_n/⟨f_n⟩ of the {len(ratios)} solved valid contacts, each once. Middle: "
        f"RMS fit residual of the {0 if residuals is None else len(residuals)} fitted grains "
        "over the image noise σ. Right: net-force imbalance |Σ f| / Σ f_n of each grain's own "
        f"fit (f_n_fit, f_t_fit, before reciprocity), {len(imbalance)} grains with ≥ 2 "
        "contacts.")]
    truth_row: dict = {}
    if frame.truth is not None:
        compared = compare_forces(grains, contacts, *frame.truth)
        truth_row = {"frame": frame.name, **quality.truth_errors(compared)}
        png = figs.draw(f"{frame.name}: fitted against true forces", figures.truth_scatter,
                        compared, quality.LOAD_MIN)
        cells.append("<h3>Against the truth</h3>" + table(
            pd.DataFrame([truth_row]).drop(columns=["frame"]), formats=ERROR_FORMATS,
            headers=ERROR_HEADERS) + figs.show(
            png, "Left: fitted against true f_n (N) of the solved true contacts; dotted: "
            "equality. Right: vector error against the load |f_true| / median true f_n; "
            f"dashed: the load {quality.LOAD_MIN} below which contacts are not counted."))
    parts.append(row(*cells))
    return section(f"frame-{k}", f"Frame {frame.name}", "".join(parts)), truth_row


def unreadable_frame(k: int, name: str, problem: str) -> str:
    """The section of an ok frame whose store cannot be read."""
    return section(f"frame-{k}", f"Frame {name}", f'<p class="error">{esc(problem)}</p>')


def scene_and_method(run: RunOutput) -> str:
    """The scene's TOML as the run wrote it, and how the report's numbers are made."""
    method = (
        "<ul>"
        "<li><b>Image noise σ</b>: <code>photoforce.contacts.background_noise</code> on the "
        "fringe image: the robust spread (1.4826 × MAD) of horizontal pixel-to-pixel "
        "differences over √2, over pixel pairs outside every detected disk grown by 2 px "
        "(no stress there, only noise). Photon noise grows with the light, so on the "
        "brighter disks a perfect fit reads somewhat above 1 σ.</li>"
        "<li><b>Fit residual</b>: the grain's <code>residual</code> column, RMS of observed − "
        "model over its fitted pixels (fractions of full scale).</li>"
        "<li><b>Imbalance</b>: |Σ f| / Σ f_n over a grain's valid contacts with its own fit's "
        "forces (<code>f_n_fit</code>, <code>f_t_fit</code>, "
        "<code>photoforce.tables.force_vectors</code>), grains with ≥ 2 fitted contacts.</li>"
        "<li><b>Fit images</b>: <code>photoforce.api.fit_images</code>, the forward model of "
        "the grain's own fit through the fit's camera model.</li>"
        "<li><b>Image frame</b>: x = column, y = row pointing down, in px.</li>"
        "</ul>"
    )
    return section("scene", "Scene and method",
                   f"<h3>Scene (<code>{esc(run.folder / 'scene.toml')}</code>)</h3>"
                   f"<pre>{esc(run.scene_toml)}</pre><h3>How the numbers are made</h3>{method}")
