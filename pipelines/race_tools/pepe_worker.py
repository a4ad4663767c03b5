"""pepe's side of the race; runs *inside pepe's own virtual environment* (``pepe_env.md``).

It imports only numpy and pepe (pepe-granular), so photoforce need not be installed
there. ``pipelines/race.py`` calls it as a subprocess::

    /tmp/pepe-venv/bin/python pipelines/race_tools/pepe_worker.py serve

``serve`` reads jobs ``MODE IN OUT`` (one a line) from standard input and answers
``done`` for each, so numba compiles pepe's kernels once per race; a job can also be
given on the command line (``pepe_worker.py MODE [IN] OUT``).

Modes
-----
``check``
    pepe's own synthetic round trip, as in its test
    ``pepe/test/test_synthetic_force_solve.py`` (5 disks of r ≈ 175 px in a cross-shaped
    channel, fSigma = 100, 1e4 px/m; ``initialForceSolve`` then ``forceOptimize`` with
    the test's settings, from flat 0.1 N starts). The scene, settings and tolerances
    are read from the installed test's source at run time (none are copied here).
    Writes, per particle, the true and fitted (F, α, β) and whether each of the
    test's three tolerance checks passes.
``render``
    Draws frames with pepe's generator ``genSyntheticResponse`` (dark field), summed
    over the grains and clipped as in pepe's test (``np.abs``).
``fit``
    ``forceOptimize`` (and, for the ``own`` variant, ``initialForceSolve``) on the
    chosen grains of each frame at every budget; times per grain in CPU seconds
    (``time.process_time``) and wall seconds (``time.perf_counter``). Numba compiles
    on a warm-up fit that is not timed. Once a fit uses fewer evaluations than its
    smallest stage cap, every stage ended on its own tolerance, so the larger budgets
    (deterministic Nelder–Mead) reuse that result and its time (``same_as_budget``).

Conventions (checked in ``race.py --check-conventions``): pepe's centres are [y, x];
its (F, α, β_p) are photoforce's β = π/2 − β_p, f_n = F cos α, f_t = −F sin α.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

# The settings of pepe's own example (test_synthetic_force_solve.py and the notebook
# fake_solve_test.ipynb), for r ≈ 175 px disks: three Nelder–Mead stages.
STAGES = [["f"], ["f", "a"], ["a"]]
STAGE_SHARE = (0.25, 0.5, 0.25)  # the example's maxEvals [100, 200, 100], scaled to a budget


def stage_evals(budget: int) -> list[int]:
    """A total budget of objective evaluations split over the three stages."""
    return [max(int(round(budget * s)), 1) for s in STAGE_SHARE]


def _test_values() -> dict:
    """The scene, settings and tolerances of pepe's own (disabled) synthetic test, read
    from the installed pepe's source at run time: its assignments, in order."""
    import ast
    import inspect

    from pepe.preprocess import crossMask
    from pepe.test import test_synthetic_force_solve as test

    func = ast.parse(inspect.getsource(test.test_synthetic_force_solve_brightfield)).body[0]
    values = {"np": np, "crossMask": crossMask}
    for node in func.body:
        if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            name = node.targets[0].id
            if name in ("photoelasticChannel", "compositeImage"):
                continue
            try:
                values[name] = eval(compile(ast.Expression(node.value), "pepe test", "eval"),
                                    values)
            except Exception:  # noqa: BLE001 - a step of the test that is not a value
                continue
    return values


