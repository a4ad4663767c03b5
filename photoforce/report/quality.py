"""The report's numbers: image noise, fit quality, force balance, flags, truth, presets.

All functions take the run's own tables (``photoforce.tables`` schema, forces in N)
and return plain arrays or tables; the figures and the page only show them.

- **Noise** of the fringe image: :func:`photoforce.contacts.background_noise`, the
  robust (MAD) spread of horizontal pixel-to-pixel differences over √2 in the gaps
  between the grains (outside every disk grown by 2 px), in fractions of full
  scale — the same σ that sets the contact stage's evidence threshold.
- **Fit residual** of a grain: its ``residual`` column (RMS of observed − model over
  the fitted pixels, fractions of full scale) over that σ. The gaps are dark, the
  disks brighter, and photon noise grows with the light, so a perfect fit still
  reads somewhat above 1.
- **Imbalance** of a grain's own fit: |Σ f| / Σ f_n over its contacts with the fit's
  ``f_n_fit``, ``f_t_fit`` (before reciprocity is enforced), for grains with at least
  two fitted contacts.
- **Truth** (synthetic frames): :func:`photoforce.truth.compare_forces`, with the
  medians taken over the true contacts above ``LOAD_MIN`` of the frame's median load.
"""

from __future__ import annotations

import logging
import re
import time

import numpy as np
import pandas as pd

from photoforce.api import reduce_frame
from photoforce.config import PRESETS, Scene
from photoforce.contacts import background_noise
from photoforce.truth import compare_forces

log = logging.getLogger(__name__)

LOAD_MIN = 0.1
"""True contacts below this fraction of the frame's median true load are left out of the
error statistics (their fringes are too faint to measure a direction)."""

N_SAMPLE = 4
"""Grains shown in the fit panel picked evenly over the grain ids (a deterministic sample)."""

N_WORST = 4
"""Grains with the largest fit residual shown in the fit panel."""

PRESET_COLUMNS = ("preset", "frame", "n_grains", "seconds", "seconds_per_grain", "median_error",
                  "p95_error", "solved_share", "n_true", "problem")
"""Columns of the preset table (``presets.csv``)."""


def valid_rows(contacts: pd.DataFrame) -> pd.DataFrame:
    """The contact rows that are contacts (``valid`` True; every row when the column is absent)."""
    if "valid" not in contacts:
        return contacts
    return contacts[contacts["valid"].to_numpy(dtype=bool)]


def fringe_noise(fringe: np.ndarray, grains: pd.DataFrame) -> float:
    """Noise σ of the fringe image in the gaps between the grains (fraction of full scale).

    ``fringe``: float image in [0, 1]; ``grains``: the run's grain table (``x_px``,
    ``y_px``, ``r_px`` in px). See :func:`photoforce.contacts.background_noise`.
    """
    return background_noise(fringe, grains["x_px"].to_numpy(float), grains["y_px"].to_numpy(float),
                            grains["r_px"].to_numpy(float))


def force_ratios(contacts: pd.DataFrame) -> np.ndarray:
    """f_n / ⟨f_n⟩ of the solved valid contacts, each contact once (dimensionless)."""
    rows = valid_rows(contacts)
    rows = rows[rows["solved"].to_numpy(dtype=bool)].drop_duplicates("contact_id")
    f_n = rows["f_n"].to_numpy(dtype=float)
    f_n = f_n[np.isfinite(f_n)]
    mean = f_n.mean() if f_n.size else 0.0
    return f_n / mean if mean > 0 else np.array([])


def grain_flag_counts(grains: pd.DataFrame) -> pd.DataFrame:
    """Grains per flag (a grain with several comma-separated flags counts under each).

    Returns a table ``flag, grains`` sorted by count, with a first row ``(none)`` for the
    grains without a flag.
    """
    flags = grains["flag"].astype(str)
    parts = flags[flags != ""].str.split(",").explode()
    counts = parts.value_counts().rename_axis("flag").reset_index(name="grains")
    counts = counts.sort_values(["grains", "flag"], ascending=[False, True])
    none = pd.DataFrame({"flag": ["(none)"], "grains": [int((flags == "").sum())]})
    return pd.concat([none, counts], ignore_index=True)


def _contact_reason(flag: str) -> str:
    """A contact flag with the grain ids dropped and its parts sorted (both rows alike)."""
    return "; ".join(sorted(re.sub(r"grain -?\d+", "grain", flag).split("; ")))


