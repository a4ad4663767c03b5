"""Benchmark of the inverse force solve: error against run time for each preset.

Fixed-seed synthetic set: frictional (μ = 0.5) walled jammed packings
(``photoforce.packing``) rendered by ``photoforce.synth`` with small grains of
radius ``--radius`` px (large 1.4×), forces scaled so that the frames span
0.1 to > 8 fringes, each rendered noise-free (16-bit, no blur) and through the
default ``Camera`` (blur 0.7 px, shot and read noise, 8-bit). For each preset
and camera, ``solve_frame`` runs on the whole frame (levels calibrated from the
image, serial executor: one core) and the table gives, over contacts whose true
force exceeds 0.1 fringe: median and 95th percentile of |Δf|/|f| (force vectors;
over solved contacts, and with unsolved ones counted as 100 %), the median angle
error of the force direction, the fraction of grains flagged, NaN forces without
a reason (must be 0), the same errors on stiff grains (≥ 6 fringes), and the
time per grain — CPU seconds of this process (``time.process_time``; the machine
is shared, so wall clock says little about the code). A second table times
``solve_grain`` on isolated r = 30 px grains with 4 contacts (presets interleaved,
each grain's best of 3 runs). Run::

    python pipelines/bench_solve.py --out out/bench_solve.json [--save-frames out/bench_frames]

``--save-frames`` writes each frame (image, grains, truth contacts) as .npz, to
inspect or to feed another tool.

``--pegs IMAGE`` instead runs the real photograph (red: disks, green: dark-field
fringes) from detection to forces and writes ``docs/pegs_force_overlay.png``
(force network, line width ∝ f_n), ``docs/pegs_fit_panel.png`` (photograph,
model of the solved forces through the fitted camera levels, residual) and a
per-grain table (residual, balance) to ``--out``. Its fringe value and scale are
unknown: forces are in arbitrary but consistent units (nominal 1e-4 m/px and
f_σ = 100 N/m).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from photoforce import packing, solve, synth
from photoforce import photoelastic as pe
from photoforce.camera import NOISELESS, Camera
from photoforce.config import Scene, SizeClass
from photoforce.tables import WALL

MPP, FS, MU = 1e-4, 200.0, 0.5
CAMERAS = {"noise-free": NOISELESS, "realistic": Camera()}


def scene_for(radius: float, camera: Camera, preset: str) -> Scene:
    return Scene(meters_per_pixel=MPP, fringe_value=FS, friction=MU, blur_px=camera.blur_px,
                 size_classes=(SizeClass("small", radius), SizeClass("large", 1.4 * radius)),
                 preset=preset)


def make_frames(n_frames: int, n_grains: int, radius: float, seed: int):
    """Truth scenes: (grains, contacts, info) per frame, mean fringes cycling 0.7, 2, 4."""
    levels = (0.7, 2.0, 4.0)
    frames = []
    for k in range(n_frames):
        pack = packing.jammed_packing(n_grains, 1e-3, friction=MU, walls=True, seed=seed + k)
        frames.append(packing.packing_to_scene(pack, radius_px_small=radius, meters_per_pixel=MPP,
                                               fringe_value=FS, mean_fringes=levels[k % 3]))
    return frames


def contact_errors(truth: pd.DataFrame, fitted: pd.DataFrame, grains: pd.DataFrame):
    """Per directed row: true fringes, grain's max fringes, relative and angle errors."""
    radius = grains.set_index("id").loc[truth["i"], "r"].to_numpy()
    size = np.hypot(truth["f_n"], truth["f_t"]).to_numpy()
    fringes = pe.fringe_number(size, 2 * radius, FS)
    grain_max = pd.Series(fringes).groupby(truth["i"].to_numpy()).transform("max").to_numpy()
    t = np.column_stack(pe_vectors(truth))
    f = np.column_stack(pe_vectors(fitted))
    rel = np.hypot(*(f - t).T) / size
    cosang = np.sum(f * t, axis=1) / (np.hypot(*f.T) * size)
    angle = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    return fringes, grain_max, rel, angle


def pe_vectors(table: pd.DataFrame):
    """Force on grain i per row (N) as (fx, fy), NaN where unsolved."""
    beta = table["beta"].to_numpy()
    f_n, f_t = table["f_n"].to_numpy(dtype=float), table["f_t"].to_numpy(dtype=float)
    c, s = np.cos(beta), np.sin(beta)
    return -f_n * c - f_t * s, -f_n * s + f_t * c


