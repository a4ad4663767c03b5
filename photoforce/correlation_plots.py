"""Figures of S(q)K(γ), as in Lois et al. (2009): needs matplotlib (the extra ``plot``).

Panels draw on a given matplotlib axes, so that the command line
(:func:`write_state_figures`, ``photoforce correlate --plot``) and
``pipelines/paper_figures.py`` share them: the angle average against qD with
the isotropic prediction (:func:`radial_panel`), contours in the principal
frame (:func:`contour_panel`), the two cuts (:func:`cuts_panel`) and the
real-space correlation along both axes (:func:`real_space_panel`). D is the
small grain's diameter; x′ is the dilated principal axis (in an annular
cell's local frame: at the state's angle from the radial direction).
matplotlib is imported only when a figure is made.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.ndimage import uniform_filter

from photoforce import theory
from photoforce.correlation import StructureFactor
from photoforce.io import atomic_write_bytes


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path: Path) -> Path:
    """A figure as PNG (130 dpi), written atomically; the figure is closed."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=130, bbox_inches="tight")
    _pyplot().close(fig)
    return atomic_write_bytes(path, buffer.getvalue())


def smooth_for_display(s: np.ndarray) -> np.ndarray:
    """3×3 mean of a q grid (display only), the q = 0 hole filled from its neighbours."""
    filled = np.where(np.isfinite(s), s, np.nanmean(s))
    return uniform_filter(filled, size=3, mode="nearest")