def contact_flag_groups(contacts: pd.DataFrame) -> pd.DataFrame:
    """Contacts (each once) without a force, grouped by the reason in their ``flag``.

    Returns ``reason, contacts, valid`` (whether the group are contacts or rejected
    candidates), largest groups first. Grain ids are dropped from the reasons, so
    "grain 3: poor_fit; grain 7: unsolved" and its mirror row group together.
    """
    unsolved = contacts[~contacts["solved"].to_numpy(dtype=bool)]
    valid = unsolved["valid"].to_numpy(dtype=bool) if "valid" in unsolved else np.ones(
        len(unsolved), bool)
    table = pd.DataFrame({"contact_id": unsolved["contact_id"].to_numpy(),
                          "reason": [_contact_reason(str(f)) for f in unsolved["flag"]],
                          "valid": valid}).drop_duplicates("contact_id")
    groups = table.groupby(["reason", "valid"]).size().rename("contacts").reset_index()
    return groups.sort_values(["contacts", "reason"], ascending=[False, True])[
        ["reason", "contacts", "valid"]].reset_index(drop=True)


def worst_grains(grains: pd.DataFrame, n: int = N_WORST) -> list[int]:
    """The ``n`` fitted grains with the largest ``residual``, worst first (ties by id)."""
    fitted = grains[np.isfinite(grains["residual"].to_numpy(dtype=float))]
    order = fitted.sort_values(["residual", "id"], ascending=[False, True])
    return [int(g) for g in order["id"].head(n)]


def sample_grains(grains: pd.DataFrame, n: int = N_SAMPLE, exclude=()) -> list[int]:
    """``n`` fitted grains spread evenly over the ids, leaving out ``exclude``: deterministic."""
    fitted = np.isfinite(grains["residual"].to_numpy(dtype=float))
    ids = sorted(int(g) for g in grains["id"].to_numpy()[fitted] if int(g) not in set(exclude))
    if len(ids) <= n:
        return ids
    return [ids[k] for k in np.linspace(0, len(ids) - 1, n).round().astype(int)]


def truth_errors(compared: pd.DataFrame) -> dict[str, float]:
    """Median and p95 vector error and solved share of the loaded true contacts.

    ``compared``: :func:`photoforce.truth.compare_forces`'s table. Contacts with
    ``load`` > ``LOAD_MIN`` count; the error statistics are over the solved ones.
    Returns ``median_error``, ``p95_error`` (fractions), ``solved_share`` and ``n_true``
    (directed true contact rows counted).
    """
    loaded = compared[compared["load"] > LOAD_MIN]
    errors = loaded["error"].to_numpy(dtype=float)
    errors = errors[np.isfinite(errors)]
    return {
        "median_error": float(np.median(errors)) if errors.size else float("nan"),
        "p95_error": float(np.percentile(errors, 95)) if errors.size else float("nan"),
        "solved_share": float(loaded["solved"].mean()) if len(loaded) else float("nan"),
        "n_true": int(len(loaded)),
    }


def preset_table(source, scene: Scene, truth: tuple[pd.DataFrame, pd.DataFrame],
                 name: str) -> pd.DataFrame:
    """Error against run time of the solver presets on one frame with truth.

    Each preset of :data:`photoforce.config.PRESETS` re-reduces the frame with
    :func:`photoforce.api.reduce_frame` (``executor="serial"``), timed from reading the
    image to the stress. ``source``: the frame's image path or (polarized,
    unpolarized) pair; ``truth``: its true (grains, contacts).

    Returns one row per preset with the columns :data:`PRESET_COLUMNS`: ``seconds``
    (wall clock, s), ``seconds_per_grain``, the :func:`truth_errors` numbers, and
    ``problem``: "" or the one-line error of a preset that failed (its numbers NaN).
    """
    rows = []
    for preset in PRESETS:
        start = time.perf_counter()
        try:
            result = reduce_frame(source, scene.replace(preset=preset), executor="serial",
                                  name=name)
        except (ValueError, OSError) as exc:
            log.warning("report: preset %s on %s failed: %s", preset, name, exc)
            rows.append({"preset": preset, "frame": name, "problem": str(exc)})
            continue
        seconds = time.perf_counter() - start
        log.info("report: preset %s on %s: %.2f s", preset, name, seconds)
        n_grains = len(result.grains)
        rows.append({"preset": preset, "frame": name, "n_grains": n_grains, "seconds": seconds,
                     "seconds_per_grain": seconds / n_grains,
                     **truth_errors(compare_forces(result.grains, result.contacts, *truth)),
                     "problem": ""})
    return pd.DataFrame(rows).reindex(columns=list(PRESET_COLUMNS))
