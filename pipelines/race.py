"""A fair race of photoforce, pepe and PeGS2: error against run time on the same frames.

Frames (``race_tools/frames.py``): walled frictional jammed packings (r = 30 / 42 px,
μ = 0.5, mean loads 0.3, 1 and 2.5 fringes), each rendered by three sources — pepe's own
generator ``genSyntheticResponse`` (pepe plays at home: its model, no blur, no
noise), photoforce's ``synth.render_frame`` through the default camera, and the
model-mismatch renderer ``photoforce.mismatch.render_mismatch`` with ``frames.MIX`` —
and normalised (background subtracted, gain divided) for every tool. Each tool gets
the true disks and either the **given** true contact angles or its **own** contact
detection, and is run at several budgets:

- photoforce ``solve_frame`` (serial) at the presets fast / balanced / accurate and
  balanced capped at 3 LM iterations; radii as given (no radius-offset fit), the
  source's true blur, levels calibrated from the image as usual. Its time per grain
  is the frame's time (contact finding, calibration and reconciliation included)
  over the grains with ≥ 2 contacts. "own fit" scores each grain's own fit (before
  the network reconciliation that pepe and PeGS do not have).
- pepe ``forceOptimize`` with the settings of its own example (three Nelder–Mead
  stages f / f+α / α splitting the budget 1:2:1, force-balance weight 0.05, bounds
  not tolerances) scaled to the disk size: contact mask radius 50 px → 0.29 r̄,
  contact padding 10 px → 0.057 r̄, image scale 1 (its 0.5 is for r ≈ 175 px; here it
  would leave 15 px disks with truncated radii), forces bounded by (0, 1.5 × the
  frame's largest true force), flat start at the frame's median true force (its
  example: 0.1 N). Budgets: total evaluations. Given contacts: no adding or removing
  of forces; own: ``initialForceSolve`` with the true walls as its boundary mask,
  adding and removing allowed (as recommended). Each grain is cut out of the frame
  (disk + 3 px) before the fit: identical maths, time independent of frame size.
- PeGS2 (Octave, optional): its ``solver_original`` on single grains with its
  diskSolve defaults (LM, TolFun 0.01, scaling 0.5, mask 0.96) at MaxIter budgets
  (Octave's lsqnonlin ignores MaxFunEvals), given contacts, the same flat start
  (``race_tools/pegs_fit.m``, ``pipelines/pegs_env.md``).

Scored on the chosen grains (≥ 2 true contacts) over true contacts above 0.1
fringe: the vector error |f − f_true| / |f_true|, the estimate being the tool's
contact nearest in angle within 0.3 rad (none, or unsolved: "missing", counted as
100 %); median and p95, and how many are ≥ 100 %.
Time: CPU (``time.process_time``; Octave's ``cputime``) and wall seconds per grain,
compile/warm-up excluded. Within a source photoforce runs before and after pepe
(its time is the mean), then PeGS; "×pf" is the CPU time over photoforce balanced's
in the same run. The load average is printed with every source (the machine is
shared). Before racing, pepe's own synthetic round trip (its test scene) is rerun
and scored (``--skip-check`` skips it). Run::

    python pipelines/race.py --out out/race.json          # ~15-20 min on 2 cores

``--photoforce DIR`` races the photoforce package in DIR (e.g. ``git archive HEAD
photoforce | tar -x -C DIR``) instead of the installed, possibly changing, one.

pepe's venv: ``pipelines/pepe_env.md``; PeGS2 in Octave: ``pipelines/pegs_env.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _photoforce_from(argv: list[str]) -> None:
    """``--photoforce DIR``: race the photoforce package in DIR (say, ``git archive`` of a
    commit) instead of the installed one, whose working tree may be mid-change."""
    if "--photoforce" not in argv:
        return
    import importlib.machinery
    import importlib.util

    where = argv[argv.index("--photoforce") + 1]
    spec = importlib.machinery.PathFinder.find_spec("photoforce", [where])
    if spec is None:
        raise SystemExit(f"--photoforce: no photoforce package in {where}")
    module = importlib.util.module_from_spec(spec)
    sys.modules["photoforce"] = module
    spec.loader.exec_module(module)


_photoforce_from(sys.argv)

from race_tools import frames as rf  # noqa: E402

import photoforce  # noqa: E402
from photoforce import solve  # noqa: E402
from photoforce.contacts import find_contacts  # noqa: E402

PF_POINTS = (("fast", "fast", {}), ("balanced it≤3", "balanced", {"max_iter": 3}),
             ("balanced", "balanced", {}), ("accurate", "accurate", {}))
#: pepe's generator samples pixel centres: photoforce is told so (oversample 1), as it
#: is told the true blur; one point keeps its default 2x2 sub-pixel model.
PEPE_SOURCE_POINT = ("balanced, 2x2 model", "balanced", {"oversample": 2})
BLUR = {"pepe": 0.0, "photoforce": rf.CAMERA.blur_px, "mismatch": rf.CAMERA.blur_px}


class Pepe:
    """pepe's worker, one process for the whole race (numba compiles once)."""

    def __init__(self, python: str):
        self.proc = subprocess.Popen([python, str(HERE / "race_tools" / "pepe_worker.py"),
                                      "serve"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True)

    def __call__(self, *job) -> None:
        self.proc.stdin.write(" ".join(map(str, job)) + "\n")
        self.proc.stdin.flush()
        if self.proc.stdout.readline().strip() != "done":
            raise RuntimeError(f"pepe worker failed on {job[0]} (see its traceback above)")

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def load() -> str:
    """The 1, 5 and 15 minute load averages (the machine is shared)."""
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


# --------------------------------------------------------------------------- photoforce
def photoforce_point(frame: rf.Frame, image, source: str, variant: str, preset: str,
                     changes: dict) -> dict:
    """One solve_frame of one frame: errors (reconciled and own fit) and seconds per grain."""
    scene = rf.scene_for(BLUR[source], preset)
    options = solve.solve_options(preset, radius_range=0.0, **changes)
    cpu, wall = time.process_time(), time.perf_counter()
    if variant == "given":
        geometry = frame.contacts.drop(columns=["f_n", "f_t"])
    else:
        geometry = find_contacts(frame.grains, image, scene, walls=frame.walls_px)
    _, out = solve.solve_frame(image, frame.grains, geometry, scene, options=options)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    valid = out[out["valid"].to_numpy(bool)] if "valid" in out else out
    n_fit = int((valid.groupby("i").size() >= 2).sum())
    errs, own = [], []
    for gid in frame.chosen:
        rows = valid[valid["i"] == gid]
        truth = rf.truth_rows(frame, gid)
        errs.append(rf.vector_errors(truth, rows["beta"], rows["f_n"], rows["f_t"]))
        own.append(rf.vector_errors(truth, rows["beta"], rows["f_n_fit"], rows["f_t_fit"]))
    return {"errors": errs, "own": own, "cpu": cpu, "wall": wall, "grains": n_fit}


def photoforce_pass(frames, source, variants) -> dict:
    """Every budget point and variant on every frame of a source; totals per point."""
    out = {}
    sampling = {"oversample": 1} if source == "pepe" else {}
    points = PF_POINTS + ((PEPE_SOURCE_POINT,) if source == "pepe" else ())
    for variant in variants:
        for label, preset, changes in points:
            acc = {"errors": [], "own": [], "cpu": 0.0, "wall": 0.0, "grains": 0,
                   "by_frame": {}, "own_by_frame": {}, "by_grain": {}, "own_by_grain": {}}
            for fr in frames:
                res = photoforce_point(fr, fr.images[source], source, variant, preset,
                                       {**sampling, **changes})
                acc["by_frame"][fr.name] = res["errors"]
                acc["own_by_frame"][fr.name] = res["own"]
                for gid, err, own in zip(fr.chosen, res["errors"], res["own"], strict=True):
                    acc["by_grain"][fr.name, gid] = err
                    acc["own_by_grain"][fr.name, gid] = own
                for key in ("errors", "own", "cpu", "wall", "grains"):
                    acc[key] += res[key]
            out[variant, label] = acc
    return out


# --------------------------------------------------------------------------- pepe
def pepe_settings(frame: rf.Frame) -> dict:
    """pepe's example settings (r ≈ 175 px) scaled to this frame's disks and loads."""
    r_mean = float(frame.grains["r_px"].mean())
    start = frame.force_scale
    return {"contact_mask_radius": int(round(50 / 175 * r_mean)),
            "contact_padding": max(int(round(10 / 175 * r_mean)), 1), "g2_edge_padding": 1,
            "force_bounds": [0.0, 1.5 * frame.force_max], "start_force": start,
            "min_force": 0.01 * start}


def run_pepe(frames, source, variants, budgets, pepe: Pepe, workdir: Path) -> list[dict]:
    """pepe on the chosen grains of every frame (subprocess in pepe's venv)."""
    spec = {"f_sigma": rf.FS, "px_per_m": 1.0 / rf.MPP, "variants": list(variants),
            "budgets": list(budgets), "frames": []}
    arrays = {}
    for fr in frames:
        arrays[fr.name] = fr.images[source]
        grains = fr.grains.set_index("id")
        chosen = []
        for gid in fr.chosen:
            rows = fr.contacts[fr.contacts["i"] == gid]
            chosen.append({"id": gid, "index": int(np.flatnonzero(fr.grains["id"] == gid)[0]),
                           "beta": rf.to_pepe(rows["beta"], rows["f_n"], rows["f_t"])[2].tolist()})
        spec["frames"].append({"name": fr.name, "centers": grains[["y_px", "x_px"]].to_numpy(
            float).tolist(), "radii": grains["r_px"].to_numpy(float).tolist(),
            "walls_px": fr.walls_px, "chosen": chosen, "settings": pepe_settings(fr)})
    src, dst = workdir / f"pepe_in_{source}.npz", workdir / f"pepe_out_{source}.json"
    np.savez(src, spec=json.dumps(spec), **arrays)
    pepe("fit", src, dst)
    return json.loads(dst.read_text())["results"]


def score_peer(frames, results, convert) -> dict:
    """Group a peer's per-grain results by (variant, budget): errors and mean seconds."""
    by_frame = {fr.name: fr for fr in frames}
    out = {}
    for res in results:
        fr = by_frame[res["frame"]]
        beta, f_n, f_t = convert(res)
        key = (res["variant"], res["budget"])
        acc = out.setdefault(key, {"errors": [], "cpu": 0.0, "wall": 0.0, "grains": 0,
                                   "evals": [], "by_frame": {}, "by_grain": {}})
        err = rf.vector_errors(rf.truth_rows(fr, res["grain"]), beta, f_n, f_t)
        acc["errors"].append(err)
        acc["by_frame"].setdefault(fr.name, []).append(err)
        acc["by_grain"][fr.name, res["grain"]] = err
        acc["cpu"] += res["cpu"]
        acc["wall"] += res["wall"]
        acc["grains"] += 1
        acc["evals"].append(res.get("evals", res["budget"]))
    return out


def pepe_convert(res):
    return rf.from_pepe(res["F"], res["alpha"], res["beta"])


# --------------------------------------------------------------------------- PeGS2
def pegs_grains(frames, n_grains) -> list[tuple[rf.Frame, int]]:
    """PeGS's few grains: the first chosen grain of every frame, then the second, …"""
    order = [(k, fr, gid) for fr in frames for k, gid in enumerate(fr.chosen)]
    return [(fr, gid) for _, fr, gid in sorted(order, key=lambda t: t[0])][:n_grains]


def run_pegs(frames, source, n_grains, budgets, octave, pegs_dir, workdir: Path):
    """PeGS2's solver on ``pegs_grains`` (given contacts)."""
    from scipy.io import savemat

    items, meta = [], {}
    for fr, gid in pegs_grains(frames, n_grains):
        g = fr.grains.loc[fr.grains["id"] == gid].iloc[0]
        r = int(np.floor(g["r_px"] + 0.5))  # contactDetect: r = round(r), crop at round(x-r)
        c0 = int(np.floor(g["x_px"] + 1 - r + 0.5)) - 1  # MATLAB's 1-based pixel coordinates
        r0 = int(np.floor(g["y_px"] + 1 - r + 0.5)) - 1
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        crop = fr.images[source][r0:r0 + 2 * r + 1, c0:c0 + 2 * r + 1] * (
            np.hypot(xx, yy) <= r)
        beta = fr.contacts.loc[fr.contacts["i"] == gid, "beta"].to_numpy(float)
        key = len(items) + 1
        meta[key] = (fr.name, gid, beta)
        items.append({"id": key, "crop": crop, "betas": beta[None, :], "rm": r * rf.MPP,
                      "fsigma": rf.FS, "start": fr.force_scale})
    if not items:
        return []
    arr = np.empty(len(items), dtype=[(k, object) for k in items[0]])
    for k, item in enumerate(items):
        arr[k] = tuple(item.values())
    src, dst = workdir / f"pegs_in_{source}.mat", workdir / f"pegs_out_{source}.txt"
    savemat(src, {"grains": arr, "budgets": np.asarray(budgets, float)})
    call = f"pegs_fit('{src}', '{dst}', '{pegs_dir}')"
    subprocess.run([octave, "--no-gui", "--quiet", "--no-window-system", "--eval",
                    f"addpath('{HERE / 'race_tools'}'); {call}"], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    table = pd.read_csv(dst, sep=" ", names=["id", "budget", "k", "F", "alpha", "cpu", "wall"])
    results = []
    for (key, budget), rows in table.groupby(["id", "budget"]):
        name, gid, beta = meta[int(key)]
        results.append({"frame": name, "grain": gid, "variant": "given", "budget": int(budget),
                        "beta": beta, "F": rows["F"].to_numpy(), "alpha": rows["alpha"].to_numpy(),
                        "cpu": float(rows["cpu"].iloc[0]), "wall": float(rows["wall"].iloc[0])})
    return results


def pegs_convert(res):
    return rf.from_pegs(res["beta"], res["F"], res["alpha"])


# --------------------------------------------------------------------------- check
def pepe_check(pepe: Pepe, workdir: Path) -> dict:
    """pepe's own round trip (its test scene and settings), scored here by vector error."""
    dst = workdir / "pepe_check.json"
    pepe("check", dst)
    report = json.loads(dst.read_text())
    errs = []
    for p in report["particles"]:
        beta, f_n, f_t = rf.from_pepe(p["F_true"], p["alpha_true"], p["beta_true"])
        truth = pd.DataFrame({"beta": beta, "f_n": f_n, "f_t": f_t})
        p["vector_errors"] = rf.vector_errors(truth, *pepe_convert(p)).tolist()
        errs.append(np.asarray(p["vector_errors"]))
        ok = p["count_ok"] and p["force_ok"] and p["beta_ok"] and p["alpha_ok"]
        print(f"  particle {p['particle']}: {p['n_found']} of {p['n_true']} forces found, "
              f"test checks {'pass' if ok else 'FAIL'}; vector errors "
              + ", ".join(f"{100 * e:.0f} %" if np.isfinite(e) else "missing"
                          for e in p["vector_errors"]))
    report["summary"] = rf.summary(errs)
    s = report["summary"]
    print(f"  {s['contacts']} contacts: median {100 * s['median']:.1f} %, p95 "
          f"{100 * s['p95']:.0f} %; {report['seconds_with_compile']['cpu']:.0f} s CPU "
          "(numba compile included)")
    return report


def convention_check(frames) -> float:
    """RMS difference of pepe's rendered frame and photoforce's pixel-centre model, over
    pixels more than 1 px inside exactly one disk (pepe adds overlapping disks)."""
    fr = frames[0]
    yy, xx = np.mgrid[:fr.shape[0], :fr.shape[1]]
    inside = np.zeros(fr.shape, int)
    for x, y, r in fr.grains[["x_px", "y_px", "r_px"]].itertuples(index=False):
        inside += np.hypot(xx - x, yy - y) < r - 1
    diff = (fr.images["pepe"] - rf.pixel_centre_model(fr))[inside == 1]
    return float(np.sqrt(np.mean(diff**2)))


# --------------------------------------------------------------------------- tables
def rows_of(source, tool, scored, ref_cpu, own=False, subset=()) -> list[dict]:
    rows = []
    for (variant, budget), acc in scored.items():
        key = "own" if own else "errors"
        stats = rf.summary(acc[key])
        cpu, wall = acc["cpu"] / max(acc["grains"], 1), acc["wall"] / max(acc["grains"], 1)
        row = {"source": source, "tool": tool, "variant": variant, "budget": str(budget),
               **stats, "cpu_s_per_grain": cpu, "wall_s_per_grain": wall,
               "grains": acc["grains"], "cpu_vs_photoforce": cpu / ref_cpu.get(variant, np.nan)}
        frames = acc["own_by_frame" if own else "by_frame"]
        row["by_frame"] = {name: rf.summary(errs) for name, errs in frames.items()}
        grains = acc["own_by_grain" if own else "by_grain"]
        row["on_pegs_grains"] = rf.summary([grains[k] for k in subset if k in grains])
        if "evals" in acc:
            row["evals_median"] = float(np.median(acc["evals"]))
        if "cpu_runs" in acc:
            row["cpu_runs_s_per_grain"] = [c / max(acc["grains"], 1) for c in acc["cpu_runs"]]
        rows.append(row)
    return rows


def print_subset(rows: list[dict], subset) -> None:
    """The tools on PeGS's few grains only (PeGS runs on a subset)."""
    pick = {("photoforce", "balanced"), ("photoforce own fit", "balanced"), ("pepe", "1000"),
            ("pepe", "10000"), ("PeGS2", "200")}
    parts = [f"{r['tool']} {r['budget']} {100 * r['on_pegs_grains']['median']:.2f} % / "
             f"{100 * r['on_pegs_grains']['p95']:.1f} %" for r in rows
             if r["variant"] == "given" and (r["tool"], r["budget"]) in pick]
    n = rows[0]["on_pegs_grains"]["contacts"] if rows else 0
    print(f"  on PeGS's {len(subset)} grains ({n} contacts), given contacts: " + "; ".join(parts))


def print_table(source: str, rows: list[dict]) -> None:
    head = (f"{'tool':18s} {'budget':20s} {'contacts':>8s} {'median':>8s} {'p95':>8s} "
            f"{'missing':>7s} {'≥100%':>6s} {'CPU s/gr':>9s} {'wall s/gr':>9s} {'×pf':>6s}")
    print(f"\n{source}: {rf.SOURCES[source]}")
    for variant in ("given", "own"):
        sub = [r for r in rows if r["variant"] == variant]
        if not sub:
            continue
        print(f"  contacts: {variant}\n  {head}")
        for r in sub:
            budget = r["budget"] + (f" ({r['evals_median']:.0f})" if "evals_median" in r else "")
            print(f"  {r['tool']:18s} {budget:20s} {r['contacts']:8d} {100 * r['median']:7.2f}% "
                  f"{100 * r['p95']:7.1f}% {r['missing']:7d} {r['at_least_100pct']:6d} "
                  f"{r['cpu_s_per_grain']:9.3f} {r['wall_s_per_grain']:9.3f} "
                  f"{r['cpu_vs_photoforce']:6.1f}")


MD_POINTS = {"photoforce": ("fast", "balanced", "accurate"), "photoforce own fit": ("balanced",),
             "pepe": ("100", "1000", "10000"), "PeGS2": ("200",)}


def markdown(report: dict) -> str:
    """The README's race table: per source, the main budget points, both variants."""
    def cell(r):
        if r is None:
            return "– | – | –"
        p95 = 100 * r["p95"]
        return (f"{100 * r['median']:.2f} % / {p95:.{1 if p95 < 10 else 0}f} % | "
                f"{r['cpu_s_per_grain']:.3f} | {r['cpu_vs_photoforce']:.1f}×")

    lines = ["| source | tool, budget | given contacts: median / p95 | CPU s/grain | × pf "
             "| own detection: median / p95 | CPU s/grain | × pf |", "|" + "---|" * 8]
    for source in report["sources"]:
        rows = {(r["tool"], r["budget"], r["variant"]): r for r in report["rows"]
                if r["source"] == source}
        for tool, budgets in MD_POINTS.items():
            for budget in budgets:
                given, own = rows.get((tool, budget, "given")), rows.get((tool, budget, "own"))
                if given or own:
                    n = (given or own)["contacts"]
                    lines.append(f"| {source} ({n}) | {tool} {budget} | {cell(given)} | "
                                 f"{cell(own)} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/race.json")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--packing", type=int, default=24, help="grains per packing")
    ap.add_argument("--chosen", type=int, default=4, help="grains scored per frame")
    ap.add_argument("--sources", default="pepe,photoforce,mismatch")
    ap.add_argument("--variants", default="given,own")
    ap.add_argument("--budgets", default="100,300,1000,3000,10000", help="pepe evaluations")
    ap.add_argument("--python", default="/tmp/pepe-venv/bin/python", help="pepe venv's python")
    ap.add_argument("--octave", default="octave")
    ap.add_argument("--pegs-dir", default="/tmp/pegs2", help="PeGS2's fetched copy")
    ap.add_argument("--pegs-grains", type=int, default=3, help="per source; 0: no PeGS")
    ap.add_argument("--pegs-budgets", default="1,200", help="PeGS MaxIter (default 200)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-check", action="store_true")
    ap.add_argument("--photoforce", default=None, help="folder holding the photoforce to race")
    ap.add_argument("--markdown", metavar="JSON", help="print the README table of a race")
    args = ap.parse_args(argv)
    if args.markdown:
        print(markdown(json.loads(Path(args.markdown).read_text())))
        return
    sources, variants = args.sources.split(","), args.variants.split(",")
    budgets = [int(b) for b in args.budgets.split(",")]
    pegs_budgets = [int(b) for b in args.pegs_budgets.split(",")]
    pegs_ok = args.pegs_grains > 0 and shutil.which(args.octave) and Path(args.pegs_dir).is_dir()
    if args.pegs_grains > 0 and not pegs_ok:
        print(f"PeGS skipped: no {args.octave} or no {args.pegs_dir} (pipelines/pegs_env.md)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"photoforce from {Path(photoforce.__file__).parent}")
    report = {"args": vars(args), "load_start": load(), "sources": rf.SOURCES,
              "photoforce": str(Path(photoforce.__file__).parent),
              "mix": rf.MIX.to_dict(), "rows": []}
    started = time.perf_counter()
    pepe = Pepe(args.python)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if not args.skip_check:
            print("pepe's own synthetic round trip (its test scene, settings and checks):")
            report["pepe_check"] = pepe_check(pepe, work)
        frames = rf.make_frames(args.frames, args.packing, args.chosen, args.seed)
        spec = work / "render.json"
        spec.write_text(json.dumps(rf.pepe_render_spec(frames)))
        pepe("render", spec, work / "pepe_frames.npz")
        pepe_images = np.load(work / "pepe_frames.npz")
        for k, fr in enumerate(frames):
            fr.images = {"pepe": pepe_images[fr.name],
                         "photoforce": rf.render_photoforce(fr, args.seed + k),
                         "mismatch": rf.render_mix(fr, args.seed + k)}
        rms = convention_check(frames)
        report["pepe_render_vs_photoforce_pixel_centres_rms"] = rms
        n_chosen = sum(len(fr.chosen) for fr in frames)
        print(f"\n{len(frames)} frames of {args.packing} grains, {n_chosen} scored grains; pepe's "
              f"renderer vs photoforce's pixel-centre model: RMS {rms:.1e} (conventions)")
        for source in sources:
            print(f"\n[{source}] load average {load()}", flush=True)
            before = photoforce_pass(frames, source, variants)
            results = run_pepe(frames, source, variants, budgets, pepe, work)
            scored = score_peer(frames, results, pepe_convert)
            after = photoforce_pass(frames, source, variants)
            for key, acc in before.items():  # photoforce timed before and after pepe
                acc["cpu_runs"] = [acc["cpu"], after[key]["cpu"]]
                acc["cpu"] = 0.5 * (acc["cpu"] + after[key]["cpu"])
                acc["wall"] = 0.5 * (acc["wall"] + after[key]["wall"])
            ref = {v: before[v, "balanced"]["cpu"] / max(before[v, "balanced"]["grains"], 1)
                   for v in variants}
            subset = [(fr.name, gid) for fr, gid in pegs_grains(frames, args.pegs_grains)]
            rows = rows_of(source, "photoforce", before, ref, subset=subset)
            rows += rows_of(source, "photoforce own fit", before, ref, own=True, subset=subset)
            rows += rows_of(source, "pepe", scored, ref, subset=subset)
            if pegs_ok and "given" in variants:
                pegs = run_pegs(frames, source, args.pegs_grains, pegs_budgets, args.octave,
                                args.pegs_dir, work)
                rows += rows_of(source, "PeGS2", score_peer(frames, pegs, pegs_convert), ref,
                                subset=subset)
            print_table(source, rows)
            if pegs_ok:
                print_subset(rows, subset)
            print(f"  load average after: {load()}; {time.perf_counter() - started:.0f} s so far")
            report["rows"] += rows
    pepe.close()
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    report["load_end"] = load()
    report["wall_seconds"] = time.perf_counter() - started
    report["cpu_seconds"] = time.process_time() + children.ru_utime + children.ru_stime
    out.write_text(json.dumps(report, indent=2, default=float) + "\n")
    print(f"\nrace took {report['wall_seconds'] / 60:.1f} min wall, "
          f"{report['cpu_seconds'] / 60:.1f} min CPU (pepe and Octave included); "
          f"load average {report['load_end']}; wrote {out}")


if __name__ == "__main__":
    main()
