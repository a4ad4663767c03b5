"""Correlations of experiment-like tables: read and correlate times, known-answer recovery.

    python pipelines/bench_correlate_real.py [--frames 20] [--grains 1800] [--repeat 3]
                                             [--out out/bench_correlate_real.json]

1. A synthetic annular-shear-cell data set (``photoforce.known_fields.annulus_tables``:
   a jittered bidisperse lattice filling a ring 14 D wide, Γ from a field of known
   spectrum plus a radial profile, walls, f_n ≤ 0 rows, Coulomb violations, one frame
   with negative Γ and one that fails QC) is written in PeGS's format; the vectorised
   PeGS reader and ``photoforce correlate`` (a fresh process, interpreter start
   included; 4 states of 5 strain steps, f_n ≤ 0 grains excluded) are timed, best of
   ``--repeat``, wall and CPU time (user + sys: what a shared machine's load does not
   inflate); ξ of each state is compared with the drawn one.
2. Known spectrum S = 1/(1 + ξ²q²) (ξ = D) on the lattice sites inside an annulus
   (r 16–30 D) and a disk (r 24 D), 200 fields each: the largest error of the binned
   S (bins 0.25/D) for 0.5 ≤ qD ≤ 2.5 with the region's own taper, and with the
   bounding square's Hann taper for comparison.

Prints a table and writes the numbers as JSON (atomic).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from photoforce import correlation as co
from photoforce import known_fields as kf
from photoforce import pegs_format
from photoforce import theory as th
from photoforce import windows as wi
from photoforce.io import write_json

MPP = 1.0e-4  # m/px


def _best(function, repeat: int) -> tuple[float, float]:
    """(wall, CPU) seconds of ``function()`` in this process, each the best of ``repeat``."""
    walls, cpus = [], []
    for _ in range(repeat):
        start, cpu = time.perf_counter(), time.process_time()
        function()
        walls.append(time.perf_counter() - start)
        cpus.append(time.process_time() - cpu)
    return min(walls), min(cpus)


def _run_best(command: list[str], repeat: int) -> tuple[float, float]:
    """(wall, CPU user+sys) seconds of a subprocess, each the best of ``repeat`` runs."""
    walls, cpus = [], []
    for _ in range(repeat):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        subprocess.run(command, check=True, capture_output=True)
        walls.append(time.perf_counter() - start)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return min(walls), min(cpus)


def _spectrum(qx, qy):
    return th.s_isotropic(np.hypot(qx, qy), k=1.0, xi=1.0)


def recovery(region: wi.Region, frames: int = 200) -> dict:
    """Largest |binned S / binned truth − 1| for 0.5 <= qD <= 2.5: region taper and square."""
    fields = [g for _, g in kf.field_in_region(region, spacing=1.0, spectrum=_spectrum, seed=1,
                                               frames=frames, mean=5.0,
                                               margin=6.0).groupby("frame")]
    x0, y0, x1, y1 = region.bounds()
    out = {}
    for name, kwargs in (("region_taper", {"region": region}),
                         ("square_hann", {"window": (x0, y0, x1, y1)})):
        sf = co.average_frames([co.structure_factor(g, **kwargs) for g in fields])
        qx, qy = np.meshgrid(sf.qx, sf.qy, indexing="ij")
        true = dataclasses.replace(sf, s=np.where(np.isfinite(sf.s), _spectrum(qx, qy), np.nan))
        got, want = (co.radial_average(f, bin_width=0.25) for f in (sf, true))
        keep = (got["qD"] >= 0.5) & (got["qD"] <= 2.5)
        error = (got["s"] / want["s"] - 1)[keep]
        out[name] = {"max_abs_error": float(np.abs(error).max()),
                     "error_at_lowest_bin": float(error.iloc[0]),
                     "qD_trust": float(sf.q_trust * sf.diameter)}
    out["grains"] = len(fields[0])
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--grains", type=int, default=1800)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", default="out/bench_correlate_real.json")
    args = parser.parse_args(argv)

    grains, contacts, info = kf.annulus_tables(frames=args.frames, grains=args.grains)
    with tempfile.TemporaryDirectory() as tmp:
        folder, corr = Path(tmp) / "pegs", Path(tmp) / "corr"
        pegs_format.write_pegs(folder, grains.assign(x=grains["x"] * MPP, y=grains["y"] * MPP,
                                                     r=grains["r"] * MPP),
                               contacts, meters_per_pixel=MPP)
        read, read_cpu = _best(lambda: pegs_format.read_pegs(*pegs_format.find_pegs_files(folder),
                                                   meters_per_pixel=MPP), args.repeat)
        command = [sys.executable, "-m", "photoforce.cli", "correlate", str(folder), "--out",
                   str(corr), "--meters-per-pixel", str(MPP), "--friction",
                   str(info["friction"]), "--states", "step:5", "--exclude", "nonpositive"]
        correlate, correlate_cpu = _run_best(command, args.repeat)
        plotted, plotted_cpu = _run_best(command + ["--plot"], 1)
        summary = json.loads((corr / "correlation.json").read_text())
        states = []
        for state in summary["states"]:
            numbers = json.loads((corr / state["state"] / "correlation.json").read_text())
            fit = numbers["isotropic_fit_at_K_gamma"]
            states.append({"state": state["state"], "frames": numbers["frames"],
                           "xi_over_drawn": fit["xi"] / (info["xi_px"] * MPP),
                           "xi_err_over_drawn": fit["xi_err"] / (info["xi_px"] * MPP),
                           "fit_status": fit["status"]})
        excluded = summary["excluded_frames"]
    result = {
        "dataset": {**info, "rows": len(contacts)},
        "seconds": {"read_pegs": read, "read_pegs_cpu": read_cpu, "correlate_cli": correlate,
                    "correlate_cli_cpu": correlate_cpu, "correlate_cli_with_plots": plotted,
                    "correlate_cli_with_plots_cpu": plotted_cpu},
        "states": states, "excluded_frames": excluded,
        "recovery": {"annulus_r16-30D": recovery(wi.annulus((0.0, 0.0), 16.0, 30.0)),
                     "disk_r24D": recovery(wi.annulus((0.0, 0.0), 0.0, 24.0))},
    }
    write_json(args.out, result)
    n = f"{args.frames} × {info['grains']} grains"
    print(f"| measurement ({n}, {len(contacts)} contact rows) | value | target |")
    print("|---|---|---|")
    print(f"| read PeGS tables (best of {args.repeat}) | {read:.2f} s wall, {read_cpu:.2f} s CPU "
          "| ≤ 0.5 s |")
    print(f"| photoforce correlate, 4 states, fresh process (best of {args.repeat}) | "
          f"{correlate:.2f} s wall, {correlate_cpu:.2f} s CPU | ≤ 3 s |")
    print(f"| the same with --plot (16 figures) | {plotted:.2f} s wall, {plotted_cpu:.2f} s CPU "
          "| |")
    for s in states:
        print(f"| state {s['state']} ({s['frames']} frames): ξ / drawn ξ | "
              f"{s['xi_over_drawn']:.3f} ± {s['xi_err_over_drawn']:.3f} ({s['fit_status']}) | |")
    print("| excluded | " + "; ".join(f"frame {e['frame']}: {e['reason']}" for e in excluded)
          + " | |")
    for name, rec in result["recovery"].items():
        print(f"| known S, {name} ({rec['grains']} grains, 200 fields): max error "
              f"0.5 ≤ qD ≤ 2.5, region taper / square Hann | "
              f"{100 * rec['region_taper']['max_abs_error']:.1f} % / "
              f"{100 * rec['square_hann']['max_abs_error']:.1f} % | ≤ 5 % |")
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
