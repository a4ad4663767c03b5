"""Reproduce Figs. 1–4 of Lois et al., PRE 80, 060303(R) (2009) from simulated packings.

    python pipelines/paper_figures.py [--config pipelines/paper_figures.toml] [--out DIR]
                                      [--n N] [--packings K] [--executor processes:2]

Fig. 1  angle-averaged S(q)K(γ) against qD (D: the small grain's diameter) at two
        pressures, μ = 0 and μ > 0, with the isotropic prediction 1/(1 + ξ²q²) (ξ fitted
        with K = K(γ) fixed, over qD < 2: below the structure peak).
Fig. 2  S(q)K(γ) contours in the principal frame of Σ under pure shear, theory beside
        (``[shear]``: a fixed strain at constant area, or — ``stress_ratio`` — quasi-static
        shear at fixed Γ/A until τ/γ reaches it, the paper's τ/γ ≈ 0.3 with μ = 0.5).
Fig. 3  cuts along qx′ = 0 and qy′ = 0 with the pure-shear prediction; the small-q cut
        ratio against ((γ+τ)/(γ−τ))² and 1 + 4τ/γ.
Fig. 4  ⟨δΓ(r)δΓ(0)⟩/⟨δΓ²⟩ against r/D along the two principal axes.

Every figure is a PNG in the output folder (panels from ``photoforce.correlation_plots``);
all numbers go to ``paper_figures.json`` (atomic writes), and the paper-regime table
(τ/γ, predicted and measured small-q cut ratio with its band over packings, the S·K
plateau of every Fig. 1 state with its band) to ``table.md`` and the JSON's ``table``.
c of K(γ) comes from the config (2.8 by default, the paper's). Rattlers are left out of
S(q) (their Γ = 0 is not part of the force network). The default config (N = 1024, 4
packings a state) runs in a few minutes on a laptop; ``paper_figures_large.toml`` is the
larger run at the paper's pressures, ``paper_regime.toml`` the paper's regime (N = 2048,
Γ/A = 1e-3 and 1e-4, frictional pure shear to τ/γ ≈ 0.3) within ~20 min on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from photoforce import correlation as co
from photoforce import correlation_plots as cp
from photoforce import stress
from photoforce import theory as th
from photoforce.config import ConfigError, TableReader, load_toml
from photoforce.executor import make_executor
from photoforce.io import atomic_write_text, write_json
from photoforce.packing import (
    PackingError,
    jammed_packing,
    shear_packing,
    shear_to_stress_ratio,
)
from photoforce.packing.protocols import SHEAR_STEP

FIT_QD = 2.0  # theory fits over q_trust < q < FIT_QD / D: below the structure peak
PLATEAU_QD = 1.0  # the S·K plateau is the mean over qD < PLATEAU_QD
BOOTSTRAP = 400  # resamples of the sheared packings for the cut ratio's band...
GRID_BOOTSTRAP = 100  # ...and the first 100 of them for the grid fit's (a fit each)
BOOTSTRAP_SEED = 0

HERE = Path(__file__).resolve().parent


def read_config(path: Path) -> dict:
    """The run settings of a paper_figures TOML file (one-line ConfigError when wrong)."""
    doc = load_toml(path)
    run = TableReader(doc.get("run", {}), "run", str(path))
    fig1 = TableReader(doc.get("fig1", {}), "fig1", str(path))
    shear = TableReader(doc.get("shear", {}), "shear", str(path))
    cfg = {
        "n": run.get("n", int, 1024), "packings": run.get("packings", int, 4),
        "seed": run.get("seed", int, 0), "c": run.get("c", float, co.C_DEFAULT),
        "out": run.get("out", str, "out/paper_figures"),
        "executor": run.get("executor", str, "serial"),
        "pressures": fig1.get("pressures", list, [1e-2, 1e-3]),
        "frictions": fig1.get("frictions", list, [0.0, 0.5]),
        "shear_pressure": shear.positive("pressure", 1e-3),
        "shear_friction": shear.get("friction", float, 0.0),
        "stress_ratio": shear.positive("stress_ratio", None),
        "strain": shear.positive("strain", None),
        "step": shear.positive("step", SHEAR_STEP),
        "shear_packings": shear.get("packings", int, None),
    }
    for reader in (run, fig1, shear):
        reader.no_unknown()
    if len(cfg["pressures"]) != 2 or len(cfg["frictions"]) != 2:
        raise run.fail("pressures", "and fig1.frictions must list two values each")
    if cfg["stress_ratio"] is not None and cfg["strain"] is not None:
        raise shear.fail("strain", "and shear.stress_ratio exclude each other (constant-area "
                                   "strain, or fixed-pressure shear to a τ/γ)")
    if cfg["stress_ratio"] is not None and not cfg["stress_ratio"] < 1:
        raise shear.fail("stress_ratio", f"must be < 1 (τ/γ), got {cfg['stress_ratio']!r}")
    if cfg["stress_ratio"] is None and cfg["strain"] is None:
        cfg["strain"] = 1e-3
    if cfg["shear_friction"] < 0:
        raise shear.fail("friction", f"must be >= 0, got {cfg['shear_friction']!r}")
    for reader, value in ((run, cfg["packings"]), (shear, cfg["shear_packings"])):
        if value is not None and value < 2:
            raise reader.fail("packings", f"must be >= 2 (a band needs a spread), got {value!r}")
    return cfg


def shear_protocol(cfg: dict) -> tuple:
    """The picklable shear recipe of a config: ("stress_ratio", τ/γ, step) or ("strain", ε)."""
    if cfg["stress_ratio"] is not None:
        return ("stress_ratio", cfg["stress_ratio"], cfg["step"])
    return ("strain", cfg["strain"])


def _analyse(p) -> dict:
    """Grain stress of one packing, rattlers dropped, with its Σ, z and box."""
    table = stress.grain_stress(p.grains, p.contacts, box=p.box)
    min_contacts = 3 if p.friction == 0 else 2
    z = stress.mean_contact_number(p.grains, p.contacts, min_contacts=min_contacts)
    kept = table[~table["rattler"].astype(bool)].reset_index(drop=True)
    sigma = stress.stress_tensor(stress.frame_stress(kept).iloc[0])
    return {"grains": kept[["id", "x", "y", "r", "gamma"]], "sigma": sigma, "z": z,
            "box": p.box, "pressure": p.pressure, "friction": p.friction,
            "strain": p.strain, "tau_over_gamma": p.tau / p.gamma}


def make_packings(job: tuple) -> dict:
    """One packing (and its pure-shear partner when ``shear``): module level, picklable.

    ``shear`` is None or :func:`shear_protocol`'s tuple: ("strain", ε) shears at constant
    area; ("stress_ratio", τ/γ, step) shears at the packing's Γ/A in steps until τ/γ.
    """
    n, pressure, friction, seed, shear = job
    iso = jammed_packing(n, pressure, friction=friction, seed=seed)
    out = {"iso": _analyse(iso)}
    if shear is not None and shear[0] == "strain":
        out["shear"] = _analyse(shear_packing(iso, shear[1]))
    elif shear is not None:
        out["shear"] = _analyse(shear_to_stress_ratio(iso, shear[1], step=shear[2],
                                                      pressure=pressure))
    return out


def _state(analyses: list[dict], c: float) -> dict:
    """S(q) of each packing of one state (one mode count: the first packing's), Σ/N, z, K(γ).

    The packings' cells differ by a few per cent (each relaxed under pressure
    control, slightly rectangular), so ``factors`` are kept apart: Fig. 1 pools them
    point by point; the shear state averages them index by index (rtol 5 %).
    """
    diameter = co.small_diameter(analyses[0]["grains"]["r"])
    shape = co.default_shape(analyses[0]["box"], diameter)
    factors = [co.structure_factor(a["grains"], box=a["box"], shape=shape) for a in analyses]
    n = np.mean([len(a["grains"]) for a in analyses])
    sigma = np.mean([a["sigma"] for a in analyses], axis=0) / n
    s1, s2 = np.linalg.eigvalsh(sigma)[::-1]
    z = float(np.mean([a["z"] for a in analyses]))
    zi = co.z_iso(analyses[0]["friction"])
    gamma = float(np.mean([f.gamma for f in factors]))
    return {"factors": factors, "sigma": sigma,
            "gamma": float(s1 + s2), "tau": float(s1 - s2), "z": z, "z_iso": zi, "c": c,
            "k": float(co.k_factor(gamma, z=z, z_iso=zi, c=c)), "gamma_per_grain": gamma,
            "pressure": float(np.mean([a["pressure"] for a in analyses]))}


def _grid_q(sf):
    qx, qy = sf.q_frame()
    return qx, qy, np.hypot(qx, qy)


def _fit_isotropic(factors, k: float | None) -> dict:
    """The isotropic fit over qD < FIT_QD of the trusted grid points of one state."""
    q = np.concatenate([_grid_q(f)[2][f.trusted()] for f in factors])
    s = np.concatenate([f.s[f.trusted()] for f in factors])
    d = float(np.mean([f.diameter for f in factors]))
    return th.fit_isotropic(q, s, k=k, q_range=(None, FIT_QD / d),
                            modes_per_point=factors[0].modes_per_point())


def _plateau(radial, k: float) -> float:
    """Mode-weighted mean of S·K over the radial bins with qD < PLATEAU_QD."""
    small = radial["qD"] < PLATEAU_QD
    return float(np.average(radial["s"][small] * k, weights=radial["count"][small]))


def _band(values) -> dict:
    """Mean, spread (std, ddof 1) and standard error of per-packing values."""
    v = np.asarray(values, dtype=float)
    spread = float(np.std(v, ddof=1))
    return {"mean": float(v.mean()), "spread": spread, "sem": spread / np.sqrt(len(v)),
            "values": v.tolist()}


def figure1(states: dict, out: Path, plt) -> dict:
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    numbers = {}
    for (pressure, friction), st in states.items():
        factors = st["factors"]
        d = float(np.mean([f.diameter for f in factors]))
        fixed = _fit_isotropic(factors, st["k"])
        free = _fit_isotropic(factors, None)
        radial = co.radial_average(factors)
        label = f"Γ/A={pressure:g}, μ={friction:g}"
        cp.radial_panel(ax, radial, k=st["k"], label=label, xi_over_d=fixed["xi"] / d)
        per_packing = _band([_plateau(co.radial_average(f), st["k"]) for f in factors])
        numbers[label] = {
            "pressure_target": pressure, "pressure": st["pressure"], "friction": friction,
            "z": st["z"], "z_iso": st["z_iso"], "gamma": st["gamma_per_grain"], "K": st["k"],
            "xi_over_D_fixed_K": fixed["xi"] / d, "xi_over_D_fixed_K_err": fixed["xi_err"] / d,
            "fit_status_fixed_K": fixed["status"], "K_fit_over_K_gamma": free["k"] / st["k"],
            "K_fit_over_K_gamma_err": free["k_err"] / st["k"],
            "xi_over_D_free_K": free["xi"] / d, "fit_q_range_qD": [fixed["q_range"][0] * d,
                                                                   fixed["q_range"][1] * d],
            "SK_mean_qD_below_1": _plateau(radial, st["k"]),
            "SK_mean_qD_below_1_per_packing": per_packing,
            "qD": radial["qD"].tolist(), "SK": (radial["s"] * st["k"]).tolist(),
            "SK_err": (radial["s_err"] * st["k"]).tolist(), "frames": len(factors),
        }
    ax.set_title(f"Fig. 1: angle-averaged S(q)K(γ), c = {next(iter(states.values()))['c']:g}\n"
                 f"lines: 1/(1+ξ²q²), ξ fitted at K = K(γ) over qD < {FIT_QD:g}", fontsize=9)
    ax.legend(fontsize=8)
    return {"png": str(cp.save(fig, out / "fig1_SK_vs_qD.png")), "states": numbers}


def figure2(st: dict, fit: dict, out: Path, plt) -> dict:
    sf = st["sf"]
    qx, qy, _ = _grid_q(sf)
    d = sf.diameter
    theory = th.s_pure_shear(qx, qy, k=st["k"], gamma=st["gamma"], tau=st["tau"],
                             xi=fit["xi"], k_prime=fit["k_prime"]) * st["k"]
    sim = cp.smooth_for_display(sf.s) * st["k"]
    lim = 2.0
    inside = (np.abs(qx * d) <= lim) & (np.abs(qy * d) <= lim) & np.isfinite(theory)
    span = max(np.nanmax(np.abs(theory[inside] - 1.0)), 0.05)
    levels = np.linspace(1 - 2 * span, 1 + 2 * span, 17)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.2), sharey=True)
    for ax, values, title in ((axes[0], sim, "simulation (3×3 smoothed)"),
                              (axes[1], theory, "pure-shear theory")):
        cs = cp.contour_panel(ax, sf, values, levels=levels, lim=lim)
        ax.set_title(title, fontsize=9)
    axes[0].set_ylabel("qy′D (y′: compressed axis)")
    fig.colorbar(cs, ax=axes, label="S(q)K(γ)", shrink=0.85)
    fig.suptitle(f"Fig. 2: pure shear, τ/γ = {st['tau'] / st['gamma']:.3f}, "
                 f"x′ at {np.degrees(sf.angle):.1f}° from +x (towards +y, image frame)",
                 fontsize=9)
    return {"png": str(cp.save(fig, out / "fig2_shear_contours.png"))}


def _bootstrap_grids(st: dict) -> np.ndarray:
    """(BOOTSTRAP, mx, my) S grids of the shear state, its packings resampled.

    Each resample averages the S grids of packings drawn with replacement, index by
    index on the pooled grid (``st["sf"]``), so its cut bins are the pooled cut's.
    """
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    grids = np.array([f.s for f in st["factors"]])
    return np.array([grids[rng.integers(0, len(grids), len(grids))].mean(axis=0)
                     for _ in range(BOOTSTRAP)])


def figure3(st: dict, fit: dict, out: Path, plt) -> dict:
    sf = st["sf"]
    d = sf.diameter
    cut = co.cuts(sf)
    q_max = max(1.0 / d, 3.5 * co.grid_step(sf))  # small-q region: qD < 1, at least 3 bins a cut
    grids = _bootstrap_grids(st)
    resampled = np.array([co.cuts(dataclasses.replace(sf, s=g))["s"] for g in grids])
    ratio = th.small_q_cut_ratio(cut, q_max=q_max, resampled=resampled)
    flat = th.small_q_cut_ratio(cut, q_max=q_max, resampled=resampled, form="flat")
    per_packing = {form: [th.small_q_cut_ratio(co.cuts(dataclasses.replace(f, angle=sf.angle)),
                                               q_max=q_max, form=form)["ratio"]
                          for f in st["factors"]] for form in th.CUT_FORMS}
    qx, qy, _ = _grid_q(sf)
    ok = sf.trusted()

    def grid_fit(s):
        return th.fit_pure_shear(qx[ok], qy[ok], s[ok], k=st["k"], gamma=st["gamma"],
                                 tau=st["tau"], fit_k_pm=True, q_range=(None, FIT_QD / d),
                                 modes_per_point=sf.modes_per_point())

    grid = grid_fit(sf.s)
    grid_band = np.percentile([grid_fit(g)["ratio"] for g in grids[:GRID_BOOTSTRAP]], [16, 84])

    def model(qx_, qy_):
        return th.s_pure_shear(qx_, qy_, k=st["k"], gamma=st["gamma"], tau=st["tau"],
                               xi=fit["xi"], k_prime=fit["k_prime"])

    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    cp.cuts_panel(ax, cut, k=st["k"], diameter=d, model=model)
    numbers = {name: {"qD": part["qD"].tolist(), "SK": (part["s"] * st["k"]).tolist(),
                      "SK_err": (part["s_err"] * st["k"]).tolist()}
               for name, part in cut.groupby("cut")}
    expected = th.cut_ratio(st["gamma"], st["tau"])
    linear = th.cut_ratio_linear(st["gamma"], st["tau"])
    ax.set_title(f"Fig. 3: cuts; small-q S(qy′=0)/S(qx′=0): cuts {ratio['ratio']:.2f}, "
                 f"grid fit (qD<{FIT_QD:g}) {grid['ratio']:.2f} ± {grid['ratio_err']:.2f}\n"
                 f"theory ((γ+τ)/(γ−τ))² = {expected:.3f}, 1+4τ/γ = {linear:.3f}", fontsize=9)
    numbers.update({"width": cut.attrs["width"], "width_D": cut.attrs["width"] * d,
                    "ratio_q_max_D": q_max * d, "ratio_measured": ratio["ratio"],
                    "ratio_band_16_84": list(ratio["ratio_band"]),
                    "ratio_err": ratio["ratio_err"], "ratio_bootstrap": BOOTSTRAP,
                    "ratio_per_packing": per_packing["quadratic"],
                    "ratio_flat": flat["ratio"], "ratio_flat_band_16_84": list(flat["ratio_band"]),
                    "ratio_flat_per_packing": per_packing["flat"],
                    "ratio_grid_fit_band_16_84": grid_band.tolist(),
                    "ratio_grid_fit_bootstrap": GRID_BOOTSTRAP,
                    "ratio_grid_fit_qD_below_2": grid["ratio"],
                    "ratio_grid_fit_err": grid["ratio_err"],
                    "ratio_grid_fit_status": grid["status"],
                    "ratio_theory": expected, "ratio_linear": linear})
    return {"png": str(cp.save(fig, out / "fig3_cuts.png")), **numbers}


def figure4(analyses: list[dict], st: dict, out: Path, plt) -> dict:
    angle = st["sf"].angle
    table = co.real_space_correlation([a["grains"] for a in analyses],
                                      box=[a["box"] for a in analyses], angle=angle)
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    cp.real_space_panel(ax, table)
    ax.set_title("Fig. 4: real-space pressure correlation, pure shear", fontsize=9)
    numbers = {axis: {"rD": part["rD"].tolist(), "C": part["c"].tolist()}
               for axis, part in table.groupby("axis")}
    return {"png": str(cp.save(fig, out / "fig4_real_space.png")), **numbers}


def make_jobs(cfg: dict) -> list[tuple]:
    """(n, Γ/A, μ, seed, shear recipe or None, in Fig. 1) for every packing of a config.

    Fig. 1 takes seeds seed … seed+packings−1 of each state; the shear state shears
    seeds seed … seed+shear_packings−1 at (shear.pressure, shear.friction), reusing the
    Fig. 1 packings of that state where they exist. ``cfg["shear_packings"]`` must be
    resolved (an int).
    """
    recipe = shear_protocol(cfg)
    key = (float(cfg["shear_pressure"]), float(cfg["shear_friction"]))
    jobs = []
    for pressure in cfg["pressures"]:
        for friction in cfg["frictions"]:
            for k in range(cfg["packings"]):
                sheared = (float(pressure), float(friction)) == key and k < cfg["shear_packings"]
                jobs.append((cfg["n"], float(pressure), float(friction), cfg["seed"] + k,
                             recipe if sheared else None, True))
    done = sum(job[4] is not None for job in jobs)
    jobs += [(cfg["n"], *key, cfg["seed"] + k, recipe, False)
             for k in range(done, cfg["shear_packings"])]
    return jobs


def regime_table(result: dict) -> dict:
    """The paper-regime numbers of a run: shear cut ratio and S·K plateaus, with bands.

    Returns ``{"shear": {...}, "plateaus": [...], "markdown": str}``; bands are over the
    packings of a state (bootstrap 16–84 % for the cut ratios, standard error of the
    mean for the plateaus).
    """
    sh, f3 = result["shear_state"], result["fig3"]

    def spread(values):
        return [float(np.median(values)), *np.percentile(values, [16, 84]).tolist()]

    measured = {
        "cuts_quadratic": {"ratio": f3["ratio_measured"], "band": f3["ratio_band_16_84"],
                           "per_packing": spread(f3["ratio_per_packing"])},
        "cuts_flat": {"ratio": f3["ratio_flat"], "band": f3["ratio_flat_band_16_84"],
                      "per_packing": spread(f3["ratio_flat_per_packing"])},
        "grid_fit": {"ratio": f3["ratio_grid_fit_qD_below_2"],
                     "band": f3["ratio_grid_fit_band_16_84"],
                     "err": f3["ratio_grid_fit_err"], "status": f3["ratio_grid_fit_status"]},
    }
    shear = {"pressure": sh["pressure"], "friction": sh["friction"], "packings": sh["frames"],
             "protocol": sh["protocol"], "strain_mean": sh["strain_mean"],
             "tau_over_gamma": sh["tau_over_gamma"],
             "tau_over_gamma_per_packing": sh["tau_over_gamma_per_packing"],
             "ratio_predicted": f3["ratio_theory"], "ratio_linear": f3["ratio_linear"],
             "ratio_q_max_D": f3["ratio_q_max_D"], "measured": measured,
             "bootstrap": f3["ratio_bootstrap"], "grid_bootstrap": f3["ratio_grid_fit_bootstrap"]}
    plateaus = []
    for label, st in result["fig1"]["states"].items():
        band = st["SK_mean_qD_below_1_per_packing"]
        plateaus.append({"state": label, "pressure": st["pressure_target"],
                         "friction": st["friction"], "z": st["z"], "packings": st["frames"],
                         "SK_plateau": st["SK_mean_qD_below_1"], "sem": band["sem"],
                         "spread": band["spread"], "K_fit_over_K_gamma": st["K_fit_over_K_gamma"],
                         "K_fit_over_K_gamma_err": st["K_fit_over_K_gamma_err"]})
    tg = shear["tau_over_gamma_per_packing"]
    qd = f"qD < {shear['ratio_q_max_D']:.2g}"
    m = measured

    def row(name, entry, per=True):
        lo, hi = entry["band"]
        cells = f"{entry['ratio']:.2f} | {lo:.2f}–{hi:.2f}"
        if per:
            med, p16, p84 = entry["per_packing"]
            return f"| {name} | {cells} | {med:.2f} ({p16:.2f}–{p84:.2f}) |"
        return (f"| {name} | {cells} (Whittle ± {entry['err']:.2f}, {entry['status']}) | "
                f"— |")

    lines = [
        f"Pure shear at Γ/A = {shear['pressure']:.3g}, μ = {shear['friction']:g} "
        f"({shear['protocol']}; mean ε = {shear['strain_mean']:.2g}), {shear['packings']} "
        f"packings of N = {result['config']['n']}: τ/γ = {shear['tau_over_gamma']:.3f} "
        f"({min(tg):.3f}–{max(tg):.3f} over packings)",
        "",
        "| small-q cut ratio S(qy′=0)/S(qx′=0) | value | band over packings (bootstrap "
        f"16–84 %, {shear['bootstrap']} resamples) | single packings: median (16–84 %) |",
        "|---|---|---|---|",
        f"| predicted ((γ+τ)/(γ−τ))² | {shear['ratio_predicted']:.2f} | — | — |",
        f"| linear form 1 + 4τ/γ | {shear['ratio_linear']:.2f} | — | — |",
        row(f"measured: cuts {qd}, 1/S = a + b q²", m["cuts_quadratic"]),
        row(f"measured: cuts {qd}, flat 1/S = a", m["cuts_flat"]),
        row("measured: grid fit qD < 2 (K(γ±τ) free; band from "
            f"{shear['grid_bootstrap']} resamples)", m["grid_fit"], per=False),
        "",
        f"| Γ/A | μ | z | ⟨S·K⟩ over qD < {PLATEAU_QD:g} (± s.e. over packings) | "
        "K_fit/K(γ) | packings |",
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {p['pressure']:g} | {p['friction']:g} | {p['z']:.2f} | "
              f"{p['SK_plateau']:.2f} ± {p['sem']:.2f} | {p['K_fit_over_K_gamma']:.2f} ± "
              f"{p['K_fit_over_K_gamma_err']:.2f} | {p['packings']} |" for p in plateaus]
    return {"shear": shear, "plateaus": plateaus, "markdown": "\n".join(lines) + "\n"}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=HERE / "paper_figures.toml")
    parser.add_argument("--out", type=Path, help="output folder (default: the config's)")
    parser.add_argument("--n", type=int, help="grains per packing (overrides the config)")
    parser.add_argument("--packings", type=int, help="packings per state (overrides)")
    parser.add_argument("--executor", help="serial | processes[:k] | dask://host:port")
    args = parser.parse_args(argv)
    cfg = read_config(args.config)
    for key in ("n", "packings", "executor"):
        if getattr(args, key) is not None:
            cfg[key] = getattr(args, key)
    if cfg["packings"] < 2:
        parser.error(f"--packings must be >= 2 (a band needs a spread), got {cfg['packings']}")
    if cfg["shear_packings"] is None:  # shear.packings unset: as many as Fig. 1's
        cfg["shear_packings"] = cfg["packings"]
    out = args.out or Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start = time.perf_counter()
    jobs = make_jobs(cfg)
    with make_executor(cfg["executor"]) as executor:
        results = executor.map(make_packings, [job[:5] for job in jobs])
    t_packings = time.perf_counter() - start

    states, shear = {}, []
    for job, result in zip(jobs, results, strict=True):
        if job[5]:  # a Fig. 1 packing
            states.setdefault((job[1], job[2]), []).append(result["iso"])
        if "shear" in result:
            shear.append(result["shear"])
    analysed = {}
    for key, analyses in states.items():
        analysed[key] = _state(analyses, cfg["c"])
    st = _state(shear, cfg["c"])
    st["sf"] = co.to_principal(co.average_frames(st["factors"], rtol=0.05), st["sigma"])
    qx, qy, q = _grid_q(st["sf"])
    mask = st["sf"].trusted()
    stated = {"q_range": (None, FIT_QD / st["sf"].diameter),
              "modes_per_point": st["sf"].modes_per_point()}
    fit = th.fit_pure_shear(qx[mask], qy[mask], st["sf"].s[mask], k=st["k"], gamma=st["gamma"],
                            tau=st["tau"], **stated)
    fit_kp = th.fit_pure_shear(qx[mask], qy[mask], st["sf"].s[mask], k=st["k"],
                               gamma=st["gamma"], tau=st["tau"], fit_k_prime=True, **stated)

    result = {
        "config": {**cfg, "config_file": str(args.config)},
        "fig1": figure1(analysed, out, plt),
        "shear_state": {"pressure": st["pressure"], "friction": cfg["shear_friction"],
                        "protocol": (f"fixed Γ/A, steps of ε = {cfg['step']:g} until τ/γ ≥ "
                                     f"{cfg['stress_ratio']:g}" if cfg["stress_ratio"]
                                     else f"constant area, ε = {cfg['strain']:g}"),
                        "strain_mean": float(np.mean([a["strain"] for a in shear])),
                        "strain_per_packing": [a["strain"] for a in shear],
                        "tau_over_gamma_per_packing": [a["tau_over_gamma"] for a in shear],
                        "z": st["z"],
                        "gamma": st["gamma"], "tau": st["tau"],
                        "tau_over_gamma": st["tau"] / st["gamma"], "K": st["k"],
                        "principal_angle_deg": float(np.degrees(st["sf"].angle)),
                        "xi_over_D": fit["xi"] / st["sf"].diameter,
                        "xi_over_D_err": fit["xi_err"] / st["sf"].diameter,
                        "fit_status": fit["status"], "fit_qD_max": FIT_QD,
                        "k_prime_default": fit["k_prime"],
                        "xi_over_D_with_k_prime": fit_kp["xi"] / st["sf"].diameter,
                        "k_prime_fitted": fit_kp["k_prime"],
                        "k_prime_fit_status": fit_kp["status"],
                        "k_prime_fit_message": fit_kp["message"], "frames": st["sf"].n_frames},
        "fig2": figure2(st, fit, out, plt),
        "fig3": figure3(st, fit, out, plt),
        "fig4": figure4(shear, st, out, plt),
        "seconds": {"packings": t_packings, "total": time.perf_counter() - start},
    }
    plt.close("all")
    result["table"] = regime_table(result)
    atomic_write_text(out / "table.md", result["table"]["markdown"])
    write_json(out / "paper_figures.json", result)
    print(f"packings: {len(jobs)} in {t_packings:.0f} s; total {result['seconds']['total']:.0f} s")
    for label, numbers in result["fig1"]["states"].items():
        print(f"Fig. 1 {label}: z = {numbers['z']:.2f}, <SK>(qD<1) = "
              f"{numbers['SK_mean_qD_below_1']:.2f}, "
              f"K_fit/K(γ) = {numbers['K_fit_over_K_gamma']:.2f}, "
              f"ξ/D = {numbers['xi_over_D_fixed_K']:.2f}")
    f3 = result["fig3"]
    print(f"shear: τ/γ = {result['shear_state']['tau_over_gamma']:.3f}; cut ratio measured "
          f"{f3['ratio_measured']:.2f} (cuts), {f3['ratio_flat']:.2f} (flat cuts), "
          f"{f3['ratio_grid_fit_qD_below_2']:.2f} (grid fit), "
          f"((γ+τ)/(γ−τ))² = {f3['ratio_theory']:.3f}, "
          f"1+4τ/γ = {f3['ratio_linear']:.3f}")
    print(result["table"]["markdown"])
    print(f"wrote {out}/fig1..4 PNGs, table.md and paper_figures.json")
    return result


if __name__ == "__main__":
    try:
        main()
    except (ConfigError, PackingError) as exc:
        sys.exit(f"paper_figures: {exc}")
