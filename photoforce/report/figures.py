"""The report's figures, each a small PNG (bytes) drawn with matplotlib (extra ``plot``).

matplotlib is imported only inside the functions, through :class:`matplotlib.figure.Figure`
(no pyplot, no global backend), so that the report writes without it: :func:`unavailable`
says whether the figures can be drawn. Image axes are in the image frame: x = column,
y = row, pointing down, in px.
"""

from __future__ import annotations

import io

import numpy as np
import pandas as pd

from photoforce.api import FitImages
from photoforce.tables import WALL

DPI = 85
"""Resolution of every figure (dots per inch): small PNGs keep the report a few MB."""

X_LABEL = "x (px, column)"
Y_LABEL = "y (px, row, pointing down)"
MAX_LINE_PT = 5.0
"""Line width (pt) of the largest f_n in the force network; the others in proportion."""
MIN_LINE_PT = 0.25
"""Thinnest force line drawn (pt), so that weak contacts stay visible."""
UNSOLVED_LINE_PT = 1.8
"""Width (pt) of the dotted line of a valid contact without a force."""
PHOTO_LEVEL = 0.6
"""Grey level (fraction of white) at which full scale of the photograph is shown."""
FORCE_COLOR = "#ff3b30"
UNSOLVED_COLOR = "#7fb2ff"
FLAG_COLOR = "#ffa000"
GRAIN_COLOR = "#7cd67c"
WALL_COLOR = "#00e5ff"


