"""Benchmark of simulated packings (photoforce.packing): speed, balance, z(Γ/A), τ/Γ(ε).

    python pipelines/bench_packing.py [--n 1024] [--out out/bench_packing.json]

Prints three tables and writes them as JSON:

1. wall time to make N-grain packings: frictionless at Γ/A = 1e-3 and 1e-5, frictional
   (μ = 0.5) at 1e-3, and the ~120-grain walled frictional biax the sample data use; with
   the measured pressure, z, rattlers, balance residual and Coulomb ratio max |f_t|/(μ f_n);
2. z of the non-rattlers against Γ/A (frictionless; isostatic z = 4 as Γ/A → 0);
3. τ/Γ and (Σyy − Σxx)/Γ of the whole packing against the pure-shear strain ε at
   constant area (y compressed, x dilated), applied
   quasi-statically (steps of ``--shear-step``, re-minimised after each) or in one affine
   step from the isotropic packing (then re-minimised); NaN where the packing unjammed.

Simulation units: small diameter 1, contact stiffness 1, pressure Γ/A (see the module).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from photoforce.io import write_json
from photoforce.packing import PackingError, jammed_packing, shear_packing

STRAINS = (1e-5, 3e-5, 1e-4, 3e-4, 1e-3)


def describe(p, seconds: float) -> dict:
    c = p.contacts
    coulomb = float((np.abs(c["f_t"]) / (p.friction * c["f_n"])).max()) if p.friction else 0.0
    return {"n": len(p.grains), "seconds": round(seconds, 2), "pressure": p.pressure,
            "z": p.z, "rattlers": p.n_rattlers, "residual": p.residual, "coulomb": coulomb,
            "walls": not p.periodic, "friction": p.friction}


def timed(label, rows, *args, **kwargs):
    start = time.perf_counter()
    p = jammed_packing(*args, **kwargs)
    rows.append({"case": label, **describe(p, time.perf_counter() - start)})
    r = rows[-1]
    print(f"{label:<34} {r['seconds']:8.2f} {r['pressure']:10.4g} {r['z']:7.3f} "
          f"{r['rattlers']:5d} {r['residual']:9.1e} {r['coulomb']:7.3f}", flush=True)
    return p


def _shear_row(p) -> dict:
    return {"strain": p.strain, "pressure": p.pressure, "tau_over_gamma": p.tau / p.gamma,
            "normal_difference": (p.stress[1, 1] - p.stress[0, 0]) / p.gamma, "z": p.z}


def shear_curve(base, strains, step):
    """τ/Γ at each strain of ``strains``, sheared from ``base`` in steps of at most ``step``.

    A relaxation that fails (the packing unjams) ends the curve with NaN rows.
    """
    rows, p = [], base
    for target in strains:
        remaining = (1 + target) / (1 + p.strain) - 1
        try:
            p = shear_packing(p, remaining, steps=max(1, int(round(remaining / step))))
        except PackingError as exc:
            rows += [{"strain": e, "tau_over_gamma": np.nan, "normal_difference": np.nan,
                      "error": str(exc)} for e in strains[len(rows):]]
            break
        rows.append(_shear_row(p))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1024, help="grains in the big packings")
    parser.add_argument("--shear-n", type=int, default=256, help="grains in the shear runs")
    parser.add_argument("--shear-step", type=float, default=1e-5, help="quasi-static step")
    parser.add_argument("--out", type=Path, default=Path("out/bench_packing.json"))
    args = parser.parse_args(argv)
    n = args.n

    print(f"{'packing':<34} {'time (s)':>8} {'Γ/A':>10} {'z':>7} {'ratt':>5} "
          f"{'balance':>9} {'|ft|/μfn':>7}")
    timing: list[dict] = []
    low = timed(f"N={n} frictionless Γ/A=1e-5", timing, n, 1e-5)
    high = timed(f"N={n} frictionless Γ/A=1e-3", timing, n, 1e-3)
    timed(f"N={n} frictional μ=0.5 Γ/A=1e-3", timing, n, 1e-3, friction=0.5)
    timed("N=120 walled frictional μ=0.5 (1.2)", timing, 120, 1e-3, friction=0.5,
          walls=True, size_ratio=1.2, large_fraction=0.2)

    print(f"\nz against Γ/A (N={n}, frictionless, periodic; isostatic z = 4: N_c = 2N' for N'"
          " non-rattlers with Lx, Ly free)")
    print(f"{'Γ/A':>8} {'z':>7} {'z-4':>8} {'ratt':>5} {'time (s)':>8}")
    z_table = []
    for pressure in (1e-5, 3e-5, 1e-4, 3e-4, 1e-3):
        start = time.perf_counter()
        p = {1e-5: low, 1e-3: high}.get(pressure) or jammed_packing(n, pressure)
        seconds = time.perf_counter() - start
        z_table.append({"pressure": pressure, "z": p.z, "rattlers": p.n_rattlers,
                        "seconds": seconds})
        print(f"{pressure:8.0e} {p.z:7.3f} {p.z - 4:8.3f} {p.n_rattlers:5d} {seconds:8.2f}",
              flush=True)

    shear: dict[str, list] = {}
    runs = [("quasi-static", args.shear_step, "frictionless Γ/A=1e-3", 1e-3, 0.0),
            ("quasi-static", args.shear_step, "μ=0.5 Γ/A=1e-3", 1e-3, 0.5),
            ("single-step", None, "frictionless Γ/A=1e-3", 1e-3, 0.0),
            ("single-step", None, "frictionless Γ/A=1e-4", 1e-4, 0.0),
            ("single-step", None, "frictionless Γ/A=1e-5", 1e-5, 0.0),
            ("single-step", None, "μ=0.5 Γ/A=1e-3", 1e-3, 0.5)]
    print(f"\nτ/Γ against pure-shear strain ε (N={args.shear_n}; quasi-static: steps of "
          f"{args.shear_step:g}; single-step: one affine step, then re-minimised)")
    print(f"{'protocol':<13}{'case':<23}{'':<12}{'ε=0':>8}"
          + "".join(f"{e:>8.0e}" for e in STRAINS))
    for kind, step, label, pressure, mu in runs:
        base = jammed_packing(args.shear_n, pressure, friction=mu, seed=2)
        if step:
            rows = shear_curve(base, STRAINS, step)
        else:
            rows = [shear_curve(base, [e], 1.0)[0] for e in STRAINS]
        rows = [_shear_row(base)] + rows
        shear[f"{kind} {label}"] = rows
        for key, name in (("tau_over_gamma", "τ/Γ"), ("normal_difference", "(Σyy-Σxx)/Γ")):
            print(f"{kind:<13}{label:<23}{name:<12}"
                  + "".join(f"{r[key]:8.3f}" for r in rows), flush=True)

    write_json(args.out, {"timing": timing, "z_vs_pressure": z_table, "shear": shear,
                          "units": "small diameter 1, stiffness 1, pressure = Gamma/A"})
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
