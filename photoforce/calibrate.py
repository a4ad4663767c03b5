"""Calibration with a diametrically loaded disk of known load: the fringe value f_σ.

A calibration series is one disk squeezed between two flat jaws (top and
bottom, or along any known axis) at known loads P. Each image is reduced like a
frame — the disk detected, then fitted — but its contacts are not searched
for: they are the two ends of the load axis, and the fit is frictionless (a
diametral load has no tangential part). With the scene's nominal fringe value
f_σ0 the fitted load is P_fit = P f_σ0 / f_σ, so over the series P_fit is
proportional to P, and the slope of P_fit against P (through the origin) gives

    f_σ = f_σ0 / slope       (N/m)

The linearity (R² of the line through the origin, and the scatter of P_fit/P)
says how far the model holds on these images (residual birefringence, edge
effects and contact zones bend it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from photoforce import api, detect, solve
from photoforce.config import Scene
from photoforce.errors import InputError
from photoforce.io import display

LOAD_AXIS = np.pi / 2  # rad: the load axis of a press that squeezes top and bottom


@dataclass(frozen=True)
class DiametralFit:
    """One calibration image: the fitted load (N at the scene's fringe value) and its fit."""

    load: float
    load_err: float
    residual: float
    flag: str
    x_px: float
    y_px: float
    r_px: float


def diametral_load(source, scene: Scene, *, axis: float = LOAD_AXIS) -> DiametralFit:
    """Fit the diametral load of the one disk of a calibration image.

    ``source``: anything :func:`photoforce.api.load_frame` takes; ``axis``: the load
    axis (rad, from +x towards +y; y down, so π/2 is vertical). The disk is the
    largest one detected; its two contacts are the rim points on the axis. Returns
    the mean of the two fitted normal forces (N, at the scene's fringe value).
    Raises :class:`~photoforce.errors.InputError` when no disk is found.
    """
    frame = api.load_frame(source, scene)
    grains, _ = detect.detect_frame(frame.particle, scene.replace(walls=False))
    disk = grains.loc[[grains["r_px"].idxmax()]].assign(edge=False)
    gid = int(disk["id"].iloc[0])
    contacts = pd.DataFrame({"contact_id": [0, 1], "i": [gid, gid], "j": [-1, -1],
                             "wall": ["bottom", "top"], "beta": [axis, axis + np.pi],
                             "valid": [True, True]})
    one = scene.replace(friction=0.0, walls=False)
    g_out, c_out = solve.solve_frame(frame.fringe, disk, contacts, one,
                                     saturated=frame.saturated, executor="serial")
    row = g_out.iloc[0]
    f_n = c_out["f_n_fit"].to_numpy(float)
    err = c_out["f_n_err"].to_numpy(float)
    return DiametralFit(load=float(np.mean(f_n)), load_err=float(np.sqrt(np.sum(err**2)) / 2),
                        residual=float(row["residual"]), flag=str(row["flag"]),
                        x_px=float(row["x_px"]), y_px=float(row["y_px"]),
                        r_px=float(row["r_px"]))


def calibrate_series(paths: list[Path], loads: np.ndarray, scene: Scene, *,
                     axis: float = LOAD_AXIS) -> tuple[pd.DataFrame, dict]:
    """Fitted against applied load over a series; the fringe value and the linearity.

    Returns the per-image table (``file``, ``applied_N``, ``fitted_N``, ``ratio``,
    ``residual``, ``flag``) and the numbers: ``slope`` (fitted/applied through the
    origin), ``fringe_value`` f_σ = f_σ0 / slope (N/m), ``r2`` (of the line through
    the origin), ``scatter`` (standard deviation of the ratio over its mean), and
    the nominal f_σ0. Images whose fit failed enter the table with NaN and not the fit.
    """
    loads = np.asarray(loads, dtype=float)
    if len(paths) != len(loads) or len(paths) < 2:
        raise InputError(f"calibration needs at least two images with loads, got {len(paths)}"
                         f" image(s) and {len(loads)} load(s)")
    rows = []
    for path, applied in zip(paths, loads, strict=True):
        fit = diametral_load(path, scene, axis=axis)
        rows.append({"file": display(Path(path).name), "applied_N": applied,
                     "fitted_N": fit.load, "fitted_err_N": fit.load_err,
                     "ratio": fit.load / applied, "residual": fit.residual, "flag": fit.flag})
    table = pd.DataFrame(rows)
    ok = np.isfinite(table["fitted_N"].to_numpy()) & (table["fitted_N"].to_numpy() > 0)
    x, y = table["applied_N"].to_numpy()[ok], table["fitted_N"].to_numpy()[ok]
    if ok.sum() < 2:
        raise InputError("calibration: fewer than two images gave a load; see the table's flags")
    slope = float(x @ y / (x @ x))
    r2 = float(1 - np.sum((y - slope * x) ** 2) / np.sum((y - y.mean()) ** 2)) if len(y) > 2 else (
        float("nan"))
    ratio = y / x
    numbers = {"images": int(len(table)), "used": int(ok.sum()), "slope": slope,
               "nominal_fringe_value": scene.fringe_value,
               "fringe_value": scene.fringe_value / slope if slope > 0 else float("nan"),
               "r2": r2, "scatter": float(np.std(ratio) / np.mean(ratio))}
    return table, numbers


def read_loads(path: Path) -> pd.DataFrame:
    """A loads table: columns ``file`` and ``load_N`` (N); a one-line error otherwise."""
    try:
        table = pd.read_csv(path)
    except (OSError, ValueError) as exc:
        raise InputError(f"{display(path)}: cannot read the loads table ({exc})") from None
    missing = {"file", "load_N"} - set(table.columns)
    if missing:
        raise InputError(f"{display(path)}: loads table lacks column(s) {sorted(missing)}")
    loads = pd.to_numeric(table["load_N"], errors="coerce")
    if not (np.isfinite(loads) & (loads > 0)).all():
        raise InputError(f"{display(path)}: every load_N must be a positive number")
    return table.assign(load_N=loads)