def unavailable() -> str | None:
    """None when the figures can be drawn, else one line saying why not (no matplotlib)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError as exc:
        return f"matplotlib is not installed ({exc}; pip install -e \".[plot]\")"
    return None


def _figure(width: float, height: float, layout: str | None = "constrained"):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout=layout)


def _png(fig) -> bytes:
    """The figure as a PNG with a 256-colour palette (a third of the RGBA size, looks alike)."""
    from PIL import Image  # a dependency of matplotlib

    rgba = io.BytesIO()
    fig.savefig(rgba, format="png", dpi=DPI)
    image = Image.open(rgba).convert("RGB").quantize(colors=256,
                                                     method=Image.Quantize.FASTOCTREE)
    buffer = io.BytesIO()
    image.save(buffer, format="png", optimize=True)
    return buffer.getvalue()


def force_network(fringe: np.ndarray | None, grains: pd.DataFrame, contacts: pd.DataFrame,
                  walls_px: dict[str, float]) -> bytes:
    """The photograph with grains, contacts, walls and the force network drawn on it.

    ``fringe``: the fringe image (fractions of full scale), or None when it is gone (the
    network is then drawn on white). Grains: circles (green, orange when flagged, with
    the flag text); solved valid contacts: a line between the two centres (to the
    contact point for a wall), width ∝ f_n; valid contacts without a force: dotted.
    """
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    if fringe is not None:
        h, w = fringe.shape
    else:
        w = float((grains["x_px"] + grains["r_px"]).max()) + 10
        h = float((grains["y_px"] + grains["r_px"]).max()) + 10
    fig = _figure(7.0, 7.0 * h / w + 0.6)
    ax = fig.add_subplot()
    if fringe is not None:
        # dimmed to 60 % so that the network stands out
        ax.imshow(fringe, cmap="gray", vmin=0, vmax=1 / PHOTO_LEVEL, interpolation="nearest")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    flagged = grains["flag"].astype(str) != ""
    circles = [Circle((x, y), r) for x, y, r in grains[["x_px", "y_px", "r_px"]].to_numpy()]
    ax.add_collection(PatchCollection(
        circles, facecolor="none", linewidths=0.6,
        edgecolor=np.where(flagged, FLAG_COLOR, GRAIN_COLOR)))
    for face, value in walls_px.items():
        line = ax.axvline if face in ("left", "right") else ax.axhline
        line(value, color=WALL_COLOR, lw=0.8, ls="--")

    centre = grains.set_index("id")[["x_px", "y_px"]]
    rows = contacts[contacts["valid"].to_numpy(dtype=bool)].drop_duplicates("contact_id")
    start = centre.loc[rows["i"]].to_numpy(float)
    end = np.where((rows["j"] == WALL).to_numpy()[:, None], rows[["x_px", "y_px"]].to_numpy(float),
                   centre.reindex(rows["j"]).to_numpy(float))
    segments = np.stack([start, end], axis=1)
    solved = rows["solved"].to_numpy(dtype=bool)
    f_n = rows["f_n"].to_numpy(dtype=float)
    f_max = float(np.nanmax(f_n[solved])) if solved.any() else 1.0
    widths = np.maximum(MAX_LINE_PT * f_n[solved] / f_max, MIN_LINE_PT)
    ax.add_collection(LineCollection(segments[solved], linewidths=widths, colors=FORCE_COLOR))
    ax.add_collection(LineCollection(segments[~solved], linewidths=UNSOLVED_LINE_PT,
                                     colors=UNSOLVED_COLOR, linestyles=":"))
    for x, y, flag in grains.loc[flagged, ["x_px", "y_px", "flag"]].itertuples(index=False):
        ax.text(x, y, str(flag).replace(",", "\n"), color=FLAG_COLOR, fontsize=5.5,
                ha="center", va="center", parse_math=False,
                bbox={"facecolor": "black", "alpha": 0.55, "pad": 0.6, "linewidth": 0})
    ax.set_xlabel(X_LABEL)
    ax.set_ylabel(Y_LABEL)
    handles = [
        Line2D([], [], color=FORCE_COLOR, lw=MAX_LINE_PT,
               label=f"f_n, width ∝ f_n (widest: {f_max:.3g} N)"),
        Line2D([], [], color=UNSOLVED_COLOR, lw=UNSOLVED_LINE_PT, ls=":",
               label="valid contact, no force"),
        Line2D([], [], color=GRAIN_COLOR, lw=0, marker="o", mfc="none", label="grain"),
        Line2D([], [], color=FLAG_COLOR, lw=0, marker="o", mfc="none",
               label="flagged grain (flag written on it)"),
        Line2D([], [], color=WALL_COLOR, lw=0.8, ls="--", label="wall face"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncols=3, fontsize=7, frameon=False)
    return _png(fig)


def fit_panel(panels: list[tuple[str, FitImages]], noise: float) -> bytes:
    """Observed, fitted and residual fringe image (rows) of a few grains (columns).

    ``panels``: (title, :class:`photoforce.api.FitImages`) per grain; ``noise``: the
    image noise σ (fraction of full scale), a floor of the residual's colour range.
    Images in fractions of full scale; the bottom row has the patch's frame px on its axes.
    """
    from matplotlib.ticker import MaxNLocator

    n = len(panels)
    fig = _figure(1.6 * n + 1.0, 4.7, layout=None)
    fig.subplots_adjust(left=0.9 / (1.6 * n + 1.0), right=1 - 0.75 / (1.6 * n + 1.0), top=0.9,
                        bottom=0.09, wspace=0.3, hspace=0.12)
    axes = fig.subplots(3, n, squeeze=False)
    limit = max([np.nanpercentile(np.abs(p.residual), 99) for _, p in panels
                 if np.isfinite(p.residual).any()] + [3 * noise, 1e-3])
    residual_image = None
    for k, (title, patch) in enumerate(panels):
        r0, r1, c0, c1 = patch.window
        extent = (c0 - 0.5, c1 - 0.5, r1 - 0.5, r0 - 0.5)
        top = float(np.nanmax(patch.observed)) if np.isfinite(patch.observed).any() else 1.0
        for row, image in enumerate((patch.observed, patch.model)):
            axes[row, k].imshow(image, cmap="gray", vmin=0, vmax=top, extent=extent,
                                interpolation="nearest")
            axes[row, k].set_xticks([])
            axes[row, k].set_yticks([])
        residual_image = axes[2, k].imshow(patch.residual, cmap="RdBu_r", vmin=-limit,
                                           vmax=limit, extent=extent, interpolation="nearest")
        axes[0, k].set_title(title, fontsize=7, parse_math=False)
        axes[2, k].xaxis.set_major_locator(MaxNLocator(3))
        axes[2, k].yaxis.set_major_locator(MaxNLocator(3))
        axes[2, k].tick_params(labelsize=6)
        axes[2, k].set_xlabel("x (px, column)", fontsize=6)
    for row, what in enumerate(("observed", "model", "residual\ny (px, row, down)")):
        axes[row, 0].set_ylabel(what, fontsize=7)
    box = axes[2, -1].get_position()
    cax = fig.add_axes((box.x1 + 0.15 / (1.6 * n + 1.0), box.y0, 0.012, box.height))
    colorbar = fig.colorbar(residual_image, cax=cax)
    colorbar.set_label("observed − model (full scale)", fontsize=6)
    colorbar.ax.tick_params(labelsize=6)
    return _png(fig)


def distributions(ratios: np.ndarray, residuals: np.ndarray | None,
                  imbalance: np.ndarray) -> bytes:
    """Histograms of f_n/⟨f_n⟩, fit residual / image noise, and the fits' force imbalance.

    ``residuals`` None (the photograph is gone, so no noise estimate): that panel says so.
    """
    fig = _figure(8.0, 2.6)
    axes = fig.subplots(1, 3)
    parts = ((ratios, "f_n / ⟨f_n⟩ (solved contacts)", "contacts"),
             (residuals, "fit residual / image noise σ", "grains"),
             (imbalance, "|Σ f| / Σ f_n of each grain's own fit", "grains"))
    for ax, (values, label, unit) in zip(axes, parts, strict=True):
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel(unit, fontsize=8)
        ax.tick_params(labelsize=7)
        if values is None or len(values) == 0:
            ax.text(0.5, 0.5, "no values" if values is not None else "no photograph:\nno noise σ",
                    transform=ax.transAxes, ha="center", va="center", fontsize=8)
            continue
        ax.hist(values, bins=min(40, max(8, len(values) // 5)), color="0.35")
        ax.axvline(float(np.median(values)), color=FORCE_COLOR, lw=1,
                   label=f"median {np.median(values):.3g}")
        ax.legend(fontsize=7, frameon=False)
    axes[0].set_yscale("log")
    return _png(fig)


def truth_scatter(compared: pd.DataFrame, load_min: float) -> bytes:
    """Fitted against true f_n, and vector error against load, of a synthetic frame.

    ``compared``: :func:`photoforce.truth.compare_forces`'s table (forces in N);
    ``load_min``: the load below which contacts are left out of the statistics (a line).
    """
    solved = compared[compared["solved"].to_numpy(dtype=bool)]
    fig = _figure(7.0, 3.0)
    left, right = fig.subplots(1, 2)
    top = float(np.nanmax(compared["f_n_true"])) * 1.05
    left.plot([0, top], [0, top], color="0.6", lw=0.8, ls=":")
    left.plot(solved["f_n_true"], solved["f_n"], ".", ms=3, color="0.2")
    left.set_xlabel("true f_n (N)", fontsize=8)
    left.set_ylabel("fitted f_n (N)", fontsize=8)
    errors = solved["error"].to_numpy(dtype=float)
    right.semilogy(solved["load"], np.maximum(errors, 1e-6), ".", ms=3, color="0.2")
    right.axvline(load_min, color=FORCE_COLOR, lw=0.8, ls="--", label=f"load {load_min}")
    right.set_xlabel("|f_true| / median true f_n", fontsize=8)
    right.set_ylabel("vector error |f − f_true| / |f_true|", fontsize=8)
    right.legend(fontsize=7, frameon=False)
    for ax in (left, right):
        ax.tick_params(labelsize=7)
    return _png(fig)


def over_frames(summary: pd.DataFrame, stage_seconds: pd.DataFrame) -> bytes:
    """Γ, τ/Γ, z, solved share, flagged grains and time per frame, against the frame.

    ``summary``: the ok rows of ``summary.csv`` (Γ in N·m); ``stage_seconds``: seconds
    per stage (columns) of the same frames (rows), stacked in the time panel.
    """
    from matplotlib.ticker import MaxNLocator

    fig = _figure(9.0, 4.6)
    axes = fig.subplots(2, 3, sharex=True).ravel()
    index = np.arange(1, len(summary) + 1)
    panels = (("gamma", "Γ = Tr Σ (N·m)"), ("tau_over_gamma", "τ / Γ"),
              ("z", "z (non-rattlers)"), ("solved_share", "solved share"),
              ("n_flagged", "flagged grains"))
    for ax, (column, label) in zip(axes, panels, strict=False):
        ax.plot(index, summary[column].to_numpy(dtype=float), "o-", ms=4, lw=1, color="0.2")
        ax.set_ylabel(label, fontsize=8)
    axes[3].set_ylim(0, 1.05)
    axes[4].set_ylim(bottom=0)
    axes[4].yaxis.set_major_locator(MaxNLocator(integer=True))
    bottom = np.zeros(len(summary))
    for stage in stage_seconds.columns:
        seconds = stage_seconds[stage].fillna(0.0).to_numpy(dtype=float)
        axes[5].bar(index, seconds, bottom=bottom, label=stage)
        bottom += seconds
    axes[5].set_ylim(0, 1.35 * max(float(bottom.max()), 1e-3))
    axes[5].set_ylabel("seconds per frame", fontsize=8)
    axes[5].legend(fontsize=6, frameon=False, ncols=3, loc="upper center")
    names = summary["frame"].astype(str).tolist()
    for ax in axes:
        ax.tick_params(labelsize=7)
        if len(names) <= 10:
            ax.set_xticks(index, names, rotation=30, ha="right", fontsize=6, parse_math=False)
    for ax in axes[3:]:
        ax.set_xlabel("frame" if len(names) <= 10 else "frame number", fontsize=8)
    return _png(fig)
