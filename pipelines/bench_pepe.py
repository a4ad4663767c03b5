"""photoforce and pepe side by side: same grains, same saved images, error and time.

The frames come from ``pipelines/bench_solve.py --save-frames DIR`` (.npz: fringe
image as full-scale fractions, grains, true contacts). pepe (pepe-granular) lives
in its own virtual environment (``pipelines/pepe_env.md``); this script runs
itself there as a subprocess (``--worker``, which imports only numpy and pepe)
and photoforce here, and compares, on the grains with ≥ 2 contacts:

- pepe "defaults", as its users run it: ``initialForceSolve`` (its own contact
  finding and G² start) then ``forceOptimize`` with its defaults (Nelder–Mead,
  300 evaluations);
- pepe "best": ``forceOptimize`` started from the true contact angles and
  directions and the true forces ±30 % (uniform, fixed seed);
- photoforce ``solve_frame`` with the scene's preset (levels calibrated from the
  image, serial; time per grain = frame time / grains with ≥ 2 contacts; timed
  before and after pepe, the mean used: the machine is shared and its speed
  drifts).

Conventions: pepe's (F, α, β_p) is photoforce's β = π/2 − β_p, f_n = F cos α,
f_t = −F sin α (checked against pepe's ``genSyntheticResponse``); pepe's fSigma
is photoforce's fringe value (N/m). A true contact that pepe does not report
(no pepe contact within 0.3 rad) counts as 100 % error. pepe's time per grain
includes its share of ``initialForceSolve`` and excludes numba compilation
(one warm-up grain first). Times are CPU seconds (``time.process_time``, all
threads of the process: pepe's numba loops may use several), since the machine
is shared. Quirks not corrected (as its users get them): its
balance penalty swaps α and β, its α bounds (±0.1 rad tolerance) barely fit
directions, and its model has no blur or sub-pixel averaging. Run::

    python pipelines/bench_pepe.py --frames out/bench_frames --python /tmp/pepe-venv/bin/python
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def worker(paths, out_path, recipe, max_grains, seed):
    """pepe side (runs in the pepe venv): fit the selected grains of each frame."""
    from pepe.analysis import forceOptimize, initialForceSolve

    rng = np.random.default_rng(seed)
    results = []
    for path in paths:
        d = np.load(path)
        image = d["image"].astype(np.float64)
        grains, contacts = d["grains"], d["contacts"]
        ppm = 1.0 / float(d["meters_per_pixel"])
        fs = float(d["fringe_value"])
        centers = np.ascontiguousarray(grains[:, [2, 1]], dtype=np.float64)
        radii = grains[:, 3].astype(np.float64)
        ids = grains[:, 0].astype(int)
        counts = {g: int((contacts[:, 1] == g).sum()) for g in ids}
        chosen = [k for k, g in enumerate(ids) if counts[g] >= 2][:max_grains]
        share = 0.0
        if recipe == "defaults":
            start = time.process_time()
            f0, a0, b0 = initialForceSolve(image, centers, radii, fs, ppm)
            share = (time.process_time() - start) / len(ids)
        warm = False
        for k in chosen:
            rows = contacts[contacts[:, 1] == ids[k]]
            if recipe == "defaults":
                forces, betas, alphas = (np.asarray(v[k], dtype=float) for v in (f0, b0, a0))
            else:
                f_n, f_t = rows[:, 4], rows[:, 5]
                betas = np.pi / 2 - rows[:, 3]
                alphas = np.arctan2(-f_t, f_n)
                forces = np.hypot(f_n, f_t) * (1 + rng.uniform(-0.3, 0.3, len(rows)))
            if len(forces) == 0:
                results.append({"frame": str(path), "grain": int(ids[k]), "seconds": share,
                                "F": [], "alpha": [], "beta": []})
                continue
            if not warm:  # numba compiles on the first call
                forceOptimize(forces, betas, alphas, radii[k], centers[k], image, fs, ppm, False)
                warm = True
            start = time.process_time()
            out = forceOptimize(forces, betas, alphas, radii[k], centers[k], image, fs, ppm,
                                False)
            seconds = time.process_time() - start + share
            results.append({"frame": str(path), "grain": int(ids[k]), "seconds": seconds,
                            "F": np.asarray(out[0], float).tolist(),
                            "beta": np.asarray(out[1], float).tolist(),
                            "alpha": np.asarray(out[2], float).tolist()})
    Path(out_path).write_text(json.dumps(results))


def pepe_errors(results, frames):
    """Relative force-vector errors per true contact (above 0.1 fringe) of pepe's fits."""
    from photoforce import photoelastic as pe

    errs, seconds = [], []
    for res in results:
        d = frames[res["frame"]]
        contacts, grains = d["contacts"], d["grains"]
        r = grains[grains[:, 0] == res["grain"], 3][0] * float(d["meters_per_pixel"])
        rows = contacts[contacts[:, 1] == res["grain"]]
        beta_fit = np.pi / 2 - np.asarray(res["beta"])
        fit = np.column_stack((np.asarray(res["F"]) * np.cos(res["alpha"]),
                               -np.asarray(res["F"]) * np.sin(res["alpha"])))
        seconds.append(res["seconds"])
        for beta, f_n, f_t in rows[:, 3:6]:
            size = np.hypot(f_n, f_t)
            if pe.fringe_number(size, 2 * r, float(d["fringe_value"])) <= 0.1:
                continue
            if len(beta_fit) == 0:
                errs.append(1.0)
                continue
            gap = np.abs(np.angle(np.exp(1j * (beta_fit - beta))))
            k = int(np.argmin(gap))
            if gap[k] > 0.3:
                errs.append(1.0)
                continue
            # compare force vectors in the lab frame at each side's own contact angle
            true = _vector(beta, f_n, f_t)
            got = _vector(beta_fit[k], *fit[k])
            errs.append(float(np.hypot(*(got - true)) / size))
    return np.array(errs), np.array(seconds)


