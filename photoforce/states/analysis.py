"""The correlation analysis of a state: S(q)K(γ), its error bars, cuts, C(r) and fits.

:func:`correlate_prepared` analyses one state's frames (after
:func:`~photoforce.states.qc.frame_qc`), in named steps: the state's region and
setup (:mod:`photoforce.states.spectra`), each frame's S(q) averaged in the
principal frame of Σ, z and K(γ), the binned tables with their error bars, the
theory fits and the numbers of ``correlation.json``. :func:`correlate_state` and
:func:`correlate_frames` add the QC, selection and grouping of frames.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from photoforce import correlation as co
from photoforce import stress, theory
from photoforce import windows as wi
from photoforce.errors import InputError
from photoforce.states import spectra as sp
from photoforce.states.qc import PreparedFrame, prepare_frames
from photoforce.states.select import frame_numbers, group_states, select_frames

MIN_MODES = 5.0  # a bin's own spread is an error bar only with this many independent modes


@dataclasses.dataclass
class StateResult:
    """One state's correlations: the frame-averaged ``factor`` (S in the analysis
    frame), ``k`` = K(γ), ``region``, ``tables`` (``radial``, ``cuts``,
    ``real_space``, ``frames``) and ``numbers`` (everything correlation.json holds).
    """

    name: str
    factor: co.StructureFactor
    k: float
    region: wi.Region
    tables: dict
    numbers: dict


def _pooled_region(frames: list[PreparedFrame], kind: str) -> wi.Region:
    """The region of ``kind`` that the grains of every frame fill.

    See :func:`~photoforce.windows.fit_region`.
    """
    pooled = pd.concat([f.grains[["x", "y", "r"]] for f in frames], ignore_index=True)
    return wi.fit_region(pooled["x"], pooled["y"], pooled["r"], kind=kind)


def _resampled_means(per_frame: np.ndarray, resamples: int, rng) -> np.ndarray | None:
    """Frame means (resamples, …) over bootstrap resamples of the frames (axis 0).

    None with fewer than 3 frames or 2 resamples: no spread to speak of.
    """
    if len(per_frame) < 3 or resamples < 2:
        return None
    pick = rng.integers(0, len(per_frame), (resamples, len(per_frame)))
    return per_frame[pick].mean(axis=1)


def _errors(table: pd.DataFrame, per_frame: list[pd.DataFrame], k: float, resamples, rng):
    """Add ``s_err_frames``, ``s_err_modes``, the combined ``s_err`` and S·K columns.

    ``s_err_frames``: the standard deviation of the frame mean over bootstrap
    resamples of the frames (NaN without a spread, see :func:`_resampled_means`).
    """
    stack = np.array([p["s"].to_numpy() for p in per_frame])
    means = _resampled_means(stack, resamples, rng)
    table = table.rename(columns={"s_err": "s_err_modes"})
    table["s_err_modes"] = table["s_err_modes"].where(table["n_modes"] >= MIN_MODES)
    table["s_err_frames"] = (np.full(stack.shape[1:], np.nan) if means is None
                             else means.std(axis=0, ddof=1))
    table["s_err"] = table["s_err_frames"].fillna(table["s_err_modes"])
    table["sk"], table["sk_err"] = table["s"] * k, table["s_err"] * k
    return table


def _fit(function, *args, **kwargs) -> dict:
    """A theory fit, or its failure as a status (too few points in the range)."""
    try:
        return function(*args, **kwargs)
    except ValueError as exc:
        return {"status": "failed", "message": str(exc)}


def _shear(tensor: np.ndarray) -> tuple[float, float]:
    """(γ, τ) = (σ₁ + σ₂, σ₁ − σ₂) of a mean stress tensor, σ₁ ≥ σ₂ its eigenvalues."""
    s1, s2 = np.linalg.eigvalsh(tensor)[::-1]
    return float(s1 + s2), float(s1 - s2)


def _contact_number(frames: list[PreparedFrame], residuals: list[pd.DataFrame],
                    friction: float) -> float:
    """z of the analysed grains: the mean contact number of non-rattlers, w²-weighted like S.

    ``residuals``: each frame's analysed grains (``id``, taper ``w``), from
    :func:`~photoforce.states.spectra.frame_analysis`; rattlers have fewer than 3
    contacts (μ = 0) or 2.
    """
    z_all, weights = [], []
    for f, residual in zip(frames, residuals, strict=True):
        table = stress.contact_numbers(f.grains, f.contacts[np.isfinite(f.contacts["f_n"])],
                                       min_contacts=3 if friction == 0 else 2)
        table = table.set_index("id").loc[residual["id"]]
        keep = ~table["rattler"].to_numpy()
        z_all.append(table["z"].to_numpy()[keep])
        weights.append(residual["w"].to_numpy()[keep] ** 2)
    return float(np.average(np.concatenate(z_all), weights=np.concatenate(weights)))


def _k_numbers(frames: list[PreparedFrame], analysed: list[tuple], factor: co.StructureFactor,
               tensor: np.ndarray, *, friction: float, c: float, geometry: str) -> dict:
    """The state's z, γ, τ/γ, K(γ) and principal angle, as ``correlation.json`` holds them."""
    z = _contact_number(frames, [a[2] for a in analysed], friction)
    z_iso = co.z_iso(friction)
    gamma_t, tau_t = _shear(tensor)
    return {
        "c": c, "z": z,
        "z_definition": "mean contact number of non-rattlers, w²-weighted like S",
        "z_iso": z_iso, "gamma_per_grain": factor.gamma,
        "gamma_definition": "w²-weighted mean of Γ_i, the weights of S's normalisation",
        "tau_over_gamma": tau_t / gamma_t,
        "K": float(co.k_factor(factor.gamma, z=z, z_iso=z_iso, c=c)),
        "principal_angle_rad": factor.angle,
        "principal_angle_from": "radial direction" if geometry == "polar" else "+x",
    }


