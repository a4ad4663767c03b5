"""The race's frames: truth scenes, their three renderings, the chosen grains and the metric.

Every tool sees the same normalised images (background subtracted, gain divided:
pepe and PeGS have no level parameters) of the same truth scenes, and is scored by
the same vector error |f − f_true| / |f_true| on the same true contacts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from photoforce import photoelastic as pe
from photoforce import synth
from photoforce.camera import Camera
from photoforce.config import Scene, SizeClass
from photoforce.mismatch import Effects, render_mismatch
from photoforce.packing import jammed_packing, packing_to_scene

MPP, FS, MU, RADIUS = 1e-4, 200.0, 0.5, 30.0
CAMERA = Camera()  # blur 0.7 px, shot and read noise, 8-bit
#: A realistic mix of departures from photoforce's model (``photoforce.mismatch``):
#: a linear camera, but a 3 % source bandwidth, 2 % extinction leak, ±5 % light
#: gradient, 3 px contact arcs, 0.1 fringe of residual stress, a defocus PSF, JPEG q90.
MIX = Effects(bandwidth=0.03, leak=0.02, illumination=0.1, contact_width=3.0, residual=0.1,
              psf="defocus", jpeg=90)
SOURCES = {
    "pepe": "pepe's genSyntheticResponse: pixel centres, no blur, no noise",
    "photoforce": "photoforce.synth.render_frame, Camera(): 2x2 sub-pixels, blur 0.7, noise, 8 bit",
    "mismatch": "photoforce.mismatch.render_mismatch: 5x5 sub-pixels, bandwidth, leak, light "
                "gradient, contact arcs, residual stress, defocus, JPEG, noise",
}
MATCH_RAD = 0.3  # a fitted contact within this angle of a true one is its estimate


@dataclass
class Frame:
    """One truth scene and its images by source (normalised: 0 dark, 1 full light)."""

    name: str
    grains: pd.DataFrame
    contacts: pd.DataFrame
    shape: tuple[int, int]
    walls_px: dict[str, float]
    chosen: list[int]
    images: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def force_scale(self) -> float:
        """Median true |f| of the frame's loaded contacts (N): the peers' flat start."""
        size = np.hypot(self.contacts["f_n"], self.contacts["f_t"])
        return float(np.median(size[size > 0]))

    @property
    def force_max(self) -> float:
        return float(np.hypot(self.contacts["f_n"], self.contacts["f_t"]).max())


def scene_for(blur_px: float, preset: str = "balanced") -> Scene:
    """photoforce's scene of the race frames (true blur of the source, walls, μ = 0.5)."""
    return Scene(meters_per_pixel=MPP, fringe_value=FS, friction=MU, blur_px=blur_px,
                 walls=True, preset=preset,
                 size_classes=(SizeClass("small", RADIUS), SizeClass("large", 1.4 * RADIUS)))


def make_frames(n_frames: int, n_grains: int, max_chosen: int, seed: int) -> list[Frame]:
    """Walled frictional jammed packings (r = 30 / 42 px); mean loads cycling 0.3 (pepe's
    own example's range), 1 and 2.5 fringes.

    The chosen grains (scored for every tool) are those with ≥ 2 true contacts, the
    first ``max_chosen`` by id.
    """
    levels = (0.3, 1.0, 2.5)
    frames = []
    for k in range(n_frames):
        pack = jammed_packing(n_grains, 1e-3, friction=MU, walls=True, seed=seed + k)
        grains, contacts, info = packing_to_scene(pack, radius_px_small=RADIUS,
                                                  meters_per_pixel=MPP, fringe_value=FS,
                                                  mean_fringes=levels[k % len(levels)])
        counts = contacts.groupby("i").size()
        chosen = [int(g) for g in grains["id"] if counts.get(g, 0) >= 2][:max_chosen]
        frames.append(Frame(f"f{k}", grains, contacts, (info["height_px"], info["width_px"]),
                            dict(info["walls_px"]), chosen))
    return frames


def normalise(counts: np.ndarray, camera: Camera) -> np.ndarray:
    """Digitised fringe image → light fraction: (signal − background) / gain."""
    return (counts / camera.full_scale - camera.background) / camera.gain


def render_photoforce(frame: Frame, seed: int) -> np.ndarray:
    out = synth.render_frame(frame.grains, frame.contacts, scene_for(CAMERA.blur_px),
                             frame.shape, camera=CAMERA, seed=seed, walls_px=frame.walls_px)
    return normalise(out.fringe, CAMERA)


def render_mix(frame: Frame, seed: int) -> np.ndarray:
    out = render_mismatch(frame.grains, frame.contacts, scene_for(CAMERA.blur_px), frame.shape,
                          MIX, camera=CAMERA, seed=seed)
    return normalise(out.fringe, CAMERA)


