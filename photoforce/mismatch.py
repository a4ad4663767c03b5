"""A renderer unlike the solver's model: known-answer images for model-mismatch tests.

``photoforce.synth`` renders with the very model the solver inverts (2×2
sub-pixel sampling, Gaussian blur, linear levels): a fit of its images checks
self-consistency, not accuracy. This renderer keeps the physics of DESIGN.md §3
(the disk stress of :func:`photoforce.photoelastic.stress_field`) but differs,
one switch at a time, where real polariscope photographs differ
(:class:`Effects`):

- ``gamma``: the camera's sRGB-like response, signal = linear^(1/γ);
- ``bandwidth``: a source of relative spectral width Δλ/λ (Gaussian, standard
  deviation): the fringe order scales as λ0/λ and fringe visibility falls with
  order, I = ⟨sin²(π N λ0/λ)⟩_λ;
- ``leak``: imperfect extinction, I = leak + (1 − leak) sin²(π N);
- ``illumination``: a light gradient, I0 = 1 + g (x − x_c)/W across the frame;
- ``contact_width``: forces spread over an arc of this many px (semi-elliptic,
  Hertz-like load over 7 sub-contacts) instead of point loads;
- ``residual``: a smooth residual stress per grain (random low-order field) of
  this many fringes at the rim;
- ``psf``: the point-spread function, "gaussian" (as the solver assumes) or
  "defocus" (a pillbox of the same second moment);
- ``jpeg``: JPEG quality of the recorded image (None: lossless);
- sampling: every pixel averages 5×5 sub-samples (the solver uses 2×2).

The particle image is a disk coverage with a rim darkening unlike synth's. The
result is a :class:`photoforce.synth.SyntheticFrame` (8-bit), so the same
writers and truth files apply.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import pandas as pd

from photoforce import photoelastic as pe
from photoforce.camera import Camera, gaussian_blur
from photoforce.config import Scene
from photoforce.synth import SyntheticFrame, draw_walls, pixel_columns
from photoforce.tables import check_contacts, check_grains

SUBSAMPLES = 5  # per pixel side: finer than the solver's 2×2 on purpose
SPECTRAL_SAMPLES = 9  # wavelengths across ±2 standard deviations of the source
ARC_SAMPLES = 7  # sub-contacts of a finite contact
RIM_DARK = 0.3  # particle image: darkening at the rim (synth uses 0.45 over 1.5 px)
RIM_DARK_PX = 3.0


@dataclass(frozen=True)
class Effects:
    """How the image departs from the solver's model; the defaults depart nowhere."""

    gamma: float = 1.0
    bandwidth: float = 0.0
    leak: float = 0.0
    illumination: float = 0.0
    contact_width: float = 0.0
    residual: float = 0.0
    psf: str = "gaussian"
    jpeg: int | None = None

    def __post_init__(self):
        if self.gamma <= 0 or self.bandwidth < 0 or not 0 <= self.leak < 1:
            raise ValueError(f"effects out of range: {self}")
        if self.contact_width < 0 or self.residual < 0 or self.psf not in ("gaussian",
                                                                             "defocus"):
            raise ValueError(f"effects out of range: {self}")
        if self.jpeg is not None and not 1 <= self.jpeg <= 100:
            raise ValueError(f"jpeg quality must be 1–100, got {self.jpeg}")

    def to_dict(self) -> dict:
        return asdict(self)


def _arc_loads(beta: np.ndarray, f_n: np.ndarray, f_t: np.ndarray, half_angle: float):
    """Each contact's force spread over ±half_angle (rad) of rim: (beta, f_n, f_t) arrays.

    The force *vector* of each contact is shared among the sub-contacts with
    semi-elliptic weights; each sub-contact's (f_n, f_t) is that vector in its own
    frame, so the resultant force equals the point load's.
    """
    if half_angle <= 0:
        return beta, f_n, f_t
    u = np.linspace(-1, 1, ARC_SAMPLES + 2)[1:-1]
    weight = np.sqrt(1 - u**2)
    weight /= weight.sum()
    force = -f_n[:, None, None] * np.column_stack((np.cos(beta), np.sin(beta)))[:, None, :] + \
        f_t[:, None, None] * np.column_stack((-np.sin(beta), np.cos(beta)))[:, None, :]
    sub_beta = beta[:, None] + half_angle * u[None, :]
    vec = force * weight[None, :, None]  # (K, S, 2)
    n_out = np.stack((np.cos(sub_beta), np.sin(sub_beta)), axis=-1)
    t_hat = np.stack((-np.sin(sub_beta), np.cos(sub_beta)), axis=-1)
    sub_fn = -(vec * n_out).sum(axis=-1)
    sub_ft = (vec * t_hat).sum(axis=-1)
    return sub_beta.ravel(), sub_fn.ravel(), sub_ft.ravel()


def _residual_stress(x, y, radius, amplitude, rng):
    """A smooth random stress field (Pa·t, as t σ) of ``amplitude`` (N/m) at the rim."""
    u, v = x / radius, y / radius
    coef = rng.normal(size=(3, 6))
    basis = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v])
    field = np.tensordot(coef, basis, axes=(1, 0))  # (3, P): t σxx, t σyy, t σxy
    return amplitude * field / np.sqrt(6.0)


def _psf(image: np.ndarray, sigma: float, kind: str) -> np.ndarray:
    if sigma <= 0:
        return image
    if kind == "gaussian":
        return gaussian_blur(image, sigma)
    radius = 2.0 * sigma  # a pillbox of radius a has second moment a²/4 per axis
    size = int(np.ceil(radius)) * 2 + 1
    yy, xx = np.mgrid[:size, :size] - size // 2
    kernel = np.clip(radius + 0.5 - np.hypot(xx, yy), 0, 1)
    kernel /= kernel.sum()
    return cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REFLECT)