def summarise(rel, angle, fringes, grain_max, flagged_frac, unexplained, seconds, n_grains):
    big = fringes > 0.1
    solved = np.isfinite(rel)
    counted = np.where(solved, rel, 1.0)
    stiff = big & (grain_max >= 6)

    def pct(x, q):
        return float(np.percentile(x, q)) if x.size else float("nan")

    return {
        "contacts": int(big.sum()),
        "median_rel_err": pct(rel[big & solved], 50),
        "p95_rel_err": pct(rel[big & solved], 95),
        "p95_rel_err_unsolved_as_1": pct(counted[big], 95),
        "median_angle_err_deg": pct(angle[big & solved], 50),
        "grains_flagged": flagged_frac,
        "nan_without_reason": int(unexplained),
        "stiff_contacts": int(stiff.sum()),
        "stiff_median_rel_err": pct(rel[stiff & solved], 50),
        "stiff_p95_rel_err": pct(rel[stiff & solved], 95),
        "ms_per_grain": 1e3 * seconds / max(n_grains, 1),
    }


def run_frames(frames, radius, presets, cameras, seed, save_dir):
    rows = []
    rendered = {}
    for name in cameras:
        camera = CAMERAS[name]
        for k, (grains, contacts, info) in enumerate(frames):
            scene = scene_for(radius, camera, "balanced")
            frame = synth.render_frame(grains, contacts, scene,
                                       (info["height_px"], info["width_px"]), camera=camera,
                                       seed=seed + k, walls_px=info["walls_px"])
            image = frame.fringe / camera.full_scale
            rendered[name, k] = (image, frame.grains, contacts)
            if save_dir:
                save_dir.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(
                    save_dir / f"frame_{name}_{k}.npz", image=image,
                    grains=frame.grains[["id", "x_px", "y_px", "r_px"]].to_numpy(),
                    contacts=contacts[["contact_id", "i", "j", "beta", "f_n", "f_t"]].to_numpy(),
                    meters_per_pixel=MPP, fringe_value=FS, blur_px=camera.blur_px,
                    background=camera.background, gain=camera.gain)
    for preset in presets:
        for name in cameras:
            camera = CAMERAS[name]
            scene = scene_for(radius, camera, preset)
            parts = {"rel": [], "angle": [], "fringes": [], "gmax": []}
            flagged = n_fit = unexplained = 0
            n_grains = 0
            seconds = 0.0
            for k in range(len(frames)):
                image, grains, contacts = rendered[name, k]
                geometry = contacts.drop(columns=["f_n", "f_t"])
                start = time.process_time()
                # True geometry: no radius-offset fit (bench_frame.py measures it).
                g_out, c_out = solve.solve_frame(
                    image, grains, geometry, scene,
                    options=solve.solve_options(scene, radius_range=0.0))
                seconds += time.process_time() - start
                fringes, gmax, rel, angle = contact_errors(contacts, c_out, grains)
                for key, val in zip(parts, (rel, angle, fringes, gmax), strict=True):
                    parts[key].append(val)
                fit = g_out["n_contacts"] >= 2
                n_grains += int(len(g_out))
                n_fit += int(fit.sum())
                flagged += int((g_out.loc[fit, "flag"] != "").sum())
                unexplained += int((~c_out["solved"] & (c_out["flag"] == "")).sum())
                unexplained += int((c_out["solved"] & ~np.isfinite(c_out["f_n"])).sum())
            cat = {key: np.concatenate(val) for key, val in parts.items()}
            stats = summarise(cat["rel"], cat["angle"], cat["fringes"], cat["gmax"],
                              flagged / max(n_fit, 1), unexplained, seconds, n_grains)
            rows.append({"preset": preset, "camera": name, "grains": n_grains, **stats})
            print(f"  done {preset:9s} {name:10s} {stats['ms_per_grain']:.0f} ms/grain",
                  flush=True)
    return rows