def _binned(factor: co.StructureFactor, per_frame: list[co.StructureFactor], k: float,
            resamples: int, rng) -> tuple[pd.DataFrame, pd.DataFrame, np.ndarray | None]:
    """The radial average and the cuts of S with their error bars (:func:`_errors`).

    Returns
    -------
    radial, cuts : pandas.DataFrame
        The tables, in bins of the grid's step.
    cut_means : numpy.ndarray or None
        The cuts' S over bootstrap resamples of the frames (:func:`_resampled_means`),
        for the small-q cut ratio's error.
    """
    bin_width = co.grid_step(factor)
    radial = _errors(co.radial_average(factor, bin_width=bin_width),
                     [co.radial_average(p, bin_width=bin_width) for p in per_frame], k,
                     resamples, rng)
    cut_frames = [co.cuts(p) for p in per_frame]
    cut = _errors(co.cuts(factor), cut_frames, k, resamples, rng)
    cut_means = _resampled_means(np.array([p["s"].to_numpy() for p in cut_frames]), resamples,
                                 rng)
    return radial, cut, cut_means


def _fits(factor: co.StructureFactor, tensor: np.ndarray, cut: pd.DataFrame,
          cut_means: np.ndarray | None, *, k: float, diameter: float, fit_qd: float) -> dict:
    """The theory fits of ``correlation.json``: their q range, the isotropic form at K(γ)
    and free, and the small-q cut ratio against theory (over ≥ 3 trusted bins)."""
    qx, qy = factor.q_frame()
    q = np.hypot(qx, qy)
    trusted = factor.trusted()
    q_range = (factor.q_trust, fit_qd / diameter)
    nu = factor.modes_per_point()
    q_small = max(1.0 / diameter, factor.q_trust + 3.5 * co.grid_step(factor))  # >= 3 bins
    ratio = _fit(theory.small_q_cut_ratio, cut, q_max=q_small, resampled=cut_means)
    gamma_t, tau_t = _shear(tensor)
    return {
        "fit_q_range_qD": [q_range[0] * diameter, fit_qd],
        "isotropic_fit_at_K_gamma": _fit(theory.fit_isotropic, q[trusted], factor.s[trusted],
                                         k=k, q_range=q_range, modes_per_point=nu),
        "isotropic_fit_free": _fit(theory.fit_isotropic, q[trusted], factor.s[trusted],
                                   q_range=q_range, modes_per_point=nu),
        "small_q_cut_ratio": {**ratio, "q_max_D": q_small * diameter,
                              "theory": theory.cut_ratio(gamma_t, tau_t),
                              "theory_linear": theory.cut_ratio_linear(gamma_t, tau_t)},
    }


