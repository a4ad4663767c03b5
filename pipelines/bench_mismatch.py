"""Model-mismatch benchmark: force error on images the solver's model did not make.

Frames are rendered by ``photoforce.mismatch`` (5×5 sub-pixel sampling, and one
departure from the solver's camera and physics at a time: gamma, spectral
bandwidth, extinction leak, illumination gradient, finite contact width,
residual birefringence, a defocus PSF, JPEG), then solved three ways: every model
term off (DESIGN.md §3's model, as before the terms existed), the default ("auto":
each term where the frame's calibration grains ask for it, :mod:`photoforce.solve.terms`)
and the matching terms on (the rest off: which term buys what). With ``--geometry
true`` (default) the solver gets the true disks and contacts, so the table measures
the fit alone; ``--geometry detect`` runs the whole frame
(:func:`photoforce.reduce_frame`). Printed per effect and way: contacts above 0.1 of
the median load that are solved (share), median and p95 vector force error |Δf|/|f|
over them, grains flagged, seconds per grain (wall clock), and the terms the default
switched on. Run::

    python pipelines/bench_mismatch.py [--grains 40] [--seeds 2] [--out out/bench_mismatch.json]
                                       [--cases leak,all]  # effects whose name holds one
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from photoforce import solve, truth
from photoforce.api import reduce_frame
from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.io import frame_from_arrays, write_json
from photoforce.mismatch import Effects, render_mismatch
from photoforce.packing import jammed_packing, packing_to_scene

MPP, FS, MU, RADIUS = 1e-4, 200.0, 0.5, 30.0
CASES = {
    "none (5x5 sampling only)": Effects(),
    "gamma 2.2": Effects(gamma=2.2),
    "bandwidth 5 %": Effects(bandwidth=0.05),
    "leak 3 %": Effects(leak=0.03),
    "illumination ±10 %": Effects(illumination=0.2),
    "contact width 4 px": Effects(contact_width=4.0),
    "residual 0.2 fringe": Effects(residual=0.2),
    "defocus PSF": Effects(psf="defocus"),
    "JPEG q85": Effects(jpeg=85),
    "all of them": Effects(gamma=2.2, bandwidth=0.05, leak=0.03, illumination=0.2,
                           contact_width=4.0, residual=0.2, psf="defocus", jpeg=85),
}
#: the model terms that describe each effect (JPEG has none; the 5×5 sampling none either)
MATCHING = {
    "gamma 2.2": ("response",), "bandwidth 5 %": ("bandwidth",), "leak 3 %": ("leak",),
    "illumination ±10 %": ("illumination",), "contact width 4 px": ("contact_width",),
    "residual 0.2 fringe": ("residual",), "defocus PSF": ("blur",),
    "all of them": ("response", "bandwidth", "leak", "illumination", "contact_width", "residual",
                    "blur"),
}
TERMS = ("response", "blur", "bandwidth", "contact_width", "leak", "illumination", "residual")
WAYS = ("off", "auto", "matching")
SCENE = Scene(meters_per_pixel=MPP, fringe_value=FS, friction=MU, blur_px=0.7, walls=True,
              size_classes=(SizeClass("small", RADIUS), SizeClass("large", 1.4 * RADIUS)))


def scenes(n_grains: int, seeds: int):
    """Truth (grains, contacts, shape) per seed: walled frictional packings, 1.5 fringes mean."""
    out = []
    for seed in range(seeds):
        packing = jammed_packing(n_grains, 1e-3, friction=MU, walls=True, seed=seed)
        grains, contacts, info = packing_to_scene(packing, radius_px_small=RADIUS,
                                                  meters_per_pixel=MPP, fringe_value=FS,
                                                  mean_fringes=1.5)
        out.append((grains, contacts, (info["height_px"], info["width_px"])))
    return out


def switches(way: str, effect: str) -> dict:
    """The model-term switches of one way of solving (see the module docstring)."""
    if way == "auto":
        return {}
    on = MATCHING.get(effect, ()) if way == "matching" else ()
    return {t: "on" if t in on else "off" for t in TERMS}


def solve_case(frame, grains, contacts, geometry: str, terms: dict):
    """(grains_out, contacts_out) of one rendered frame."""
    scene = SCENE.replace(solve_settings=terms)
    if geometry == "detect":
        image = frame_from_arrays("mismatch", frame.fringe, frame.particle)
        result = reduce_frame(image, scene)
        return result.grains, result.contacts
    valid = contacts.assign(valid=True)
    return solve.solve_frame(frame.fringe / 255.0, frame.grains, valid, scene,
                             saturated=frame.fringe == 255)


def run(n_grains: int, seeds: int, geometry: str, names: list[str]) -> list[dict]:
    """The table's rows: every way of solving each effect of ``names`` (keys of :data:`CASES`)."""
    cases = scenes(n_grains, seeds)
    rows = []
    for name in names:
        effects = CASES[name]
        frames = [render_mismatch(grains, contacts, SCENE, shape, effects, Camera(), seed=seed)
                  for seed, (grains, contacts, shape) in enumerate(cases)]
        for way in WAYS:
            if way == "matching" and name not in MATCHING:
                continue
            errors, solved, flagged, seconds, n_grains_total, chosen = [], [], 0, 0.0, 0, []
            for frame, (_, contacts, _) in zip(frames, cases, strict=True):
                start = time.perf_counter()
                g_out, c_out = solve_case(frame, frame.grains, contacts, geometry,
                                          switches(way, name))
                seconds += time.perf_counter() - start
                table = truth.compare_forces(g_out, c_out, frame.grains, contacts)
                loaded = table[table["load"] > 0.1]
                solved.append(loaded["solved"].to_numpy())
                errors.append(loaded.loc[loaded["solved"], "error"].to_numpy())
                flagged += int(g_out["flag"].str.contains("poor_fit|not_converged").sum())
                n_grains_total += len(g_out)
                chosen.append(g_out.attrs.get("photometry", {}))
            err = np.concatenate(errors)
            rows.append({
                "effect": name, "way": way, "effects": effects.to_dict(), "geometry": geometry,
                "contacts": int(sum(len(s) for s in solved)),
                "solved_share": float(np.concatenate(solved).mean()),
                "median_error": float(np.median(err)) if err.size else float("nan"),
                "p95_error": float(np.percentile(err, 95)) if err.size else float("nan"),
                "flagged_share": flagged / n_grains_total,
                "seconds_per_grain": seconds / n_grains_total,
                "photometry": chosen,
            })
            print(f"  done {name} / {way}", flush=True)
    return rows