def to_pepe(beta, f_n, f_t):
    """photoforce (β, f_n, f_t) → pepe (F, α, β_p), β_p in (−π, π]: pepe's β bounds are
    (−π, π), and lmfit clips a start outside them."""
    beta, f_n, f_t = (np.asarray(v, float) for v in (beta, f_n, f_t))
    return np.hypot(f_n, f_t), np.arctan2(-f_t, f_n), np.angle(np.exp(1j * (np.pi / 2 - beta)))


def from_pepe(force, alpha, beta_p):
    """pepe (F, α, β_p) → photoforce (β, f_n, f_t)."""
    force, alpha, beta_p = (np.asarray(v, float) for v in (force, alpha, beta_p))
    return np.pi / 2 - beta_p, force * np.cos(alpha), -force * np.sin(alpha)


def from_pegs(beta, force, alpha):
    """PeGS2 (β, F, α) → photoforce (β, f_n, f_t): PeGS's β is photoforce's, f_t = F sin α."""
    force, alpha = np.asarray(force, float), np.asarray(alpha, float)
    return np.asarray(beta, float), force * np.cos(alpha), force * np.sin(alpha)


def pepe_render_spec(frames: list[Frame]) -> dict:
    """The truth in pepe's conventions, for ``pepe_worker.py render``."""
    out = []
    for fr in frames:
        rows = fr.contacts.groupby("i").indices
        grains = []
        for gid, x, y, r in fr.grains[["id", "x_px", "y_px", "r_px"]].itertuples(index=False):
            sub = fr.contacts.iloc[rows.get(gid, [])]
            force, alpha, beta_p = to_pepe(sub["beta"], sub["f_n"], sub["f_t"])
            grains.append({"center": [float(y), float(x)], "r": float(r), "F": force.tolist(),
                           "alpha": alpha.tolist(), "beta": beta_p.tolist()})
        out.append({"name": fr.name, "shape": list(fr.shape), "grains": grains})
    return {"f_sigma": FS, "px_per_m": 1.0 / MPP, "frames": out}


def pixel_centre_model(frame: Frame) -> np.ndarray:
    """photoforce's forward model sampled at pixel centres, no blur (pepe's sampling)."""
    light, _ = synth.render_light(frame.grains, frame.contacts, scene_for(0.0), frame.shape,
                                  oversample=1)
    return light


def truth_rows(frame: Frame, gid: int) -> pd.DataFrame:
    """Grain ``gid``'s true contact rows that are scored: above 0.1 fringe."""
    rows = frame.contacts[frame.contacts["i"] == gid]
    r = float(frame.grains.loc[frame.grains["id"] == gid, "r"].iloc[0])
    size = np.hypot(rows["f_n"], rows["f_t"])
    return rows[pe.fringe_number(size.to_numpy(), 2 * r, FS) > 0.1]


def _vectors(beta, f_n, f_t) -> np.ndarray:
    c, s = np.cos(beta), np.sin(beta)
    return np.stack((-f_n * c - f_t * s, -f_n * s + f_t * c), axis=-1)


def vector_errors(truth: pd.DataFrame, beta, f_n, f_t) -> np.ndarray:
    """|f − f_true| / |f_true| per true row; the estimate is the fitted contact nearest
    in angle (within ``MATCH_RAD``), each vector at its own side's angle. A true contact
    with no estimate, or an unsolved (NaN) one, is ``inf`` (:func:`summary` counts it as
    missing and as 100 %)."""
    beta, f_n, f_t = (np.atleast_1d(np.asarray(v, float)) for v in (beta, f_n, f_t))
    t_beta = truth["beta"].to_numpy(float)
    t_vec = _vectors(t_beta, truth["f_n"].to_numpy(float), truth["f_t"].to_numpy(float))
    size = np.hypot(*t_vec.T)
    err = np.full(len(truth), np.inf)
    if beta.size == 0:
        return err
    gap = np.abs(np.angle(np.exp(1j * (beta[None, :] - t_beta[:, None]))))
    k = np.argmin(gap, axis=1)
    ok = gap[np.arange(len(truth)), k] <= MATCH_RAD
    fit = _vectors(beta[k], f_n[k], f_t[k])
    e = np.hypot(*(fit - t_vec).T) / size
    good = ok & np.isfinite(e)
    err[good] = e[good]
    return err


def summary(errors: list[np.ndarray]) -> dict:
    """Median and p95 of the vector errors, a missing or unsolved contact counted as 1
    (100 %); how many are missing, and how many (missing included) are ≥ 100 %."""
    e = np.concatenate(errors) if errors else np.zeros(0)
    if e.size == 0:
        return {"contacts": 0, "median": float("nan"), "p95": float("nan"), "missing": 0,
                "at_least_100pct": 0}
    missing = ~np.isfinite(e)
    e = np.where(missing, 1.0, e)
    return {"contacts": int(e.size), "median": float(np.median(e)),
            "p95": float(np.percentile(e, 95)), "missing": int(missing.sum()),
            "at_least_100pct": int(np.sum(e >= 1.0))}