def radial_panel(ax, radial: pd.DataFrame, *, k: float, label: str = "",
                 xi_over_d: float | None = None, marker: str = "o"):
    """S(q)K(γ) against qD (log-log) with error bars, and 1/(1 + ξ²q²) when ξ is given.

    ``radial``: :func:`photoforce.correlation.radial_average` columns (``s``,
    ``s_err``, ``qD``); ``k`` = K(γ). Returns the data's line.
    """
    err = radial["s_err"].to_numpy() * k if "s_err" in radial else None
    line = ax.errorbar(radial["qD"], radial["s"] * k, yerr=err, fmt=marker, ms=3, lw=0.8,
                       capsize=0, label=label)[0]
    if xi_over_d is not None:
        qd = np.geomspace(radial["qD"].min(), radial["qD"].max(), 100)
        ax.plot(qd, 1 / (1 + (xi_over_d * qd) ** 2), "-", color=line.get_color(), lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.axhline(1.0, color="0.6", lw=0.8, ls=":")
    ax.set_xlabel("qD  (D: small grain's diameter)")
    ax.set_ylabel("S(q) K(γ)")
    return line


def contour_panel(ax, factor: StructureFactor, values: np.ndarray, *, levels, lim: float = 2.0):
    """Filled contours of ``values`` on the factor's grid in its principal frame (|q′D| ≤ lim)."""
    qx, qy = factor.q_frame()
    d = factor.diameter
    cs = ax.contourf(qx * d, qy * d, values, levels=levels, extend="both", cmap="viridis")
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("qx′D (x′: dilated principal axis)")
    return cs


def cuts_panel(ax, cut: pd.DataFrame, *, k: float, diameter: float, model=None):
    """S·K along qx′ = 0 and qy′ = 0 with error bars; ``model(qx, qy)`` → S drawn beside.

    ``cut``: :func:`photoforce.correlation.cuts` columns; ``diameter`` D (length).
    """
    for name, marker in (("qx=0", "o"), ("qy=0", "s")):
        part = cut[cut["cut"] == name]
        err = part["s_err"].to_numpy() * k if "s_err" in part else None
        line = ax.errorbar(part["qD"], part["s"] * k, yerr=err, fmt=marker, ms=3, lw=0.8,
                           label=f"data, {name}′")[0]
        if model is not None and len(part):
            q = np.linspace(part["q"].min(), part["q"].max(), 100)
            along = (0 * q, q) if name == "qx=0" else (q, 0 * q)
            ax.plot(q * diameter, model(*along) * k, "-",
                    color=line.get_color(), lw=1, label=f"theory, {name}′")
    ax.set_xlabel("qD  (cut width: one grid line)")
    ax.set_ylabel("S(q) K(γ)")
    ax.legend(fontsize=8)


def real_space_panel(ax, table: pd.DataFrame, *, names=("dilated", "compressed")):
    """⟨δΓ(r)δΓ(0)⟩/⟨δΓ²⟩ against r/D along x′ and y′."""
    for axis, marker, kind in (("x'", "o-", names[0]), ("y'", "s-", names[1])):
        part = table[table["axis"] == axis]
        ax.plot(part["rD"], part["c"], marker, ms=3, lw=0.8, label=f"along {axis} ({kind})")
    ax.axhline(0, color="0.6", lw=0.8)
    ax.set_xlabel("r/D  (strip width D, bins D/2)")
    ax.set_ylabel("⟨δΓ(r)δΓ(0)⟩ / ⟨δΓ²⟩")
    ax.legend(fontsize=8)


def write_state_figures(folder: str | Path, result) -> list[Path]:
    """The four figures of one :class:`photoforce.states.StateResult` as PNGs in ``folder``.

    ``sk_radial.png`` (with the isotropic fit at K(γ) when it succeeded),
    ``sk_contours.png``, ``sk_cuts.png`` (with the pure-shear prediction at the
    state's γ, τ and fitted ξ) and ``real_space.png``.
    """
    plt = _pyplot()
    folder, n, k = Path(folder), result.numbers, result.k
    fit = n["isotropic_fit_at_K_gamma"]
    xi = fit["xi"] if fit.get("status") == "ok" else None
    title = (f"state {result.name}: {n['frames']} frame(s), {n['region']['kind']}, "
             f"{n['axes']} axes, c = {n['c']:g}")
    paths = []

    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    radial_panel(ax, result.tables["radial"], k=k, label="data",
                 xi_over_d=None if xi is None else xi / n["D"])
    ax.axvspan(n["fit_q_range_qD"][0], n["fit_q_range_qD"][1], color="0.9", zorder=0)
    fit_text = (f"ξ/D = {xi / n['D']:.2f} ± {fit['xi_err'] / n['D']:.2f}" if xi is not None
                else f"fit: {fit.get('message') or fit.get('status')}")
    ax.set_title(f"{title}\n{fit_text} (shaded: fitted q range)", fontsize=8)
    paths.append(save(fig, folder / "sk_radial.png"))

    factor = result.factor
    values = smooth_for_display(factor.s) * k
    qx, qy = factor.q_frame()
    inside = (np.abs(qx * factor.diameter) <= 2) & (np.abs(qy * factor.diameter) <= 2)
    lo, hi = np.nanpercentile(values[inside], [2, 98])
    fig, ax = plt.subplots(figsize=(5, 4.4))
    cs = contour_panel(ax, factor, values, levels=np.linspace(lo, hi, 17))
    ax.set_ylabel("qy′D (y′: compressed axis)")
    fig.colorbar(cs, ax=ax, label="S(q)K(γ) (3×3 smoothed)", shrink=0.85)
    ax.set_title(f"{title}\nx′ at {np.degrees(factor.angle):.1f}° from "
                 f"{n['principal_angle_from']}", fontsize=8)
    paths.append(save(fig, folder / "sk_contours.png"))

    gamma, tau = 1.0, n["tau_over_gamma"]

    def model(qx_, qy_):
        return theory.s_pure_shear(qx_, qy_, k=k, gamma=gamma, tau=tau, xi=xi)

    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    cuts_panel(ax, result.tables["cuts"], k=k, diameter=n["D"],
               model=None if xi is None else model)
    ratio = n["small_q_cut_ratio"]
    measured = (f"{ratio['ratio']:.2f} ± {ratio.get('ratio_err', np.nan):.2f}"
                if "ratio" in ratio else ratio.get("message", "not measured"))
    ax.set_title(f"{title}\nsmall-q S(qy′=0)/S(qx′=0): {measured}; "
                 f"((γ+τ)/(γ−τ))² = {ratio['theory']:.3f}", fontsize=8)
    paths.append(save(fig, folder / "sk_cuts.png"))

    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    real_space_panel(ax, result.tables["real_space"])
    ax.set_title(title, fontsize=8)
    paths.append(save(fig, folder / "real_space.png"))
    return paths