def _vector(beta, f_n, f_t):
    c, s = np.cos(beta), np.sin(beta)
    return np.array([-f_n * c - f_t * s, -f_n * s + f_t * c])


def photoforce_errors(paths, max_grains, preset):
    """photoforce on the same frames; errors on the same grains' contacts, time per grain."""
    import pandas as pd

    from photoforce import photoelastic as pe
    from photoforce import solve
    from photoforce.config import Scene, SizeClass

    errs, total, n = [], 0.0, 0
    for path in paths:
        d = np.load(path)
        g = pd.DataFrame(d["grains"], columns=["id", "x_px", "y_px", "r_px"])
        g["id"] = g["id"].astype(int)
        mpp = float(d["meters_per_pixel"])
        for col in ("x", "y", "r"):
            g[col] = g[f"{col}_px"] * mpp
        c = pd.DataFrame(d["contacts"], columns=["contact_id", "i", "j", "beta", "f_n", "f_t"])
        for col in ("contact_id", "i", "j"):
            c[col] = c[col].astype(int)
        c["wall"] = np.where(c["j"] < 0, "left", "")
        scene = Scene(meters_per_pixel=mpp, fringe_value=float(d["fringe_value"]),
                      friction=0.5, blur_px=float(d["blur_px"]), preset=preset,
                      size_classes=(SizeClass("small", float(g["r_px"].min())),))
        start = time.process_time()
        # True geometry, as pepe gets: no radius-offset fit.
        g_out, c_out = solve.solve_frame(d["image"], g, c.drop(columns=["f_n", "f_t"]), scene,
                                         options=solve.solve_options(scene, radius_range=0.0))
        total += time.process_time() - start
        counts = c.groupby("i").size()
        n += int((counts >= 2).sum())
        chosen = [gid for gid in g["id"] if counts.get(gid, 0) >= 2][:max_grains]
        for gid in chosen:
            rows = c["i"] == gid
            r = g.loc[g["id"] == gid, "r"].iloc[0]
            for k in np.flatnonzero(rows):
                size = np.hypot(c["f_n"][k], c["f_t"][k])
                if pe.fringe_number(size, 2 * r, scene.fringe_value) <= 0.1:
                    continue
                if not c_out["solved"][k]:
                    errs.append(1.0)
                    continue
                true = _vector(c["beta"][k], c["f_n"][k], c["f_t"][k])
                got = _vector(c["beta"][k], c_out["f_n"][k], c_out["f_t"][k])
                errs.append(float(np.hypot(*(got - true)) / size))
    return np.array(errs), total / max(n, 1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="out/bench_frames")
    ap.add_argument("--python", default="/tmp/pepe-venv/bin/python", help="pepe venv's python")
    ap.add_argument("--max-grains", type=int, default=12, help="grains per frame compared")
    ap.add_argument("--preset", default="balanced")
    ap.add_argument("--out", default="out/bench_pepe.json")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=3000.0, help="seconds per pepe recipe")
    ap.add_argument("--reuse", action="store_true",
                    help="reuse pepe's results (out/pepe_*.json) from an earlier run")
    ap.add_argument("--worker", nargs=2, metavar=("RECIPE", "OUT_JSON"), help=argparse.SUPPRESS)
    ap.add_argument("paths", nargs="*", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        recipe, out_json = args.worker
        worker(args.paths, out_json, recipe, args.max_grains, args.seed)
        return
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    report = {"args": vars(args), "rows": []}
    for camera in ("noise-free", "realistic"):
        paths = sorted(str(p) for p in Path(args.frames).glob(f"frame_{camera}_*.npz"))
        if not paths:
            continue
        frames = {p: np.load(p) for p in paths}
        pf_err, pf_before = photoforce_errors(paths, args.max_grains, args.preset)
        rows = []
        for recipe in ("defaults", "best"):
            tmp = out.with_name(f"pepe_{camera}_{recipe}.json")
            cmd = [args.python, __file__, "--worker", recipe, str(tmp),
                   "--max-grains", str(args.max_grains), "--seed", str(args.seed), *paths]
            try:
                if not (args.reuse and tmp.exists()):
                    subprocess.run(cmd, check=True, timeout=args.timeout)
            except (subprocess.SubprocessError, OSError) as exc:
                print(f"pepe {recipe} on {camera}: failed ({exc})", file=sys.stderr)
                continue
            err, sec = pepe_errors(json.loads(tmp.read_text()), frames)
            rows.append((f"pepe {recipe}", err, float(np.mean(sec))))
        # photoforce timed again after pepe: the mean brackets pepe's run in time, so a
        # drift of this shared machine's speed does not bias the ratio.
        _, pf_after = photoforce_errors(paths, args.max_grains, args.preset)
        pf_sec = 0.5 * (pf_before + pf_after)
        rows.insert(0, ("photoforce " + args.preset, pf_err, pf_sec))
        print(f"photoforce {camera}: {pf_before:.3f} s/grain before pepe, {pf_after:.3f} after")
        print(f"\n{camera}: {len(paths)} frames, ≤ {args.max_grains} grains each")
        print(f"{'method':22s} {'contacts':>8s} {'median':>8s} {'p95':>8s} {'s/grain':>8s} "
              f"{'time ratio':>10s}")
        for name, err, sec in rows:
            ratio = sec / pf_sec
            print(f"{name:22s} {err.size:8d} {100 * np.median(err):7.2f}% "
                  f"{100 * np.percentile(err, 95):7.1f}% {sec:8.3f} {ratio:9.1f}×")
            report["rows"].append({"camera": camera, "method": name, "contacts": int(err.size),
                                   "median_rel_err": float(np.median(err)),
                                   "p95_rel_err": float(np.percentile(err, 95)),
                                   "seconds_per_grain": sec, "time_vs_photoforce": ratio,
                                   **({"photoforce_before_after": [pf_before, pf_after]}
                                      if name.startswith("photoforce") else {})})
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
