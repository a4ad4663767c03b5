"""States of an experiment and their pressure correlations S(q)K(γ) (DESIGN.md §5).

A *state* is a set of frames analysed together: one S(q)K(γ), its cuts, C(r)
and theory fits. From solved-force tables, one (grains, contacts) pair a frame:

1. :func:`frame_qc` checks a frame's input and measures its grains' stress:
   rows with f_n ≤ 0, Coulomb violations |f_t| > μ f_n and grains whose net
   contact force is an outlier (|Σf| / Σ|f_n| above ``max_imbalance``) are
   counted, and excluded on request (``exclude``: any of ``"nonpositive"``,
   ``"coulomb"``, ``"imbalance"`` leaves out the grains so flagged). A frame whose total
   Γ is ≤ 0, that has too few measured grains, or whose share of flagged grains
   exceeds ``max_flagged`` is excluded, with the reason.
2. :func:`select_frames` keeps frames by number (``"1:10,15"``, inclusive);
   :func:`group_states` groups them: ``"all"``, ``"step"`` / ``"step:K"`` (each
   strain step, or K consecutive ones) or ``"gamma:N"`` (N bins of equal count
   on the frames' γ).
3. :func:`correlate_prepared` analyses a state inside the region its grains
   fill (:func:`photoforce.windows.fit_region`, or one given), with the taper
   built from that region's boundary and γ, z weighted like S. Geometry
   ``"polar"`` (the default for an annulus) computes S(q) in angular sectors,
   each in its local (radial, azimuthal) frame, removes a radial Γ profile
   first, and takes the principal frame of Σ in those local axes; ``"cartesian"``
   (biax, disk, mask) uses the image axes and the state's Σ. Grains within a
   diameter of the boundary whose net force is an outlier (their wall forces
   are unknown: net force above 0.2 of Σ|f_n|) are left out. Error bars:
   bootstrap over the state's frames and, where a bin holds enough independent
   modes, the spread over its modes. Fits:
   over a stated q range (default q_trust < q < 2/D, below the structure peak),
   with uncertainties and a status that says when a parameter ran into a bound.
4. :func:`write_results` writes every state (CSV, JSON, optional figures).

Units as the input tables (SI: m, N, N·m); D is the small grain's diameter;
angles in rad from +x towards +y (image frame, y down).
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pandas as pd

from photoforce import correlation as co
from photoforce import io, stress, theory
from photoforce import windows as wi
from photoforce.errors import InputError
from photoforce.tables import force_vectors

QC_KINDS = ("nonpositive", "coulomb", "imbalance")
MIN_MODES = 5.0  # a bin's own spread is an error bar only with this many independent modes


@dataclasses.dataclass
class PreparedFrame:
    """One frame after :func:`frame_qc`.

    ``grains``: every grain (positions: the region the packing fills);
    ``table``: the measured grains, :func:`photoforce.stress.grain_stress` columns
    plus ``imbalance``, ``flags`` and ``excluded``; ``contacts``: its contact rows;
    ``qc``: the frame's row of the QC table (``status`` "ok" or "excluded").
    """

    label: str
    number: int
    grains: pd.DataFrame
    table: pd.DataFrame
    contacts: pd.DataFrame
    qc: dict

    @property
    def ok(self) -> bool:
        """True when the frame passed QC."""
        return self.qc["status"] == "ok"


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


def frame_qc(grains: pd.DataFrame, contacts: pd.DataFrame, *, friction: float,
             label: str = "", number: int = 0, max_imbalance: float = 0.5,
             exclude: tuple[str, ...] = (), max_flagged: float = 0.25,
             min_grains: int = 10) -> PreparedFrame:
    """QC and measured stress of one frame (see the module docstring for the rules).

    Parameters
    ----------
    grains, contacts
        One frame's grain and contact tables (:mod:`photoforce.tables`; m, N).
    friction
        μ; a row with |f_t| > μ f_n violates Coulomb's bound (μ = 0: any f_t ≠ 0).
    label, number
        The frame's name and number (for selection and messages).
    max_imbalance
        A grain whose |Σ f| / Σ |f_n| exceeds this is a net-force outlier.
    exclude
        QC kinds (a subset of :data:`QC_KINDS`) whose grains are left out.
    max_flagged
        The frame fails QC when a larger share of its measured grains is flagged.
    min_grains
        The frame is excluded with fewer measured grains kept.

    Returns
    -------
    PreparedFrame
        Its ``qc`` row counts ``n_fn_nonpositive`` and ``n_coulomb`` rows (and the
        largest |f_t|/f_n), ``n_imbalanced`` grains, ``n_flagged``/``n_excluded``
        measured grains, the frame's ``gamma_total`` (N·m, Σ Γ_i over the measured
        grains), ``status`` and ``reason``.
    """
    unknown = sorted(set(exclude) - set(QC_KINDS))
    if unknown:
        raise InputError(f"exclude: unknown QC kind(s) {unknown}; choose from {QC_KINDS}")
    f_n = contacts["f_n"].to_numpy(dtype=float)
    f_t = contacts["f_t"].to_numpy(dtype=float)
    finite = np.isfinite(f_n) & np.isfinite(f_t)
    nonpositive = finite & (f_n <= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(finite & (f_n > 0), np.abs(f_t) / f_n, 0.0)
    coulomb = finite & (f_n > 0) & (np.abs(f_t) > friction * f_n * (1 + 1e-9) + 1e-12 * f_n)
    counts = {"n_rows": len(f_n), "n_fn_nonpositive": int(nonpositive.sum()),
              "n_coulomb": int(coulomb.sum()),
              "max_ft_over_fn": float(ratio.max()) if len(ratio) else 0.0}
    known, used = stress.stress_inputs(grains, contacts)
    columns = ["id", "x", "y", "r"]
    # all grains as geometry (a measured grain's neighbour may be unmeasured), then keep
    table = stress.grain_stress(grains[columns], used)[known].reset_index(drop=True)
    index = pd.Index(table["id"]).get_indexer(used["i"])
    net = np.zeros((len(table), 2))
    np.add.at(net, index, force_vectors(used))
    load = np.bincount(index, weights=np.abs(used["f_n"].to_numpy(dtype=float)),
                       minlength=len(table))
    table["imbalance"] = np.hypot(net[:, 0], net[:, 1]) / np.where(load > 0, load, 1.0)
    flags = {kind: table["id"].isin(contacts.loc[rows, "i"]).to_numpy()
             for kind, rows in (("nonpositive", nonpositive), ("coulomb", coulomb))}
    flags["imbalance"] = table["imbalance"].to_numpy() > max_imbalance
    table["flags"] = [",".join(k for k in QC_KINDS if flags[k][n]) for n in range(len(table))]
    table["excluded"] = np.logical_or.reduce([flags[k] for k in exclude] or
                                             [np.zeros(len(table), bool)])
    kept = table[~table["excluded"]]
    flagged = float(np.mean(table["flags"] != "")) if len(table) else 0.0
    gamma_total = float(table["gamma"].sum())
    reason = ""
    if len(table) and gamma_total <= 0:
        reason = f"total Γ = {gamma_total:.4g} ≤ 0"
    elif len(kept) < min_grains:
        reason = f"{len(kept)} measured grain(s) kept, need {min_grains}"
    elif flagged > max_flagged:
        reason = (f"failed QC: {flagged:.0%} of the measured grains flagged "
                  f"(f_n ≤ 0 rows, Coulomb violations or net-force outliers; limit "
                  f"{max_flagged:.0%})")
    qc = {"frame": label, "number": number, "n_grains": len(grains),
          "n_measured": len(table), **counts, "n_imbalanced": int(flags["imbalance"].sum()),
          "n_flagged": int(np.count_nonzero(table["flags"] != "")),
          "n_excluded": int(table["excluded"].sum()), "gamma_total": gamma_total,
          "status": "excluded" if reason else "ok", "reason": reason}
    return PreparedFrame(label, number, grains, table, contacts, qc)


def parse_numbers(spec: str) -> list[tuple[int, int]]:
    """``"1:10,15"`` → [(1, 10), (15, 15)]: inclusive ranges of frame numbers."""
    out = []
    for part in spec.split(","):
        lo, _, hi = part.strip().partition(":")
        try:
            out.append((int(lo), int(hi or lo)))
        except ValueError:
            raise InputError(f"frames: {part.strip()!r} is not a number or a range a:b "
                             f"(in {spec!r})") from None
    return out


def select_frames(frames: list[PreparedFrame], spec: str | None) -> list[PreparedFrame]:
    """The frames whose number lies in one of the inclusive ranges of ``spec`` (None: all)."""
    if spec is None:
        return list(frames)
    ranges = parse_numbers(spec)
    return [f for f in frames if any(lo <= f.number <= hi for lo, hi in ranges)]


def group_states(frames: list[PreparedFrame], mode: str = "all") -> list[tuple[str, list]]:
    """Group frames (in order) into states: [(name, frames), …]; see the module docstring."""
    kind, _, arg = mode.partition(":")
    if kind == "all" and not arg:
        return [("all", list(frames))]
    try:
        size = int(arg) if arg else 1
    except ValueError:
        size = 0
    if kind not in ("step", "gamma") or size < 1 or (kind == "gamma" and not arg):
        raise InputError(f"states: {mode!r} is not all, step, step:K or gamma:N (K, N >= 1)")
    if kind == "step":
        chunks = [frames[k:k + size] for k in range(0, len(frames), size)]
        return [(f"frames_{c[0].number}" + (f"-{c[-1].number}" if len(c) > 1 else ""), c)
                for c in chunks]
    gamma = np.array([f.qc["gamma_total"] / max(f.qc["n_measured"], 1) for f in frames])
    order = np.argsort(gamma, kind="stable")
    return [(f"gamma_{k + 1}", [frames[i] for i in sorted(part)])
            for k, part in enumerate(np.array_split(order, min(size, len(frames)))) if len(part)]


def _radial_profile(rho: np.ndarray, gamma: np.ndarray, w: np.ndarray, region: wi.Region):
    """Γ(ρ) fitted by weighted least squares, quadratic in (ρ − ρ_mid)/width."""
    u = (rho - 0.5 * (region.r_in + region.r_out)) / (region.r_out - region.r_in)
    design = np.column_stack((np.ones_like(u), u, u * u)) * np.sqrt(w)[:, None]
    coef = np.linalg.lstsq(design, gamma * np.sqrt(w), rcond=None)[0]
    return coef[0] + coef[1] * u + coef[2] * u * u


def _sectors(region: wi.Region) -> list[wi.Region]:
    """Angular sectors of an annulus about as long (at mid radius) as the ring is wide."""
    n = max(4, int(round(np.pi * (region.r_in + region.r_out) / region.width())))
    edges = np.linspace(-np.pi, np.pi, n + 1)
    return [region.sector(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _local_tensor(table: pd.DataFrame, theta: np.ndarray) -> np.ndarray:
    """Σ_i in the basis (ρ̂, θ̂) at each grain's angle θ: (n, 2, 2)."""
    c, s = np.cos(theta), np.sin(theta)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # columns ρ̂, θ̂
    sym = 0.5 * (table["sxy"].to_numpy() + table["syx"].to_numpy())
    sig = np.stack([np.stack([table["sxx"].to_numpy(), sym], -1),
                    np.stack([sym, table["syy"].to_numpy()], -1)], -2)
    return np.einsum("nji,njk,nkl->nil", rot, sig, rot)