def single_grain_timing(presets, seed, n=12, radius=30.0, repeats=3):
    """solve_grain time per grain (ms) on isolated r = 30 px grains with 4 contacts: the
    median over grains of each grain's fastest of ``repeats`` runs."""
    rng = np.random.default_rng(seed)
    camera = Camera()
    loads = []
    for _ in range(n):
        while True:
            beta = np.sort(rng.uniform(0, 2 * np.pi, 4))
            if np.diff(np.r_[beta, beta[0] + 2 * np.pi]).min() < 0.7:
                continue
            f_n = pe.force_from_fringes(rng.uniform(0.3, 3.0, 4), 2 * radius * MPP, FS)
            bal = solve.balance_matrix(beta)
            th = pe.pack_forces(f_n, 0.0)
            th -= bal.T @ np.linalg.lstsq(bal @ bal.T, bal @ th, rcond=None)[0]
            if np.all(th[0::2] > 0) and np.all(np.abs(th[1::2]) <= MU * th[0::2]):
                loads.append((beta, th[0::2], th[1::2]))
                break
    size = int(2 * radius + 16)
    c = (size - 1) / 2
    scene = scene_for(radius, camera, "balanced")
    images = []
    for k, (beta, f_n, f_t) in enumerate(loads):
        g = pd.DataFrame({"id": [0], "x": [c * MPP], "y": [c * MPP], "r": [radius * MPP]})
        con = pd.DataFrame({"contact_id": range(4), "i": 0, "j": WALL, "wall": "left",
                            "beta": beta, "f_n": f_n, "f_t": f_t})
        frame = synth.render_frame(g, con, scene, (size, size), camera=camera, seed=k)
        images.append(frame.fringe / camera.full_scale)
    # Presets interleaved, each grain's best of ``repeats`` runs: this machine's speed drifts.
    times = {preset: np.full(n, np.inf) for preset in presets}
    errs = {preset: np.zeros(n) for preset in presets}
    for _ in range(repeats):
        for preset in presets:
            scene = scene_for(radius, camera, preset)
            for k, (image, (beta, f_n, f_t)) in enumerate(zip(images, loads, strict=True)):
                start = time.process_time()
                fit = solve.solve_grain(image, c, c, radius, beta, scene, gain=camera.gain,
                                        background=camera.background)
                times[preset][k] = min(times[preset][k], time.process_time() - start)
                errs[preset][k] = np.median(np.hypot(fit.f_n - f_n, fit.f_t - f_t)
                                            / np.hypot(f_n, f_t))
    return [{"preset": preset, "grains": n, "median_ms": 1e3 * float(np.median(times[preset])),
             "median_rel_err": float(np.nanmedian(errs[preset]))} for preset in presets]


def print_table(rows, single):
    head = (f"{'preset':9s} {'camera':10s} {'grains':>6s} {'med':>7s} {'p95':>7s} "
            f"{'p95*':>7s} {'angle°':>7s} {'flag':>6s} {'NaN?':>4s} {'stiff':>5s} "
            f"{'s.med':>7s} {'s.p95':>7s} {'ms/gr':>7s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['preset']:9s} {r['camera']:10s} {r['grains']:6d} "
              f"{100 * r['median_rel_err']:6.2f}% {100 * r['p95_rel_err']:6.1f}% "
              f"{100 * r['p95_rel_err_unsolved_as_1']:6.1f}% {r['median_angle_err_deg']:7.2f} "
              f"{100 * r['grains_flagged']:5.1f}% {r['nan_without_reason']:4d} "
              f"{r['stiff_contacts']:5d} {100 * r['stiff_median_rel_err']:6.2f}% "
              f"{100 * r['stiff_p95_rel_err']:6.1f}% {r['ms_per_grain']:7.0f}")
    print("med/p95: |Δf|/|f| over solved contacts above 0.1 fringe; p95*: unsolved counted "
          "as 100 %;\nflag: grains with ≥ 2 contacts flagged; stiff: grains ≥ 6 fringes.")
    print(f"\n{'preset':9s} {'isolated r=30 px, 4 contacts':28s} {'ms/grain':>9s} {'med err':>8s}")
    for s in single:
        print(f"{s['preset']:9s} {'':28s} {s['median_ms']:9.1f} {100 * s['median_rel_err']:7.2f}%")