def _describe(name: str, frames: list[PreparedFrame], analysed: list[tuple], region: wi.Region,
              setup: dict, factor: co.StructureFactor) -> dict:
    """What was analysed, as ``correlation.json`` opens: frames, region, axes, D, taper, q."""
    diameter = setup["diameter"]
    return {
        "state": name, "frames": len(frames), "frame_labels": [f.label for f in frames],
        "grains_per_frame": float(np.mean([len(a[2]) for a in analysed])),
        "region": region.describe(), "geometry": setup["geometry"],
        "axes": ("local (radial, azimuthal)" if setup["geometry"] == "polar"
                 else "image (x, y)"),
        "profile": setup["profile"], "D": diameter,
        "D_definition": "small grain's diameter (correlation.small_diameter)",
        "taper_width": setup["taper_width"], "taper_width_D": setup["taper_width"] / diameter,
        "q_trust": factor.q_trust, "qD_trust": factor.q_trust * diameter,
        "mode_fraction": factor.mode_fraction,
    }


def _frame_rows(frames: list[PreparedFrame], analysed: list[tuple]) -> pd.DataFrame:
    """Per frame: grains used, γ, τ/γ and principal angle (degrees) in the analysis axes."""
    return pd.DataFrame([
        {"frame": f.label, "number": f.number, "grains_used": len(a[2]),
         "gamma_per_grain": a[0].gamma,
         "tau_over_gamma": float(np.ptp(np.linalg.eigvalsh(a[1])) / np.trace(a[1])),
         "principal_angle_deg": float(np.degrees(co.principal_angle(a[1])))}
        for f, a in zip(frames, analysed, strict=True)])


def correlate_prepared(frames: list[PreparedFrame], *, friction: float, name: str = "all",
                       c: float = co.C_DEFAULT, region: wi.Region | None = None,
                       region_kind: str = "auto", geometry: str = "auto",
                       taper: float | None = None, profile: str = "auto", fit_qd: float = 2.0,
                       bootstrap: int = 200, boundary_imbalance: float = 0.2,
                       seed: int = 0) -> StateResult:
    """S(q)K(γ) of one state: frames that passed :func:`frame_qc`.

    Parameters
    ----------
    frames
        The state's frames (:class:`PreparedFrame`).
    friction
        μ: z_iso = 4 (μ = 0) or 3, and the rattler rule (3 or 2 contacts).
    name
        The state's name in outputs.
    c
        c of K(γ) = (z_iso/2 + c (z − z_iso)²)/γ² (default 2.8, the paper's).
    region
        The analysed region (length units of the tables); default: fitted to every
        grain of the state, of ``region_kind`` (:func:`~photoforce.windows.fit_region`).
    geometry
        "polar" (an annulus: S in angular sectors, each in its local radial and
        azimuthal axes), "cartesian" (image axes) or "auto" (polar for an annulus).
    taper
        The taper's width in small-grain diameters D (default min(3, width/(4 D))).
    profile
        "radial" (remove a fitted Γ(ρ) first; annulus only), "none" or "auto"
        (radial for polar).
    fit_qd
        Theory fits use q_trust < q < fit_qd/D.
    bootstrap
        Resamples of the frames for the error bars (seeded by ``seed``).
    boundary_imbalance
        Grains within a diameter of the boundary whose net force exceeds this share
        of Σ|f_n| (a missing wall contact) are left out.
    seed
        Seed of the bootstrap.

    Returns
    -------
    StateResult
        ``tables``: ``radial`` and ``cuts`` (q in 1/length, qD, S in (N·m)², its
        errors ``s_err_frames``, ``s_err_modes``, ``s_err``, ``n_modes``, S·K ``sk``,
        ``sk_err``), ``real_space`` (C against r/D along x′, y′) and ``frames`` (per
        frame: grains used, γ, τ/γ and principal angle in the analysis axes);
        ``numbers``: everything ``correlation.json`` holds (region, D, c, z, γ, τ/γ,
        K, fits with their q range, errors and status, the small-q cut ratio).
    """
    if not frames:
        raise InputError(f"state {name}: no frames left to correlate")
    diameter = co.small_diameter(np.concatenate([f.grains["r"].to_numpy(dtype=float)
                                                 for f in frames]))
    region = _pooled_region(frames, region_kind) if region is None else region
    setup = sp.analysis_setup(region, diameter, geometry=geometry, profile=profile, taper=taper,
                              boundary_imbalance=boundary_imbalance)
    analysed = [sp.frame_analysis(f, region, setup) for f in frames]
    tensor = np.mean([a[1] for a in analysed], axis=0)
    factor = co.to_principal(co.average_frames([a[0] for a in analysed]), tensor)
    per_frame = [dataclasses.replace(a[0], angle=factor.angle) for a in analysed]
    kgamma = _k_numbers(frames, analysed, factor, tensor, friction=friction, c=c,
                        geometry=setup["geometry"])
    radial, cut, cut_means = _binned(factor, per_frame, kgamma["K"], bootstrap,
                                     np.random.default_rng(seed))
    numbers = {
        **_describe(name, frames, analysed, region, setup, factor), **kgamma,
        **_fits(factor, tensor, cut, cut_means, k=kgamma["K"], diameter=diameter, fit_qd=fit_qd),
        "error_bars": (f"s_err: bootstrap over the state's frames ({bootstrap} resamples) "
                       f"when it has >= 3, else the spread over a bin's modes where it "
                       f"holds >= {MIN_MODES:g} independent ones (n_modes), else NaN"),
    }
    real = co.real_space_correlation(
        [a[2] for a in analysed], value="dgamma", region=region, angle=factor.angle,
        centre=region.centre if setup["geometry"] == "polar" else None)
    tables = {"radial": radial, "cuts": cut, "real_space": real,
              "frames": _frame_rows(frames, analysed)}
    return StateResult(name, factor, kgamma["K"], region, tables, numbers)


