"""Real-photograph benchmark: truth-free quality on every photo in ../shared/data/.

    python pipelines/bench_real.py [--data ../shared/data] [--out out/bench_real.json]
                                   [--sets pegs_step09,pegs2_full]

No contact forces are known on these photos (only the calibration loads), so
the table gives what real data can check (``photoforce.quality``), per photo:
grains found (and expected, from ``pipelines/real_scenes/expected.csv``), the
share of grains with ≥ 2 valid contacts that are solved, the fit residual over
the image noise (median over solved grains), two-sided agreement (median
disagreement of the two grains' own fits of one contact), the net-force
imbalance of the grains' own fits (median |Σf|/Σf_n), the frame's error scale
(how much larger the forces' errors are than the fits' noise-only errors, from the
two sides of each contact), negative fitted gains, and seconds per grain. Per set:
the coefficient of variation of the fitted forces down ``lab_column`` (each disk
carries about the same load), the linearity of the fitted load against the applied
one over ``lab_calibration`` (R² and scatter, ``photoforce.calibrate``), and the
Step09 crop against the
full frame (same grains shifted by 20 rows; median difference of their forces).
Every setting comes from the scene files in ``pipelines/real_scenes/`` — what a
user would write from what they know of the set-up — none from this script.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from photoforce import api
from photoforce.calibrate import calibrate_series, read_loads
from photoforce.config import load_scene
from photoforce.errors import InputError
from photoforce.io import IMAGE_SUFFIXES, write_json
from photoforce.tables import WALL
from photoforce.truth import grain_match

HERE = Path(__file__).resolve().parent
SCENES = HERE / "real_scenes"
CROP_ROWS = 20  # the Step09 crop starts at this row of the full frame (data README)
# set name: (images relative to the data folder, scene file)
SETS = {
    "pegs_step09": (["pegs_step09-0001.jpg"], "pegs_step09.toml"),
    "pegs2_full": (["real/pegs2_step09-0001_full.tif"], "pegs2_full.toml"),
    "lab_calibration": (["real/lab_calibration"], "lab_calibration.toml"),
    "lab_column": (["real/lab_column"], "lab_column.toml"),
    "lab_packing": (["real/lab_packing"], "lab_packing.toml"),
}


def images_of(data: Path, entries: list[str]) -> list[Path]:
    """The image files an entry names: a file, or every image of a folder (sorted)."""
    paths = []
    for entry in entries:
        path = data / entry
        if path.is_dir():
            paths += sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        else:
            paths.append(path)
    return paths


def photo_row(set_name: str, path: Path, scene, expected: dict) -> tuple[dict, api.FrameResult]:
    """Reduce one photo and return its row of the table (and the result)."""
    start = time.perf_counter()
    result = api.reduce_frame(path, scene, executor="serial")
    seconds = time.perf_counter() - start
    summary = result.summary()
    grains = result.grains
    fitted = grains["i0"].notna()
    return {
        "set": set_name, "photo": path.name, "grains": len(grains),
        "expected": expected.get(path.name, np.nan),
        "solvable": summary["n_solvable"], "solved_share": summary["solved_share"],
        "residual_over_noise": summary["residual_over_noise"],
        "two_sided_median": summary["two_sided_median"], "two_sided_n": summary["two_sided_n"],
        "imbalance_median": summary["imbalance_median"],
        "error_scale": summary["error_scale"],
        "negative_gain": int((grains.loc[fitted, "i0"] <= 0).sum()),
        "seconds_per_grain": seconds / max(len(grains), 1),
    }, result


def column_cv(results: list[api.FrameResult]) -> float:
    """Coefficient of variation of the solved contacts' |f| down the column, pooled.

    Each photo's forces are divided by that photo's median first: the photos are of
    different loads; the column's claim is equal forces within a photo.
    """
    scaled = []
    for result in results:
        c = result.contacts[result.contacts["solved"].to_numpy(dtype=bool)]
        size = np.hypot(c["f_n"].to_numpy(float), c["f_t"].to_numpy(float))
        if size.size >= 2:
            scaled.append(size / np.median(size))
    if not scaled:
        return float("nan")
    values = np.concatenate(scaled)
    return float(np.std(values) / np.mean(values))


def crop_against_full(crop: api.FrameResult, full: api.FrameResult) -> dict:
    """The Step09 crop against the full frame: grains matched after the 20-row shift."""
    shifted = full.grains.assign(y_px=full.grains["y_px"] - CROP_ROWS)
    match = grain_match(crop.grains, shifted)
    f_crop = crop.contacts.set_index(["i", "j", "wall"])["f_n"]
    f_full = full.contacts.set_index(["i", "j", "wall"])["f_n"]
    pairs = []
    for (i, j, wall), value in f_crop.items():
        key = (match.get(i), WALL if j == WALL else match.get(j), wall)
        if key in f_full.index and np.isfinite(value) and np.isfinite(f_full[key]):
            pairs.append((value, float(f_full[key])))
    diff = [abs(a - b) / max(abs(a), abs(b)) for a, b in pairs if max(abs(a), abs(b)) > 0]
    return {"grains_crop": len(crop.grains), "grains_full": len(full.grains),
            "matched": len(match), "forces_compared": len(diff),
            "median_force_difference": float(np.median(diff)) if diff else float("nan")}


def run(data: Path, sets: list[str]) -> tuple[pd.DataFrame, dict]:
    """The table's rows and the per-set numbers over the photos of ``sets`` (names of
    :data:`SETS`)."""
    expected_path = SCENES / "expected.csv"
    expected = (dict(pd.read_csv(expected_path)[["photo", "inside"]].itertuples(index=False))
                if expected_path.exists() and "inside" in pd.read_csv(expected_path) else {})
    rows, results, extra = [], {}, {}
    for set_name in sets:
        entries, scene_file = SETS[set_name]
        scene_path = SCENES / scene_file
        if not scene_path.exists():
            extra[set_name] = f"skipped: no scene file {scene_path.name}"
            continue
        scene = load_scene(scene_path)
        for path in images_of(data, entries):
            try:
                row, result = photo_row(set_name, path, scene, expected)
            except InputError as exc:
                rows.append({"set": set_name, "photo": path.name, "error": str(exc)})
                continue
            rows.append(row)
            results.setdefault(set_name, []).append(result)
            print("  done", ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                                      for k, v in row.items()), flush=True)
        if set_name == "lab_calibration":
            loads = read_loads(data / entries[0] / "loads.csv")
            try:
                _, numbers = calibrate_series([data / entries[0] / f for f in loads["file"]],
                                              loads["load_N"].to_numpy(), scene)
                extra["calibration"] = numbers
            except InputError as exc:
                extra["calibration"] = f"failed: {exc}"
    if "lab_column" in results:
        extra["column_cv"] = column_cv(results["lab_column"])
    if "pegs_step09" in results and "pegs2_full" in results:
        extra["crop_vs_full"] = crop_against_full(results["pegs_step09"][0],
                                                  results["pegs2_full"][0])
    return pd.DataFrame(rows), extra


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=HERE.parent.parent / "shared" / "data")
    parser.add_argument("--out", type=Path, default=Path("out/bench_real.json"))
    parser.add_argument("--sets", default=",".join(SETS),
                        help="comma-separated sets to run (default: all)")
    args = parser.parse_args()
    sets = [s for s in args.sets.split(",") if s]
    unknown = [s for s in sets if s not in SETS]
    if unknown:
        parser.error(f"unknown set(s) {', '.join(unknown)}; known: {', '.join(SETS)}")
    table, extra = run(args.data, sets)
    columns = ["set", "photo", "grains", "expected", "solvable", "solved_share",
               "residual_over_noise", "two_sided_median", "imbalance_median", "error_scale",
               "negative_gain",
               "seconds_per_grain"]
    shown = table.reindex(columns=columns + ["error"])
    with pd.option_context("display.width", 200, "display.max_columns", 20,
                           "display.float_format", "{:.3g}".format):
        print(shown.to_string(index=False))
    for key, value in extra.items():
        print(f"{key}: {value}")
    write_json(args.out, {"benchmark": "real photographs", "rows": table.to_dict("records"),
                          **extra})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
