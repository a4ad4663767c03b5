"""A run's output against the truth of a synthetic scene (``truth/`` beside its images).

:func:`photoforce.synth.write_frame` writes ``truth/<frame>_grains.csv`` and
``truth/<frame>_contacts.csv`` next to the images it renders. These functions
find them, match detected grains to true ones by centre, and compare forces
contact by contact with the *vector* error |f − f_true| / |f_true| (magnitude
errors hide wrong directions).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from photoforce.tables import WALL, force_vectors

MATCH_FRACTION = 0.5
"""A detected grain matches a true one whose centre lies within this fraction of its radius."""


def truth_paths(image_path: str | Path, frame: str) -> tuple[Path, Path] | None:
    """The truth tables (grains, contacts) of ``frame`` beside ``image_path``, or None."""
    folder = Path(image_path).parent / "truth"
    paths = (folder / f"{frame}_grains.csv", folder / f"{frame}_contacts.csv")
    return paths if all(p.exists() for p in paths) else None


def read_truth(image_path: str | Path, frame: str) -> tuple[pd.DataFrame, pd.DataFrame] | None:
    """The true grain and contact tables of ``frame`` (forces in N), or None without them."""
    paths = truth_paths(image_path, frame)
    if paths is None:
        return None
    grains = pd.read_csv(paths[0])
    contacts = pd.read_csv(paths[1], keep_default_na=False, na_values={"f_n": [""], "f_t": [""]})
    contacts["wall"] = contacts["wall"].astype(str)
    return grains, contacts


def grain_match(grains: pd.DataFrame, true_grains: pd.DataFrame) -> dict[int, int]:
    """Detected grain id → true grain id, for centres within ``MATCH_FRACTION`` of a radius."""
    dist, idx = cKDTree(true_grains[["x_px", "y_px"]].to_numpy(float)).query(
        grains[["x_px", "y_px"]].to_numpy(float))
    ok = dist < MATCH_FRACTION * grains["r_px"].to_numpy(float)
    true_ids = true_grains["id"].to_numpy()
    return {int(g): int(true_ids[k]) for g, k, good in zip(grains["id"], idx, ok, strict=True)
            if good}


def compare_forces(grains: pd.DataFrame, contacts: pd.DataFrame, true_grains: pd.DataFrame,
                   true_contacts: pd.DataFrame) -> pd.DataFrame:
    """Every true contact row beside the output's row for it (NaN where none).

    Returns one row per directed true contact row: ``i, j, wall`` (true ids),
    ``f_n_true, f_t_true`` (N), ``load`` (|f_true| over the frame's median true
    f_n: a load scale), ``found`` (the output has a valid
    row for it), ``solved``, ``f_n, f_t`` (the output's, N) and ``error``, the
    vector error |f − f_true| / |f_true| (NaN where not solved).
    """
    to_true = grain_match(grains, true_grains)
    out = contacts.copy()
    out["ti"] = out["i"].map(to_true)
    out["tj"] = np.where(out["j"] == WALL, WALL, out["j"].map(to_true).fillna(-2))
    if "valid" in out:
        out = out[out["valid"].to_numpy(dtype=bool)]
    out = out.dropna(subset=["ti"]).astype({"ti": int, "tj": int})
    key = ["ti", "tj", "wall"]
    fitted = out[key + ["f_n", "f_t", "beta"]].drop_duplicates(key)
    truth = true_contacts.rename(columns={"i": "ti", "j": "tj", "f_n": "f_n_true",
                                          "f_t": "f_t_true", "beta": "beta_true"})
    truth = truth[key + ["f_n_true", "f_t_true", "beta_true"]]
    table = truth.merge(fitted, on=key, how="left", indicator=True)
    table["found"] = table.pop("_merge") == "both"
    table["solved"] = table["found"] & np.isfinite(table["f_n"]) & np.isfinite(table["f_t"])
    true_vec = force_vectors(pd.DataFrame({"beta": table["beta_true"],
                                           "f_n": table["f_n_true"], "f_t": table["f_t_true"]}))
    fit_vec = force_vectors(pd.DataFrame({"beta": table["beta"].fillna(table["beta_true"]),
                                          "f_n": table["f_n"], "f_t": table["f_t"]}))
    size = np.hypot(*true_vec.T)
    table["error"] = np.where(table["solved"], np.hypot(*(fit_vec - true_vec).T) / size, np.nan)
    scale = np.median(table["f_n_true"][table["f_n_true"] > 0]) if (
        table["f_n_true"] > 0).any() else 1.0
    table["load"] = size / scale
    return table.rename(columns={"ti": "i", "tj": "j"}).drop(columns=["beta_true", "beta"])
