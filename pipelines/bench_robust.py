"""Robustness sweep: force error, recall and flags at the edges of the operating range.

    python pipelines/bench_robust.py [--grains 60] [--axis noise] [--out out/bench_robust.json]

Walled jammed packings rendered by the independent renderer
(``photoforce.mismatch``, 5×5 sub-pixel sampling, no other departure) and reduced
from the image (:func:`photoforce.reduce_frame`: detection, contacts, forces),
sweeping one axis at a time from a middle case (r = 30 px, 1.5 fringes mean,
μ = 0.5, read noise 0.002):

- read noise σ of full scale: 0 … 0.12, in the fringe and the particle image alike
  (the renderer's particle image is noise-free: the same read noise is added to it);
- mean fringe order: 0.5 … 20, frictionless and μ = 0.5;
- small-disk radius: 12 … 80 px.

Per case: disk recall (detected disks matched to true ones), the share of
loaded true contacts (above 0.1 of the median load) that are solved, median
and p95 vector force error over those, the share of grains flagged, and
**wrong unflagged**: solved loaded contacts whose force is off by more than 5 %
(a cliff shows as a jump; a trusted wrong force must not happen anywhere); and
whether the reported standard errors are honest: the median of |f − f_true| / σ over
the solved loaded contacts (1.18 for honest errors, μ > 0; 0.67 frictionless) with the
frame's ``error_scale`` they include, and how many wrong unflagged forces are off by more
than 3 of their σ too (the rest, its error bar says, can be 5 % off).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from photoforce import quality, truth
from photoforce.api import reduce_frame
from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.errors import InputError
from photoforce.io import frame_from_arrays, write_json
from photoforce.mismatch import Effects, render_mismatch
from photoforce.packing import jammed_packing, packing_to_scene

MPP, FS = 1e-4, 200.0
MIDDLE = {"noise": 0.002, "fringes": 1.5, "friction": 0.5, "radius": 30.0}
AXES = {
    "noise": [0.0, 0.01, 0.02, 0.04, 0.08, 0.12],
    "fringes": [0.5, 1.5, 4.0, 8.0, 12.0, 20.0],
    "radius": [12.0, 20.0, 30.0, 50.0, 80.0],
}
WRONG = 0.05  # a solved force off by more than this is a wrong force
BEYOND = 3.0  # … and beyond its reported errors when off by more than this many σ as well


def noisy_particle(particle: np.ndarray, noise: float, seed: int) -> np.ndarray:
    """The renderer's (noise-free) 8-bit particle image with the camera's read noise σ
    (fraction of full scale) added and digitised again: one camera takes both images."""
    rng = np.random.default_rng(seed + 1)
    light = particle / 255.0 + rng.normal(0.0, noise, particle.shape)
    return np.rint(np.clip(light, 0.0, 1.0) * 255).astype(np.uint8)


def case(n_grains: int, noise: float, fringes: float, friction: float, radius: float,
         seed: int) -> dict:
    """Render and reduce one frame; its row of the table."""
    packing = jammed_packing(n_grains, 1e-3, friction=friction, walls=True, seed=seed)
    grains, contacts, info = packing_to_scene(packing, radius_px_small=radius,
                                              meters_per_pixel=MPP, fringe_value=FS,
                                              mean_fringes=fringes)
    camera = Camera(photons=None if noise == 0 else 4000.0, read_noise=noise, blur_px=0.7)
    scene = Scene(meters_per_pixel=MPP, fringe_value=FS, friction=friction, walls=True,
                  blur_px=0.7,
                  size_classes=(SizeClass("small", radius), SizeClass("large", 1.4 * radius)))
    frame = render_mismatch(grains, contacts, scene, (info["height_px"], info["width_px"]),
                            Effects(), camera, seed=seed, walls_px=info["walls_px"])
    particle = noisy_particle(frame.particle, noise, seed)
    row = {"noise": noise, "fringes": fringes, "friction": friction, "radius": radius}
    start = time.perf_counter()
    try:
        result = reduce_frame(frame_from_arrays("sweep", frame.fringe, particle), scene)
    except InputError as exc:
        return {**row, "error": str(exc), "recall": 0.0}
    row["seconds"] = time.perf_counter() - start
    table = truth.compare_forces(result.grains, result.contacts, frame.grains, contacts)
    loaded = table[table["load"] > 0.1]
    errors = loaded.loc[loaded["solved"], "error"].to_numpy()
    z, off = error_over_sigma(result.contacts, loaded)
    matched = truth.grain_match(result.grains, frame.grains)
    return {**row,
            "recall": len(set(matched.values())) / len(frame.grains),
            "solved": float(loaded["solved"].mean()),
            "median_error": float(np.median(errors)) if errors.size else float("nan"),
            "p95_error": float(np.percentile(errors, 95)) if errors.size else float("nan"),
            "flagged": float(result.grains["flag"].str.contains(
                "poor_fit|not_converged|ill_conditioned").mean()),
            "wrong_unflagged": int((errors > WRONG).sum()),
            "wrong_beyond_errors": int(((off > WRONG) & (z > BEYOND)).sum()),
            "error_scale": quality.frame_error_scale(result.grains),
            "z_median": float(np.median(z)) if z.size else float("nan")}


def error_over_sigma(contacts, compared) -> tuple[np.ndarray, np.ndarray]:
    """|f − f_true| / σ of the solved contacts of ``compared``, σ their reported standard
    errors (f_n_err, f_t_err in quadrature per component; honest errors: median 1.18
    frictional, 0.67 frictionless), and their vector errors; rows matched by their
    reconciled force."""
    errs = contacts.loc[contacts["solved"], ["f_n", "f_t", "f_n_err", "f_t_err"]]
    rows = compared[compared["solved"]].merge(errs.drop_duplicates(["f_n", "f_t"]),
                                              on=["f_n", "f_t"], how="left")
    with np.errstate(divide="ignore", invalid="ignore"):
        z_n = (rows["f_n"] - rows["f_n_true"]) ** 2 / rows["f_n_err"] ** 2
        z_t = np.where(rows["f_t_err"] > 0,
                       (rows["f_t"] - rows["f_t_true"]) ** 2 / rows["f_t_err"] ** 2, 0.0)
    z = np.sqrt(z_n + z_t).to_numpy(float)
    keep = np.isfinite(z)
    return z[keep], rows["error"].to_numpy(float)[keep]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grains", type=int, default=60)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--axis", choices=tuple(AXES), action="append",
                        help="sweep only this axis (repeatable; default: all)")
    parser.add_argument("--out", type=Path, default=Path("out/bench_robust.json"))
    args = parser.parse_args()
    rows = []
    for axis in args.axis or AXES:
        for value in AXES[axis]:
            frictions = (0.0, 0.5) if axis == "fringes" else (MIDDLE["friction"],)
            for friction in frictions:
                params = {**MIDDLE, axis: value, "friction": friction}
                rows.append({"axis": axis, **case(args.grains, seed=args.seed, **params)})
                r = rows[-1]
                print(f"{axis:8s} noise {r['noise']:<6g} fringes {r['fringes']:<5g} "
                      f"mu {r['friction']:<4g} r {r['radius']:<4g}: recall {r['recall']:.3f} "
                      + (f"solved {r['solved']:.1%} median {r['median_error']:.2%} "
                         f"p95 {r['p95_error']:.2%} flagged {r['flagged']:.1%} "
                         f"wrong unflagged {r['wrong_unflagged']} "
                         f"(beyond 3σ {r['wrong_beyond_errors']}) "
                         f"|Δf|/σ {r['z_median']:.2f} (scale {r['error_scale']:.2f})"
                         if "error" not in r else
                         f"error: {r['error']}"), flush=True)
    table = pd.DataFrame(rows)
    print(f"\nwrong unflagged forces (> {WRONG:.0%}) in the whole sweep: "
          f"{int(table['wrong_unflagged'].fillna(0).sum())}, of them beyond "
          f"{BEYOND:g} of their standard errors: "
          f"{int(table['wrong_beyond_errors'].fillna(0).sum())}")
    write_json(args.out, {"benchmark": "robustness sweep", "grains": args.grains,
                          "rows": table.to_dict("records")})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