def pegs_report(path: str, docs: Path, out: Path) -> None:
    """Real photograph: detection → contacts → forces; overlay and fit-panel PNGs, JSON."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from photoforce.contacts import find_contacts
    from photoforce.detect import detect_disks, detect_walls
    from photoforce.io import read_image

    rgb = read_image(Path(path))
    particle, fringe = rgb[..., 0] / 255.0, rgb[..., 1] / 255.0
    scene = Scene(meters_per_pixel=1e-4, fringe_value=100.0, friction=0.5, blur_px=1.0,
                  walls=True, size_classes=(SizeClass("small", 52.0), SizeClass("large", 74.0)))
    start = time.process_time()
    walls = detect_walls(particle, scene)
    grains = detect_disks(particle, scene, walls=walls)
    contacts = find_contacts(grains, fringe, scene, walls=walls)
    g_out, c_out = solve.solve_frame(fringe, grains, contacts, scene, keep_model=True)
    seconds = time.process_time() - start

    # Each solved grain's fitted model (forces, levels and model terms) on its fitted pixels.
    model = np.full(fringe.shape, np.nan)
    show = g_out["solved"].to_numpy()
    for gid, ((r0, r1, c0, c1), patch) in g_out.attrs.get("model_patches", {}).items():
        if show[g_out["id"].to_numpy() == gid].any():
            view = model[r0:r1, c0:c1]
            view[np.isfinite(patch)] = patch[np.isfinite(patch)]
    mask = np.isfinite(model)
    per_grain = []
    for row in g_out.itertuples():
        per_grain.append({"id": int(row.id), "flag": row.flag, "n_contacts": int(row.n_contacts),
                          "fit_residual": float(row.residual), "misfit": float(row.misfit),
                          "net_force_over_sum_fn": float(row.net_force), "cond": float(row.cond),
                          "i0": float(row.i0), "background": float(row.background)})
    model_shown = model
    i0 = float(np.nanmedian(g_out["i0"]))
    bg = float(np.nanmedian(g_out["background"]))

    docs.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8), constrained_layout=True)
    axes[0].imshow(fringe, cmap="gray", vmin=0, vmax=1)
    axes[0].set_title("photograph, green channel (dark field)")
    axes[1].imshow(model_shown, cmap="gray", vmin=0, vmax=1)
    axes[1].set_title("model of the solved forces (unflagged grains)")
    im = axes[2].imshow(np.where(mask, model - fringe, np.nan), cmap="RdBu_r", vmin=-0.3,
                        vmax=0.3)
    axes[2].set_title("model − photograph")
    fig.colorbar(im, ax=axes[2], shrink=0.8)
    for row in g_out[show].itertuples():
        axes[2].text(row.x_px, row.y_px, f"{row.residual:.3f}", ha="center", va="center",
                     fontsize=7)
    for ax in axes:
        ax.set_xlabel("x (px, column)")
        ax.set_ylabel("y (px, row, down)")
    fig.savefig(docs / "pegs_fit_panel.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 7.2), constrained_layout=True)
    ax.imshow(rgb)
    pos = g_out.set_index("id")[["x_px", "y_px"]]
    scale = 6.0 / max(float(np.nanmax(c_out["f_n"])), 1e-12)
    for row in c_out.drop_duplicates("contact_id").itertuples():
        x0, y0 = pos.loc[row.i]
        if row.j == WALL:
            x1, y1 = row.x_px, row.y_px
        else:
            x1, y1 = pos.loc[row.j]
        if row.solved:
            ax.plot([x0, x1], [y0, y1], color="yellow", lw=max(row.f_n * scale, 0.3))
        else:
            ax.plot([x0, x1], [y0, y1], color="0.6", lw=0.8, ls=":")
    for row in g_out.itertuples():
        if row.flag:
            ax.text(row.x_px, row.y_px, row.flag.split(",")[0], color="cyan", fontsize=7,
                    ha="center")
    ax.set_title("force network: line width ∝ f_n (arbitrary units); dotted: no force")
    ax.set_xlabel("x (px, column)")
    ax.set_ylabel("y (px, row, down)")
    fig.savefig(docs / "pegs_force_overlay.png", dpi=110)
    plt.close(fig)

    report = {"image": path, "grains": len(g_out), "solved": int(show.sum()),
              "contacts": int(c_out["contact_id"].nunique()),
              "cpu_seconds": seconds, "i0": i0, "background": bg,
              "photometry": g_out.attrs.get("photometry", {}),
              "radius_offset_px": float(g_out["radius_offset_px"].iloc[0]), "per_grain": per_grain}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"{'id':>3s} {'flag':18s} {'z':>2s} {'fit rms':>8s} {'|ΣF|/Σf_n':>10s} {'cond':>8s}")
    for p in per_grain:
        print(f"{p['id']:3d} {p['flag'][:18]:18s} {p['n_contacts']:2d} {p['fit_residual']:8.4f} "
              f"{p['net_force_over_sum_fn']:10.4f} {p['cond']:8.1f}")
    print(f"radius offset fitted to the fringes: {report['radius_offset_px']:+.2f} px")
    print(f"{int(show.sum())}/{len(g_out)} grains solved in {seconds:.1f} s CPU; wrote "
          f"{docs / 'pegs_force_overlay.png'}, {docs / 'pegs_fit_panel.png'}, {out}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/bench_solve.json")
    ap.add_argument("--presets", default="fast,balanced,accurate")
    ap.add_argument("--cameras", default="noise-free,realistic")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--grains", type=int, default=40, help="grains per packing")
    ap.add_argument("--radius", type=float, default=30.0, help="small-grain radius (px)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save-frames", default=None, help="folder for the frames (.npz) for pepe")
    ap.add_argument("--pegs", default=None, help="run the real photograph instead")
    ap.add_argument("--docs", default="docs", help="folder for the --pegs figures")
    args = ap.parse_args(argv)
    if args.pegs:
        out = args.out if args.out != "out/bench_solve.json" else "out/pegs_solve.json"
        pegs_report(args.pegs, Path(args.docs), Path(out))
        return
    presets = args.presets.split(",")
    cameras = args.cameras.split(",")
    frames = make_frames(args.frames, args.grains, args.radius, args.seed)
    save = Path(args.save_frames) if args.save_frames else None
    rows = run_frames(frames, args.radius, presets, cameras, args.seed, save)
    single = single_grain_timing(presets, args.seed)
    print_table(rows, single)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"args": vars(args), "frames": rows, "single_grain": single},
                              indent=2) + "\n")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