def _frame_analysis(frame: PreparedFrame, region: wi.Region, setup: dict):
    """(factor, weighted mean tensor in the analysis basis, residual table) of one frame."""
    t = frame.table[~frame.table["excluded"]]
    x, y = t["x"].to_numpy(dtype=float), t["y"].to_numpy(dtype=float)
    d = region.distance(x, y)
    wall = (d < 2 * t["r"].to_numpy()) & (t["imbalance"].to_numpy()
                                          > setup["boundary_imbalance"])
    t, x, y = t[~wall], x[~wall], y[~wall]
    gamma = t["gamma"].to_numpy(dtype=float)
    w = wi.taper(region, x, y, width=setup["taper_width"])
    inside = w > 0
    t, x, y, gamma, w = t[inside], x[inside], y[inside], gamma[inside], w[inside]
    background = None
    if setup["profile"] == "radial":
        rho = np.hypot(x - region.centre[0], y - region.centre[1])
        background = _radial_profile(rho, gamma, w, region)
    if setup["geometry"] == "polar":
        theta = np.arctan2(y - region.centre[1], x - region.centre[0])
        tensor = _local_tensor(t, theta)
        parts = []
        for sector in setup["sectors"]:
            mid = 0.5 * (sector.theta[0] + sector.theta[1])
            near = np.flatnonzero(np.abs(np.angle(np.exp(1j * (theta - mid))))
                                  <= 0.5 * (sector.theta[1] - sector.theta[0]))
            ws = wi.taper(sector, x[near], y[near], width=setup["taper_width"])
            on = near[ws > 0]
            ws = ws[ws > 0]
            dx, dy = x[on] - region.centre[0], y[on] - region.centre[1]
            u = dx * np.cos(mid) + dy * np.sin(mid) - setup["origin"][0]
            v = -dx * np.sin(mid) + dy * np.cos(mid) - setup["origin"][1]
            parts.append(co.tapered_structure_factor(
                u, v, gamma[on], ws, lengths=setup["lengths"], shape=setup["shape"],
                diameter=setup["diameter"], q_trust=setup["q_trust"], area=setup["area"],
                background=None if background is None else background[on]))
        factor = co.average_frames(parts)
    else:
        x0, y0, _, _ = region.bounds()
        factor = co.tapered_structure_factor(
            x - x0, y - y0, gamma, w, lengths=setup["lengths"], shape=setup["shape"],
            diameter=setup["diameter"], q_trust=setup["q_trust"], area=setup["area"],
            background=background)
        sym = 0.5 * (t["sxy"].to_numpy() + t["syx"].to_numpy())
        tensor = np.stack([np.stack([t["sxx"].to_numpy(), sym], -1),
                           np.stack([sym, t["syy"].to_numpy()], -1)], -2)
    mean_tensor = np.tensordot(w ** 2, tensor, axes=1) / np.sum(w ** 2)
    residual = t[["id", "x", "y", "r"]].assign(
        dgamma=gamma - (background if background is not None else 0.0), w=w)
    return factor, mean_tensor, residual