def check(out_path: str) -> None:
    """pepe's synthetic round trip, with its own test's scene, settings and tolerances."""
    from pepe.analysis import forceOptimize, initialForceSolve
    from pepe.simulate import genSyntheticResponse
    from pepe.utils import preserveOrderSort

    t = _test_values()
    f_sigma, px_per_m, bright = t["fSigma"], t["pxPerMeter"], t["brightfield"]
    shape, centers, radii = t["imageShape"], t["centers"], t["radii"]
    forces, betas, alphas = t["forces"], t["betas"], t["alphas"]
    image = np.zeros(shape[:2])
    for k in range(len(centers)):
        image += genSyntheticResponse(np.array(forces[k]), np.array(alphas[k]),
                                      np.array(betas[k]), f_sigma, radii[k], px_per_m, bright,
                                      imageSize=shape[:2], center=centers[k])
    image = np.abs(image)
    cpu, wall = time.process_time(), time.perf_counter()
    f0, a0, b0 = initialForceSolve(image, centers, radii, f_sigma, px_per_m,
                                   t["contactPadding"], t["g2MaskPadding"],
                                   contactMaskRadius=t["contactMaskRadius"],
                                   boundaryMask=t["maskArr"], ignoreBoundary=False)
    rows = []
    for k in range(len(centers)):
        f, b, a, _ = forceOptimize(np.zeros(len(f0[k])) + .1, b0[k], a0[k], radii[k], centers[k],
                                   image, f_sigma, px_per_m, bright, **t["optimizationKwargs"])
        row = {"particle": k, "F_true": list(forces[k]), "alpha_true": list(alphas[k]),
               "beta_true": list(betas[k]), "F": list(map(float, f)),
               "alpha": list(map(float, a)), "beta": list(map(float, b)),
               "n_found": len(f), "n_true": len(forces[k])}
        row["count_ok"] = len(f) == len(forces[k]) and len(a) == len(alphas[k])
        if row["count_ok"]:  # the test's own three checks (signed differences, as written)
            row["force_ok"] = bool(np.all(preserveOrderSort(forces[k], f) - forces[k]
                                          <= t["forceErrorTolerance"]))
            row["beta_ok"] = bool(np.all(preserveOrderSort(betas[k], b, periodic=True)
                                         - betas[k] <= t["betaErrorTolerance"]))
            row["alpha_ok"] = bool(np.all(preserveOrderSort(alphas[k], a, periodic=True)
                                          - alphas[k] <= t["alphaErrorTolerance"]))
        rows.append(row)
    seconds = {"cpu": time.process_time() - cpu, "wall": time.perf_counter() - wall}
    _dump(out_path, {"particles": rows, "seconds_with_compile": seconds})


def render(in_path: str, out_path: str) -> None:
    """Frames drawn by pepe's generator: one image per frame of the input JSON."""
    from pepe.simulate import genSyntheticResponse

    spec = json.loads(open(in_path).read())
    images = {}
    for frame in spec["frames"]:
        shape = tuple(frame["shape"])
        image = np.zeros(shape)
        for g in frame["grains"]:
            if not g["F"]:
                continue
            image += genSyntheticResponse(np.array(g["F"], float), np.array(g["alpha"], float),
                                          np.array(g["beta"], float), spec["f_sigma"],
                                          float(g["r"]), spec["px_per_m"], False,
                                          imageSize=shape, center=np.array(g["center"], float))
        images[frame["name"]] = np.abs(image)
    np.savez_compressed(out_path, **images)


def _crop(image, center, radius, margin=3):
    """The window around one disk, and the centre in it (pepe masks outside the disk)."""
    r0 = max(int(np.floor(center[0] - radius)) - margin, 0)
    c0 = max(int(np.floor(center[1] - radius)) - margin, 0)
    r1 = min(int(np.ceil(center[0] + radius)) + margin + 1, image.shape[0])
    c1 = min(int(np.ceil(center[1] + radius)) + margin + 1, image.shape[1])
    return image[r0:r1, c0:c1], np.array([center[0] - r0, center[1] - c0])


