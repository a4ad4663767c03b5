"""The solver's output tables: grain and contact rows from the fits and the network."""

from __future__ import annotations

import numpy as np
import pandas as pd

from photoforce.config import Scene
from photoforce.quality import pair_sides
from photoforce.solve.job import FrameModel
from photoforce.solve.network import reconcile
from photoforce.solve.result import GrainFit
from photoforce.tables import WALL, force_vectors

MIN_TWO_SIDED = 5  # contacts fitted from both sides needed to measure the errors' scale
CHI2_MEDIAN = {1: 0.454936, 2: 2.0 * np.log(2.0)}  # median of χ² with 1 and 2 degrees of freedom
OUTLIER_SIGMAS = 3.0  # two sides this many scaled errors apart: the force's error is half the gap


def frame_tables(fits: list[GrainFit], grains: pd.DataFrame, contacts: pd.DataFrame,
                 rows: list[np.ndarray], scene: Scene,
                 model: FrameModel) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Assemble the output grain and contact tables from the fits.

    Parameters
    ----------
    fits : list of GrainFit
        One per grain, in the order of ``grains``.
    grains : pandas.DataFrame
        The grains as output (radii with the frame's offset).
    contacts : pandas.DataFrame
        Directed contact rows, index 0…n−1.
    rows : list of numpy.ndarray
        Each grain's rows of ``contacts`` (positions).
    scene : Scene
        Friction (reconciliation).
    model : FrameModel
        The frame's calibrated model: its terms go into every grain row (and the
        grain table's ``attrs["photometry"]``). Fits that kept their model patch put
        it in ``attrs["model_patches"]``: {grain id: ((r0, r1, c0, c1), patch)}.

    Returns
    -------
    grains_out, contacts_out : pandas.DataFrame
        With the columns :func:`photoforce.solve.solve_frame` documents; contact
        forces reconciled over the network (:func:`photoforce.solve.network.reconcile`),
        their standard errors times the frame's :func:`error_scale` (column
        ``error_scale`` of the grains; NaN: not measured, errors as the fits give them),
        and at least half the two sides' disagreement (:func:`_disagreement_floor`).
    """
    f_n, f_t, e_n, e_t, sides = reconcile(fits, rows, contacts, scene.frictionless,
                                          scene.friction)
    scale = error_scale(fits, rows, contacts, scene.frictionless)
    factor = 1.0 if np.isnan(scale) else scale
    c = contacts.copy()
    c["f_n"], c["f_t"], c["sides"] = f_n, f_t, sides
    floor_n, floor_t = _disagreement_floor(_solved_sides(fits, rows, contacts), factor,
                                           c["contact_id"])
    c["f_n_err"] = np.maximum(e_n * factor, floor_n)  # NaN (no side solved) stays NaN
    c["f_t_err"] = e_t * factor if scene.frictionless else np.maximum(e_t * factor, floor_t)
    own_n, own_t = np.full(len(c), np.nan), np.full(len(c), np.nan)  # each grain's own fit
    for fit, rr in zip(fits, rows, strict=True):
        if fit.theta is not None:
            own_n[rr], own_t[rr] = fit.f_n, fit.f_t
    c["f_n_fit"], c["f_t_fit"] = own_n, own_t
    c["solved"] = np.isfinite(c["f_n"].to_numpy())
    c["flag"] = _contact_flags(c, dict(zip(grains["id"], (f.flag for f in fits), strict=True)))

    g = grains.copy()
    g["solved"] = [f.solved for f in fits]
    g["flag"] = [f.flag for f in fits]
    g["residual"] = [f.residual for f in fits]
    g["converged"] = [f.converged for f in fits]
    g["cond"] = [f.cond for f in fits]
    g["n_contacts"] = [len(r) for r in rows]
    g["n_pixels"] = [f.n_pixels for f in fits]
    g["binning"] = [f.binning for f in fits]
    g["misfit"] = [f.misfit for f in fits]
    g["i0"] = [f.gain for f in fits]
    g["background"] = [f.background for f in fits]
    g["gain_x"] = [f.gain_x for f in fits]
    g["gain_y"] = [f.gain_y for f in fits]
    g["residual_fringes"] = [f.residual_fringes for f in fits]
    g["error_scale"] = scale
    ph = model.photometry
    g["model_terms"] = ",".join(ph.terms)
    # the response exponent is not "gamma": that column is Γ_i = Tr Σ_i (photoforce.stress)
    g["response_gamma"], g["bandwidth"], g["leak"] = ph.gamma, ph.bandwidth, ph.leak
    g["blur_px"], g["contact_width_px"] = ph.blur(scene), ph.contact_px
    g.attrs["photometry"] = {"terms": list(ph.terms), "gamma": ph.gamma,
                             "bandwidth": ph.bandwidth, "leak": ph.leak,
                             "blur_px": ph.blur(scene), "contact_width_px": ph.contact_px,
                             "illumination": ph.illumination, "residual": ph.residual}
    patches = {int(gid): (f.window, f.model) for gid, f in zip(g["id"], fits, strict=True)
               if f.model is not None}
    if patches:
        g.attrs["model_patches"] = patches
    net = np.full(len(g), np.nan)
    vectors, reconciled_n = force_vectors(c), c["f_n"].to_numpy()
    for k, rr in enumerate(rows):
        total = reconciled_n[rr].sum()
        if fits[k].solved and total > 0:
            net[k] = np.hypot(*vectors[rr].sum(axis=0)) / total
    g["net_force"] = net
    return g, c


def solved_own_fits(fits: list[GrainFit], rows: list[np.ndarray], n_rows: int) -> np.ndarray:
    """(n_rows, 4): per directed contact row, its solved grain's own (f_n, f_t, σ_n, σ_t)
    (N); NaN where the grain is not solved."""
    own = np.full((n_rows, 4), np.nan)
    for fit, rr in zip(fits, rows, strict=True):
        if fit.solved:
            own[rr] = np.column_stack((fit.f_n, fit.f_t, fit.f_n_err, fit.f_t_err))
    return own


def _solved_sides(fits: list[GrainFit], rows: list[np.ndarray],
                  contacts: pd.DataFrame) -> pd.DataFrame:
    """The contacts whose two grains are both solved: one row per contact (``contact_id``,
    ``i``, ``j``) with each side's fit (``n``, ``t``: f_n, f_t in N; ``sn``, ``st``: their
    standard errors), suffixes ``_i`` and ``_j`` (:func:`photoforce.quality.pair_sides`)."""
    own = solved_own_fits(fits, rows, len(contacts))
    columns = ["n", "t", "sn", "st"]
    return pair_sides(contacts[["contact_id", "i", "j"]].assign(
        **{k: own[:, c] for c, k in enumerate(columns)}), columns)


def _disagreement_floor(both: pd.DataFrame, scale: float,
                        contact_ids) -> tuple[np.ndarray, np.ndarray]:
    """Per directed row of ``contact_ids``: the least error (N) of the reconciled f_n and
    f_t, half the two sides' disagreement where it lies beyond :data:`OUTLIER_SIGMAS` of
    their errors times the frame's ``scale`` (:func:`error_scale`), else 0 (and where the
    contact was not fitted from both sides).

    Two fits of one force that differ by Δ leave it uncertain by about Δ/2 whatever their
    own errors say: where the two sides disagree far beyond them (a wrong branch on one
    side that the two-sided test could not blame, :mod:`photoforce.solve.agreement`), the
    reconciled error says so. Within them the scaled errors are honest already (the scale
    is measured on these disagreements), and a floor there would overstate them."""
    def floor(a, b, sa, sb):
        gap = np.abs(both[a] - both[b]).to_numpy(float)
        spread = scale * np.hypot(both[sa], both[sb]).to_numpy(float)
        return np.where(gap > OUTLIER_SIGMAS * spread, 0.5 * gap, 0.0)  # NaN: a side unsolved

    half_n = dict(zip(both["contact_id"], floor("n_i", "n_j", "sn_i", "sn_j"), strict=True))
    half_t = dict(zip(both["contact_id"], floor("t_i", "t_j", "st_i", "st_j"), strict=True))
    ids = np.asarray(contact_ids)
    return (np.array([half_n.get(k, 0.0) for k in ids], dtype=float),
            np.array([half_t.get(k, 0.0) for k in ids], dtype=float))


def error_scale(fits: list[GrainFit], rows: list[np.ndarray], contacts: pd.DataFrame,
                frictionless: bool) -> float:
    """How much larger the forces' errors are than the fits' standard errors say, measured
    on the frame's contacts fitted from both sides (NaN with fewer than
    :data:`MIN_TWO_SIDED`; never below 1).

    A fit's standard errors count the pixel noise alone; the model's own error (sampling,
    radius, blur, unmodelled light) moves a grain's forces as well, but differently in
    the two grains of a contact. The two own fits of contact ij then differ by
    Δ = (Δf_n, Δf_t) with Δf ~ N(0, s²(σ_i² + σ_j²)) per component, and
    s² = median(Σ Δf² / (σ_i² + σ_j²)) / median(χ²_d), d = 1 (frictionless) or 2.
    On the 40-disk frames of ``pipelines/bench_robust.py`` (independent renderer) s = 2.4
    at 1.5 fringes and 18 at 8 fringes, where the median |f − f_true| / σ was 2.2 and 18
    (0.91 and 0.99 after scaling; 1.18 for honest errors). An error common to both
    grains (a frame-wide scale) is not measured this way.
    """
    both = _solved_sides(fits, rows, contacts)
    q = (both["n_i"] - both["n_j"]) ** 2 / (both["sn_i"] ** 2 + both["sn_j"] ** 2)
    if not frictionless:
        q = q + (both["t_i"] - both["t_j"]) ** 2 / (both["st_i"] ** 2 + both["st_j"] ** 2)
    q = q.to_numpy(float)
    q = q[np.isfinite(q)]
    if len(q) < MIN_TWO_SIDED:
        return float("nan")
    return float(max(1.0, np.sqrt(np.median(q) / CHI2_MEDIAN[1 if frictionless else 2])))


def _contact_flags(contacts: pd.DataFrame, flag_of: dict) -> list[str]:
    """Per contact row: "" when solved, else why not (each side's grain flag, or the wall)."""
    why = []
    for i, j, wall, ok in contacts[["i", "j", "wall", "solved"]].itertuples(index=False):
        if ok:
            why.append("")
            continue
        parts = [f"grain {i}: {flag_of.get(i) or 'unsolved'}"]
        if j != WALL:
            parts.append(f"grain {j}: {flag_of.get(j) or 'unsolved'}")
        else:
            parts.append(f"{wall} wall: seen from one side")
        why.append("; ".join(parts))
    return why