def _terms(row) -> str:
    """The terms switched on per frame, with their fitted values where they have one."""
    out = []
    for ph in row["photometry"]:
        parts = []
        for term in ph.get("terms", []):
            value = {"response": f"γ={ph['gamma']:.2f}", "blur": f"σ={ph['blur_px']:.2f}",
                     "bandwidth": f"w={ph['bandwidth']:.3f}", "leak": f"ℓ={ph['leak']:.3f}",
                     "contact_width": f"a={ph['contact_width_px']:.1f}"}.get(term, term)
            parts.append(value)
        out.append(" ".join(parts) or "-")
    return " | ".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--grains", type=int, default=40)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--geometry", choices=("true", "detect"), default="true")
    parser.add_argument("--out", default="out/bench_mismatch.json")
    parser.add_argument("--cases", default="",
                        help="comma-separated parts of effect names to run (default: all)")
    args = parser.parse_args()
    parts = [p.strip() for p in args.cases.split(",") if p.strip()]
    names = [n for n in CASES if not parts or any(p in n for p in parts)]
    if not names:
        parser.error(f"--cases {args.cases!r} names no effect; effects: {', '.join(CASES)}")
    rows = run(args.grains, args.seeds, args.geometry, names)
    print(f"model mismatch, {args.seeds} frame(s) of {args.grains} disks, r = {RADIUS:g} px, "
          f"geometry {args.geometry}; contacts above 0.1 of the median load")
    print(f"{'effect':26s} {'way':8s} {'contacts':>8s} {'solved':>7s} {'median':>8s} "
          f"{'p95':>8s} {'flagged':>8s} {'s/grain':>8s}  terms on (auto: per frame)")
    for r in rows:
        print(f"{r['effect']:26s} {r['way']:8s} {r['contacts']:8d} {r['solved_share']:7.1%} "
              f"{r['median_error']:8.2%} {r['p95_error']:8.2%} {r['flagged_share']:8.1%} "
              f"{r['seconds_per_grain']:8.3f}  {_terms(r) if r['way'] == 'auto' else ''}")
    write_json(Path(args.out), {"benchmark": "model mismatch", "rows": rows})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