def _bootstrap(per_frame: np.ndarray, resamples: int, rng) -> np.ndarray:
    """Standard deviation of the frame mean over bootstrap resamples of the frames (axis 0).

    NaN with fewer than 3 frames or 2 resamples: no spread to speak of.
    """
    if len(per_frame) < 3 or resamples < 2:
        return np.full(per_frame.shape[1:], np.nan)
    pick = rng.integers(0, len(per_frame), (resamples, len(per_frame)))
    return per_frame[pick].mean(axis=1).std(axis=0, ddof=1)


def _errors(table: pd.DataFrame, per_frame: list[pd.DataFrame], k: float, resamples, rng):
    """Add ``s_err_frames``, ``s_err_modes``, the combined ``s_err`` and S·K columns."""
    stack = np.array([p["s"].to_numpy() for p in per_frame])
    table = table.rename(columns={"s_err": "s_err_modes"})
    table["s_err_modes"] = table["s_err_modes"].where(table["n_modes"] >= MIN_MODES)
    table["s_err_frames"] = _bootstrap(stack, resamples, rng)
    table["s_err"] = table["s_err_frames"].fillna(table["s_err_modes"])
    table["sk"], table["sk_err"] = table["s"] * k, table["s_err"] * k
    return table


def _fit(function, *args, **kwargs) -> dict:
    """A theory fit, or its failure as a status (too few points in the range)."""
    try:
        return function(*args, **kwargs)
    except ValueError as exc:
        return {"status": "failed", "message": str(exc)}