def correlate_state(frames: list[tuple[pd.DataFrame, pd.DataFrame]], *, friction: float,
                    c: float = co.C_DEFAULT, **options) -> StateResult:
    """S(q)K(γ) of the frames of one state, each a (grains, contacts) pair with forces.

    Frames are numbered 1, 2, … and checked by :func:`frame_qc` (defaults); those
    that fail are left out (named in ``numbers["excluded_frames"]``). ``options`` go
    to :func:`correlate_prepared`.
    """
    n = range(1, len(frames) + 1)
    prepared = prepare_frames(frames, [str(k) for k in n], n, friction=friction)
    good = [f for f in prepared if f.ok]
    if not good:
        raise InputError("correlate: every frame failed QC: " + "; ".join(
            f"frame {f.label}: {f.qc['reason']}" for f in prepared))
    result = correlate_prepared(good, friction=friction, c=c, **options)
    result.numbers["excluded_frames"] = [{"frame": f.label, "reason": f.qc["reason"]}
                                         for f in prepared if not f.ok]
    return result


def correlate_frames(frames, labels, numbers=None, *, friction: float,
                     select: str | None = None, states: str = "all", qc: dict | None = None,
                     **options) -> tuple[list[StateResult], pd.DataFrame]:
    """QC, selection and grouping of frames, then one :func:`correlate_prepared` per state.

    Parameters
    ----------
    frames
        (grains, contacts) pairs with forces (m, N).
    labels, numbers
        The frames' names, and their numbers (default :func:`frame_numbers`).
    friction
        μ (see :func:`frame_qc`, :func:`correlate_prepared`).
    select
        Frame numbers to use (:func:`select_frames`; None: all).
    states
        How to group them (:func:`group_states`).
    qc
        Keywords of :func:`frame_qc`.
    **options
        Keywords of :func:`correlate_prepared`; without ``region`` one is fitted to
        the grains of every frame used (``region_kind``) and shared by the states.

    Returns
    -------
    results : list of StateResult
        One per state, each with ``numbers["excluded_frames"]``.
    frames : pandas.DataFrame
        Every frame's QC row with its ``state`` and ``status`` (``used``,
        ``excluded`` with the ``reason``, or ``not selected``).
    """
    numbers = frame_numbers(labels) if numbers is None else numbers
    prepared = prepare_frames(frames, labels, numbers, friction=friction, **(qc or {}))
    chosen = select_frames(prepared, select)
    good = [f for f in chosen if f.ok]
    groups = group_states(good, states)
    if good and options.get("region") is None:  # one cell: one region for every state
        options["region"] = _pooled_region(good, options.pop("region_kind", "auto"))
    results = [correlate_prepared(g, friction=friction, name=name, **options)
               for name, g in groups if g]
    state_of = {f.label: name for name, g in groups for f in g}
    chosen_ids = {id(f) for f in chosen}
    rows = []
    for f in prepared:
        status = ("not selected" if id(f) not in chosen_ids else "used" if f.label in state_of
                  else "excluded")
        rows.append({**f.qc, "status": status, "state": state_of.get(f.label, "")})
    table = pd.DataFrame(rows)
    excluded = [{"frame": r["frame"], "reason": r["reason"]} for r in rows
                if r["status"] == "excluded"]
    for r in results:
        r.numbers["excluded_frames"] = excluded
    return results, table