def render_mismatch(
    grains: pd.DataFrame,
    contacts: pd.DataFrame,
    scene: Scene,
    shape: tuple[int, int],
    effects: Effects,
    camera: Camera | None = None,
    seed: int = 0,
    walls_px: dict[str, float] | None = None,
) -> SyntheticFrame:
    """Render and expose a scene with ``effects``; deterministic for a seed.

    ``grains``/``contacts``: the truth tables (m, N); ``camera``: levels, blur
    (its ``blur_px`` is the PSF's standard deviation), noise; always 8-bit.
    ``walls_px``: wall faces drawn into the particle image (as synth draws them).
    """
    check_grains(grains, "render_mismatch grains")
    check_contacts(contacts, grains, "render_mismatch contacts")
    camera = camera or Camera()
    rng = np.random.default_rng(seed)
    grains = pixel_columns(grains, scene.meters_per_pixel)
    dark = scene.polariscope == "dark"
    outside = 0.0 if dark else 1.0  # the polariscope's field where no disk is
    fringe = np.full(shape, outside)
    particle = np.zeros(shape)
    offsets = (np.arange(SUBSAMPLES) + 0.5) / SUBSAMPLES - 0.5
    rows_of = contacts.groupby("i").indices
    mpp = scene.meters_per_pixel
    spread = np.linspace(-2, 2, SPECTRAL_SAMPLES) if effects.bandwidth else np.zeros(1)
    lam = 1.0 + effects.bandwidth * spread  # λ/λ0
    lam_w = np.exp(-0.5 * spread**2)
    lam_w /= lam_w.sum()
    h, w = shape
    for gid, cx, cy, r_px in grains[["id", "x_px", "y_px", "r_px"]].itertuples(index=False):
        r0, r1 = max(int(np.floor(cy - r_px - 1)), 0), min(int(np.ceil(cy + r_px + 1)) + 1, h)
        c0, c1 = max(int(np.floor(cx - r_px - 1)), 0), min(int(np.ceil(cx + r_px + 1)) + 1, w)
        if r0 >= r1 or c0 >= c1:
            continue
        dx = np.arange(c0, c1) - cx
        dy = np.arange(r0, r1) - cy
        sx, sy = np.broadcast_arrays(dx[None, :, None, None] + offsets[None, None, None, :],
                                     dy[:, None, None, None] + offsets[None, None, :, None])
        inside = sx**2 + sy**2 < r_px**2
        px, py = sx[inside] * mpp, sy[inside] * mpp
        radius = r_px * mpp
        rows = rows_of.get(gid)
        stress = np.zeros((px.size, 3))
        if rows is not None:
            sub = contacts.iloc[rows]
            beta, f_n, f_t = _arc_loads(sub["beta"].to_numpy(float), sub["f_n"].to_numpy(float),
                                        sub["f_t"].to_numpy(float),
                                        0.5 * effects.contact_width / r_px)
            stress = pe.stress_field(px, py, beta, f_n, f_t, radius, scene.thickness)
        a = (stress[:, 0] - stress[:, 1]) * scene.thickness
        b = stress[:, 2] * scene.thickness
        if effects.residual:
            t_res = _residual_stress(px, py, radius, effects.residual * scene.fringe_value, rng)
            a = a + t_res[0] - t_res[1]
            b = b + t_res[2]
        order = np.hypot(a, 2 * b) / scene.fringe_value
        light = sum(wk * np.sin(np.pi * order / lk) ** 2 for lk, wk in zip(lam, lam_w,
                                                                            strict=True))
        light = effects.leak + (1 - effects.leak) * light
        light = light if dark else 1.0 - light
        values = np.zeros(sx.shape)
        values[inside] = light - outside
        fringe[r0:r1, c0:c1] += values.mean(axis=(2, 3))
        coverage = inside.mean(axis=(2, 3))
        dist = np.hypot(dy[:, None], dx[None, :])
        rim = 1 - RIM_DARK * np.exp(-np.clip(r_px - dist, 0, None) / RIM_DARK_PX)
        window = particle[r0:r1, c0:c1]
        np.maximum(window, coverage * rim, out=window)
    if walls_px:
        draw_walls(particle, walls_px)
    if effects.illumination:
        fringe *= 1.0 + effects.illumination * (np.arange(w) - w / 2)[None, :] / w
    blurred = _psf(fringe, camera.blur_px, effects.psf)
    signal = np.clip(camera.background + camera.gain * blurred, 0, None)
    if camera.photons is not None:
        signal = rng.poisson(signal * camera.photons) / camera.photons
    signal = signal + rng.normal(0.0, camera.read_noise, signal.shape)
    signal = np.clip(signal, 0, 1) ** (1.0 / effects.gamma)
    counts = np.rint(signal * 255).astype(np.uint8)
    particle_counts = np.rint(np.clip(camera.background + camera.gain * _psf(
        particle, camera.blur_px, effects.psf), 0, 1) * 255).astype(np.uint8)
    if effects.jpeg is not None:
        counts = _jpeg(counts, effects.jpeg)
    return SyntheticFrame(fringe=counts, particle=particle_counts, grains=grains,
                          contacts=contacts.copy(), camera=camera,
                          walls_px=dict(walls_px or {}))


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("OpenCV cannot encode JPEG")
    return cv2.imdecode(buffer, cv2.IMREAD_UNCHANGED)