def correlate_prepared(
    frames: list[PreparedFrame],
    *,
    friction: float,
    name: str = "all",
    c: float = co.C_DEFAULT,
    region: wi.Region | None = None,
    region_kind: str = "auto",
    geometry: str = "auto",
    taper: float | None = None,
    profile: str = "auto",
    fit_qd: float = 2.0,
    bootstrap: int = 200,
    boundary_imbalance: float = 0.2,
    seed: int = 0,
) -> StateResult:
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
    radii = np.concatenate([f.grains["r"].to_numpy(dtype=float) for f in frames])
    diameter = co.small_diameter(radii)
    if region is None:
        pooled = pd.concat([f.grains[["x", "y", "r"]] for f in frames], ignore_index=True)
        region = wi.fit_region(pooled["x"], pooled["y"], pooled["r"], kind=region_kind)
    ring = region.kind == "annulus" and region.r_in > 0 and region.theta is None
    if geometry == "auto":
        geometry = "polar" if ring else "cartesian"
    if geometry not in ("polar", "cartesian") or (geometry == "polar" and not ring):
        raise InputError(f"geometry: {geometry!r} needs to be cartesian, or polar for an "
                         f"annulus (the region is a {region.kind})")
    profile = ("radial" if geometry == "polar" else "none") if profile == "auto" else profile
    if profile not in ("radial", "none") or (profile == "radial" and not ring):
        raise InputError(f"profile: {profile!r} needs to be none, or radial for an annulus")
    setup = {"geometry": geometry, "profile": profile, "diameter": diameter,
             "boundary_imbalance": boundary_imbalance,
             "taper_width": (taper * diameter if taper else
                             min(3 * diameter, region.width() / 4))}
    if geometry == "polar":
        setup["sectors"] = _sectors(region)
        setup["q_trust"], setup["area"] = (wi.trusted_q(setup["sectors"][0]),
                                           setup["sectors"][0].area())
        half = 0.5 * (setup["sectors"][0].theta[1] - setup["sectors"][0].theta[0])
        setup["origin"] = (region.r_in * np.cos(half), -region.r_out * np.sin(half))
        setup["lengths"] = (region.r_out - setup["origin"][0], 2 * region.r_out * np.sin(half))
    else:
        x0, y0, x1, y1 = region.bounds()
        setup["lengths"] = (x1 - x0, y1 - y0)
        setup["q_trust"], setup["area"] = wi.trusted_q(region), region.area()
    setup["shape"] = co.default_shape(setup["lengths"], diameter)
    analysed = [_frame_analysis(f, region, setup) for f in frames]
    tensor = np.mean([a[1] for a in analysed], axis=0)
    factor = co.to_principal(co.average_frames([a[0] for a in analysed]), tensor)
    per_frame = [dataclasses.replace(a[0], angle=factor.angle) for a in analysed]

    z_all, weights = [], []
    for f, (_, _, residual) in zip(frames, analysed, strict=True):
        table = stress.contact_numbers(f.grains, f.contacts[np.isfinite(f.contacts["f_n"])],
                                       min_contacts=3 if friction == 0 else 2)
        table = table.set_index("id").loc[residual["id"]]
        keep = ~table["rattler"].to_numpy()
        z_all.append(table["z"].to_numpy()[keep])
        weights.append(residual["w"].to_numpy()[keep] ** 2)
    z_all, weights = np.concatenate(z_all), np.concatenate(weights)
    z = float(np.average(z_all, weights=weights))
    z_iso = co.z_iso(friction)
    k = float(co.k_factor(factor.gamma, z=z, z_iso=z_iso, c=c))
    rng = np.random.default_rng(seed)
    bin_width = co.grid_step(factor)
    radial = _errors(co.radial_average(factor, bin_width=bin_width),
                     [co.radial_average(p, bin_width=bin_width) for p in per_frame], k,
                     bootstrap, rng)
    cut = co.cuts(factor)
    cut_frames = [co.cuts(p) for p in per_frame]
    cut = _errors(cut, cut_frames, k, bootstrap, rng)

    s1, s2 = np.linalg.eigvalsh(tensor)[::-1]
    gamma_t, tau_t = float(s1 + s2), float(s1 - s2)
    qx, qy = factor.q_frame()
    q = np.hypot(qx, qy)
    trusted = factor.trusted()
    q_range = (factor.q_trust, fit_qd / diameter)
    nu = factor.modes_per_point()
    q_small = max(1.0 / diameter, factor.q_trust + 3.5 * bin_width)  # >= 3 trusted bins
    resampled = None
    if len(frames) >= 3 and bootstrap >= 2:
        stack = np.array([p["s"].to_numpy() for p in cut_frames])
        resampled = stack[rng.integers(0, len(frames), (bootstrap, len(frames)))].mean(axis=1)
    ratio = _fit(theory.small_q_cut_ratio, cut, q_max=q_small, resampled=resampled)
    centre = region.centre if geometry == "polar" else None
    real = co.real_space_correlation([a[2] for a in analysed], value="dgamma", region=region,
                                     centre=centre, angle=factor.angle)
    frame_rows = pd.DataFrame([
        {"frame": f.label, "number": f.number, "grains_used": len(a[2]),
         "gamma_per_grain": a[0].gamma,
         "tau_over_gamma": float(np.ptp(np.linalg.eigvalsh(a[1])) / np.trace(a[1])),
         "principal_angle_deg": float(np.degrees(co.principal_angle(a[1])))}
        for f, a in zip(frames, analysed, strict=True)])
    axes = "local (radial, azimuthal)" if geometry == "polar" else "image (x, y)"
    numbers = {
        "state": name, "frames": len(frames), "frame_labels": [f.label for f in frames],
        "grains_per_frame": float(np.mean([len(a[2]) for a in analysed])),
        "region": region.describe(), "geometry": geometry, "axes": axes, "profile": profile,
        "D": diameter, "D_definition": "small grain's diameter (correlation.small_diameter)",
        "taper_width": setup["taper_width"], "taper_width_D": setup["taper_width"] / diameter,
        "q_trust": factor.q_trust, "qD_trust": factor.q_trust * diameter,
        "mode_fraction": factor.mode_fraction, "c": c, "z": z,
        "z_definition": "mean contact number of non-rattlers, w²-weighted like S",
        "z_iso": z_iso, "gamma_per_grain": factor.gamma,
        "gamma_definition": "w²-weighted mean of Γ_i, the weights of S's normalisation",
        "tau_over_gamma": tau_t / gamma_t, "K": k,
        "principal_angle_rad": factor.angle,
        "principal_angle_from": "radial direction" if geometry == "polar" else "+x",
        "fit_q_range_qD": [q_range[0] * diameter, fit_qd],
        "isotropic_fit_at_K_gamma": _fit(theory.fit_isotropic, q[trusted], factor.s[trusted],
                                         k=k, q_range=q_range, modes_per_point=nu),
        "isotropic_fit_free": _fit(theory.fit_isotropic, q[trusted], factor.s[trusted],
                                   q_range=q_range, modes_per_point=nu),
        "small_q_cut_ratio": {**ratio, "q_max_D": q_small * diameter,
                              "theory": theory.cut_ratio(gamma_t, tau_t),
                              "theory_linear": theory.cut_ratio_linear(gamma_t, tau_t)},
        "error_bars": (f"s_err: bootstrap over the state's frames ({bootstrap} resamples) "
                       f"when it has >= 3, else the spread over a bin's modes where it "
                       f"holds >= {MIN_MODES:g} independent ones (n_modes), else NaN"),
    }
    tables = {"radial": radial, "cuts": cut, "real_space": real, "frames": frame_rows}
    return StateResult(name, factor, k, region, tables, numbers)


def prepare_frames(frames, labels, numbers, *, friction: float, **qc) -> list[PreparedFrame]:
    """:func:`frame_qc` of every (grains, contacts) pair, with its label and number.

    ``qc``: the keywords of :func:`frame_qc` (``max_imbalance``, ``exclude``, …).
    """
    return [frame_qc(g, c, friction=friction, label=str(label), number=int(n), **qc)
            for (g, c), label, n in zip(frames, labels, numbers, strict=True)]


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


def frame_numbers(labels: list[str]) -> list[int]:
    """A number for each frame label: its last integer (``biax_0012`` → 12), else 1, 2, …."""
    found = [re.findall(r"\d+", str(label)) for label in labels]
    if all(found) and len({int(f[-1]) for f in found}) == len(labels):
        return [int(f[-1]) for f in found]
    return list(range(1, len(labels) + 1))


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
        pooled = pd.concat([f.grains[["x", "y", "r"]] for f in good], ignore_index=True)
        options["region"] = wi.fit_region(pooled["x"], pooled["y"], pooled["r"],
                                          kind=options.pop("region_kind", "auto"))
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