def fit(in_path: str, out_path: str) -> None:
    """forceOptimize on every chosen grain, every budget and variant; times per grain."""
    from pepe.analysis import forceOptimize, initialForceSolve

    data = np.load(in_path, allow_pickle=False)
    spec = json.loads(str(data["spec"]))
    results = []
    warm = False
    for frame in spec["frames"]:
        image = data[frame["name"]].astype(np.float64)
        centers = np.array(frame["centers"], float)  # [y, x]
        radii = np.array(frame["radii"], float)
        s = frame["settings"]
        common = {"method": "nelder", "parametersToFit": STAGES, "useTolerance": False,
                  "forceBounds": tuple(s["force_bounds"]), "imageScaleFactor": 1,
                  "localizeAlphaOptimization": False, "forceBalanceWeighting": .05,
                  "contactMaskRadius": s["contact_mask_radius"],
                  "minForceThreshold": s["min_force"]}
        own = None
        own_seconds = {"cpu": 0.0, "wall": 0.0}
        if "own" in spec["variants"]:
            wall_mask = np.ones(image.shape + (3,), np.uint8)
            for name, pos in frame["walls_px"].items():
                rows, cols = np.arange(image.shape[0]), np.arange(image.shape[1])
                solid = {"left": cols < pos, "right": cols > pos}.get(name)
                if solid is not None:
                    wall_mask[:, solid] = 0
                else:
                    wall_mask[rows < pos if name == "top" else rows > pos, :] = 0
            args = (image, centers, radii, spec["f_sigma"], spec["px_per_m"],
                    s["contact_padding"], s["g2_edge_padding"])
            opts = {"contactMaskRadius": s["contact_mask_radius"], "boundaryMask": wall_mask,
                    "ignoreBoundary": False}
            if not warm:
                initialForceSolve(*args, **opts)
            cpu, wall = time.process_time(), time.perf_counter()
            own = initialForceSolve(*args, **opts)
            # its per-frame cost, shared by every grain of the frame
            own_seconds = {"cpu": (time.process_time() - cpu) / len(radii),
                           "wall": (time.perf_counter() - wall) / len(radii)}
        for g in frame["chosen"]:
            crop, center = _crop(image, centers[g["index"]], radii[g["index"]])
            for variant in spec["variants"]:
                if variant == "given":
                    betas = np.array(g["beta"], float)
                    extra = {"allowAddForces": False, "allowRemoveForces": False}
                else:
                    betas = np.asarray(own[2][g["index"]], float)
                    extra = {"allowAddForces": True, "allowRemoveForces": True}
                if betas.size == 0:
                    for budget in spec["budgets"]:
                        results.append({"frame": frame["name"], "grain": g["id"],
                                        "variant": variant, "budget": budget, "F": [],
                                        "alpha": [], "beta": [], "evals": 0,
                                        "cpu": own_seconds["cpu"], "wall": own_seconds["wall"]})
                    continue
                start = np.full(betas.size, s["start_force"])
                alphas = np.zeros(betas.size)
                call = (radii[g["index"]], center, crop, spec["f_sigma"], spec["px_per_m"], False)
                if not warm:  # numba compiles on the first call: not timed
                    forceOptimize(start, betas, alphas, *call, maxEvals=[5, 5, 5], **common,
                                  **extra)
                    warm = True
                converged = None
                for budget in sorted(spec["budgets"]):
                    if converged is not None:  # Nelder–Mead is deterministic: same answer
                        results.append({**converged, "budget": budget,
                                        "same_as_budget": converged["budget"]})
                        continue
                    cpu, wall = time.process_time(), time.perf_counter()
                    f, b, a, res = forceOptimize(start, betas, alphas, *call,
                                                 maxEvals=stage_evals(budget), **common, **extra)
                    row = {"frame": frame["name"], "grain": g["id"], "variant": variant,
                           "budget": budget, "F": list(map(float, f)),
                           "alpha": list(map(float, a)), "beta": list(map(float, b)),
                           "evals": len(res),
                           "cpu": time.process_time() - cpu + own_seconds["cpu"],
                           "wall": time.perf_counter() - wall + own_seconds["wall"]}
                    results.append(row)
                    if len(res) < min(stage_evals(budget)):
                        # every stage stopped on its own tolerance before its cap, so any
                        # larger budget returns this very result at this cost
                        converged = row
    _dump(out_path, {"results": results})


def _dump(path: str, obj) -> None:
    with open(path, "w") as fh:
        json.dump(obj, fh)


JOBS = {"check": check, "render": render, "fit": fit}


if __name__ == "__main__":
    if sys.argv[1] == "serve":
        for line in sys.stdin:
            mode, *paths = line.split()
            JOBS[mode](*paths)
            print("done", flush=True)
    else:
        JOBS[sys.argv[1]](*sys.argv[2:])
