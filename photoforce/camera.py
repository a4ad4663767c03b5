"""Camera model shared by the renderer and the solver: optics, then exposure.

Light images are floats with I0 = 1 (the polariscope's full transmission).
The optics map light to the expected signal as a fraction of full scale,
``background + gain · blur(light)``; the exposure adds Poisson (shot) and
Gaussian read noise and digitises to the bit depth, clipping at full scale
(saturation). The solver fits background and gain and uses the same blur.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import cv2
import numpy as np


def gaussian_blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian point-spread function of width ``sigma_px`` (px); reflecting borders.

    The kernel spans ±ceil(3.5 σ) px; it is ``cv2.GaussianBlur``'s, applied by
    ``cv2.sepFilter2D`` (the same products) from a cache of kernels per σ.
    """
    if sigma_px <= 0:
        return np.asarray(image, dtype=float)
    kernel = _gaussian_kernel(float(sigma_px))
    return cv2.sepFilter2D(np.asarray(image, dtype=np.float64), cv2.CV_64F, kernel, kernel,
                           borderType=cv2.BORDER_REFLECT)


@functools.lru_cache(maxsize=64)
def _gaussian_kernel(sigma_px: float) -> np.ndarray:
    """``cv2.getGaussianKernel`` of width ``sigma_px`` (px) over ±ceil(3.5 σ) px (float64)."""
    kernel = cv2.getGaussianKernel(2 * int(np.ceil(3.5 * sigma_px)) + 1, sigma_px, ktype=cv2.CV_64F)
    kernel.setflags(write=False)
    return kernel


@dataclass(frozen=True)
class Camera:
    """A camera: levels as fractions of full scale, noise, blur and bit depth.

    background: signal where no light arrives; gain: signal of light I0 = 1
    above background (background + gain > 1 saturates); blur_px: Gaussian PSF
    sigma (px); photons: photo-electrons at full scale (None: no shot noise);
    read_noise: Gaussian read noise (fraction of full scale); bit_depth: 8 or 16.
    """

    background: float = 0.04
    gain: float = 0.9
    blur_px: float = 0.7
    photons: float | None = 4000.0
    read_noise: float = 0.002
    bit_depth: int = 8

    def __post_init__(self):
        if self.bit_depth not in (8, 16):
            raise ValueError(f"bit_depth must be 8 or 16, got {self.bit_depth}")
        if self.gain <= 0 or self.background < 0 or self.blur_px < 0 or self.read_noise < 0:
            raise ValueError(f"camera levels must be non-negative (gain > 0): {self}")
        if self.photons is not None and self.photons <= 0:
            raise ValueError(f"photons must be > 0 or None, got {self.photons}")

    @property
    def full_scale(self) -> int:
        return 2**self.bit_depth - 1

    def optics(self, light: np.ndarray) -> np.ndarray:
        """Expected signal (fraction of full scale, unclipped) of a light image."""
        return self.background + self.gain * gaussian_blur(light, self.blur_px)

    def expose(self, light: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A digitised exposure (uint8 or uint16) of a light image."""
        signal = np.clip(self.optics(light), 0.0, None)
        if self.photons is not None:
            signal = rng.poisson(signal * self.photons) / self.photons
        if self.read_noise > 0:
            signal = signal + rng.normal(0.0, self.read_noise, signal.shape)
        counts = np.rint(np.clip(signal, 0.0, 1.0) * self.full_scale)
        return counts.astype(np.uint8 if self.bit_depth == 8 else np.uint16)

    def to_dict(self) -> dict:
        return asdict(self)


NOISELESS = Camera(
    background=0.0, gain=1.0, blur_px=0.0, photons=None, read_noise=0.0, bit_depth=16
)
