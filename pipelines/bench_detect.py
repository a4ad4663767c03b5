"""Benchmark of detection + contacts on a ≥1000-disk synthetic jammed packing (and, with
--real, on the real photographs of ../shared/data against hand counts).

A walled bidisperse packing (size ratio 1.4, half large) is rendered at ~2240×2240 px
(r_small 26.5 px) by an 8-bit camera with blur 0.7 px, Poisson and read noise. Prints
detection recall/precision, median centre and radius errors, size-class accuracy,
contact precision/recall/F1 against the true contacts whose force exceeds 0.1 fringe,
and the time of detection + contacts (wall clock and CPU time, OpenCV on --threads
threads, default one core); writes the numbers as JSON to --out.

Contact scoring: a valid found contact matching a true contact of any force is never
a false positive; a true contact above 0.1 fringe that is not found valid is a miss.

    python pipelines/bench_detect.py [--n 1228] [--threads 1] [--out out/bench_detect.json]

``--real [DATA]`` runs every photo of ``pipelines/real_scenes/expected.csv`` (hand counts:
disks fully inside the image and disks cut by its border) with its scene file from
``pipelines/real_scenes/``: disks found (inside / cut by the border, against the counts),
valid grain–grain and wall contacts, seconds; for the PeGS frames the agreement with
PeGS2's own contact list (ids mapped by centre) and whether the crop and the full frame
give the same grains (20 rows apart) and the same valid contacts.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass, load_scene
from photoforce.contacts import find_contacts
from photoforce.detect import detect_disks, detect_frame, detect_walls, mark_edges
from photoforce.io import FrameRef, read_frame, write_json
from photoforce.packing import jammed_packing, packing_to_scene
from photoforce.photoelastic import fringe_number
from photoforce.synth import render_frame
from photoforce.tables import WALL


def keys(table, id_map=None):
    """Undirected contact keys: (min id, max id) or (grain id, wall name)."""
    ids = (lambda g: id_map.get(g, -2)) if id_map is not None else (lambda g: g)
    return {(ids(i), w) if j == WALL else tuple(sorted((ids(i), ids(j))))
            for i, j, w in table[["i", "j", "wall"]].itertuples(index=False)}


SCENES = Path(__file__).resolve().parent / "real_scenes"
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
PEGS2 = "real/pegs2_step09-0001"  # PeGS2's own grains and contacts of the full frame


def pegs2_agreement(grains, contacts, data=DATA) -> dict:
    """Precision and recall of the valid contacts against PeGS2's list of the Step09 frame.

    ``grains``, ``contacts``: this detection in full-frame pixels. PeGS2's ids map to the
    nearest centre; its wall contacts map by angle to the wall they face.
    """
    theirs = pd.read_csv(data / f"{PEGS2}_grains.csv")
    listed = pd.read_csv(data / f"{PEGS2}_contacts.csv")
    dist, near = cKDTree(grains[["x_px", "y_px"]].to_numpy()).query(
        theirs[["x_px", "y_px"]].to_numpy())
    ours = dict(zip(theirs.id, grains.id.to_numpy()[near], strict=True))
    faces = {"right": 0.0, "bottom": np.pi / 2, "left": np.pi, "top": -np.pi / 2}
    facing = lambda beta: min(faces, key=lambda f: abs(np.angle(np.exp(1j * (faces[f] - beta)))))  # noqa: E731
    ref = {(ours[i], facing(beta)) if j < 0 else tuple(sorted((ours[i], ours[j])))
           for i, j, beta in listed[["id", "neighbour", "beta_rad"]].itertuples(index=False)}
    valid = keys(contacts[contacts.valid])
    hit = len(ref & valid)
    return {"pegs2_grains_matched": int((dist < 3.0).sum()), "pegs2_contacts": len(ref),
            "pegs2_in_candidates": len(ref & keys(contacts)), "valid": len(valid),
            "precision_vs_pegs2": hit / max(len(valid), 1), "recall_vs_pegs2": hit / len(ref)}


def real(data: Path) -> list[dict]:
    """Detection and contacts on every photo of ``expected.csv``; prints one row each."""
    expected = pd.read_csv(SCENES / "expected.csv")
    rows, pegs = [], {}
    for photo, scene_name, inside, cut in expected[
            ["photo", "scene", "inside", "cut"]].itertuples(index=False):
        scene = load_scene(SCENES / f"{scene_name}.toml")
        path = data / photo
        t0 = time.perf_counter()
        frame = read_frame(FrameRef(path.stem, path, path), scene)
        grains, walls = detect_frame(frame.particle, scene)
        found = find_contacts(grains, frame.fringe, scene, walls=walls)
        ok = found[found.valid]
        row = {"photo": photo, "inside": f"{int((~grains.edge).sum())}/{inside}",
               "cut": f"{int(grains.edge.sum())}/{cut}",
               "valid_pairs": int(ok[ok.j != WALL].contact_id.nunique()),
               "valid_walls": int((ok.j == WALL).sum()),
               "seconds": round(time.perf_counter() - t0, 1)}
        if scene_name.startswith("pegs"):
            shift = 0.0 if "full" in scene_name else 20.0  # the crop is rows 20–820
            pegs[scene_name] = (grains.assign(y_px=grains.y_px + shift), found)
            row.update(pegs2_agreement(*pegs[scene_name], data))
        rows.append(row)
        print("  ".join(f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}"
                        for k, v in row.items()))
    if len(pegs) == 2:
        (a, ca), (b, cb) = pegs["pegs_step09"], pegs["pegs2_full"]
        same = (len(a) == len(b) and np.allclose(a[["x_px", "y_px", "r_px"]],
                                                 b[["x_px", "y_px", "r_px"]], atol=1e-6)
                and keys(ca[ca.valid]) == keys(cb[cb.valid]))
        print(f"crop and full frame: same grains (20 rows apart) and valid contacts: {same}")
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", nargs="?", const=DATA, type=Path, default=None,
                    help="the real photographs instead (default folder ../shared/data)")
    ap.add_argument("--n", type=int, default=1228)
    ap.add_argument("--r-small", type=float, default=26.5)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (0: OpenCV's own)")
    ap.add_argument("--out", default="out/bench_detect.json")
    args = ap.parse_args(argv)
    if args.threads > 0:
        cv2.setNumThreads(args.threads)
    if args.real is not None:
        return {"real": real(args.real)}
    scene = Scene(meters_per_pixel=1e-4, fringe_value=200.0, blur_px=0.7,
                  size_classes=(SizeClass("small", args.r_small),
                                SizeClass("large", 1.4 * args.r_small)))
    t0 = time.perf_counter()
    packing = jammed_packing(args.n, 1e-3, walls=True, seed=args.seed)
    grains, contacts, info = packing_to_scene(packing, radius_px_small=args.r_small,
                                              meters_per_pixel=1e-4, fringe_value=200.0,
                                              margin_px=22.0)
    shape = (info["height_px"], info["width_px"])
    frame = render_frame(grains, contacts, scene, shape, camera=Camera(), seed=args.seed,
                         walls_px=info["walls_px"])
    t_scene = time.perf_counter() - t0

    t0, c0 = time.perf_counter(), time.process_time()
    found = detect_disks(frame.particle, scene)
    walls = detect_walls(frame.particle, scene, grains=found)
    found = mark_edges(found, frame.particle.shape, scene, walls)
    t_detect, c_detect = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    cons = find_contacts(found, frame.fringe, scene, walls=walls)
    t_contacts, c_contacts = time.perf_counter() - t0, time.process_time() - c0

    truth = frame.grains
    dist, k = cKDTree(truth[["x_px", "y_px"]].to_numpy()).query(
        found[["x_px", "y_px"]].to_numpy(), distance_upper_bound=3.0)
    hit = np.isfinite(dist)
    dr = found.r_px.to_numpy()[hit] - truth.r_px.to_numpy()[k[hit]]
    id_map = dict(zip(found.id[hit], truth.id.to_numpy()[k[hit]], strict=True))
    radius = truth.set_index("id").r.loc[contacts.i].to_numpy()
    strong = keys(contacts[fringe_number(contacts.f_n, 2 * radius, scene.fringe_value) > 0.1])
    valid = keys(cons[cons.valid], id_map)
    tp, fp = len(strong & valid), len(valid - keys(contacts))
    c_prec, c_rec = tp / max(tp + fp, 1), tp / max(len(strong), 1)
    result = {
        "image_px": list(shape), "grains": len(truth), "found": len(found),
        "recall": len(set(k[hit])) / len(truth), "precision": hit.mean(),
        "median_centre_error_px": float(np.median(dist[hit])),
        "max_centre_error_px": float(np.max(dist[hit])),
        "median_abs_radius_error_px": float(np.median(np.abs(dr))),
        "max_abs_radius_error_px": float(np.max(np.abs(dr))),
        "size_class_accuracy": float((found.size_class.to_numpy()[hit]
                                      == truth.size_class.to_numpy()[k[hit]]).mean()),
        "walls_error_px": max(abs(walls.get(n, np.inf) - p) for n, p in frame.walls_px.items()),
        "contacts_true_above_0.1_fringe": len(strong), "contacts_valid": len(valid),
        "contact_precision": c_prec, "contact_recall": c_rec,
        "contact_f1": 2 * c_prec * c_rec / max(c_prec + c_rec, 1e-12),
        "time_detect_s": t_detect, "time_contacts_s": t_contacts,
        "time_detect_plus_contacts_s": t_detect + t_contacts,
        "cpu_detect_plus_contacts_s": c_detect + c_contacts, "opencv_threads": args.threads,
        "time_scene_s": t_scene,
    }
    width = max(map(len, result))
    for name, value in result.items():
        shown = f"{value:.4f}" if isinstance(value, float) else str(value)
        print(f"{name:<{width}}  {shown}")
    write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
