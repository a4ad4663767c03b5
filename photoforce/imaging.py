"""Image helpers shared by the stages: float conversion, gradients, noise.

Images are single-channel arrays; integer images are counts of their dtype's
full scale, float images fractions of full scale. Pixel (row, col) has its
centre at (x, y) = (col, row).
"""

from __future__ import annotations

import cv2
import numpy as np

MAD_TO_SIGMA = 1.4826
"""Standard deviation of a normal distribution per unit of its median absolute deviation."""
CLIPPED_SHARE = 0.02  # pixels at black or full scale beyond this share: the noise is censored
ONE_SIGMA_LOW = 0.15866  # Φ(−1): a normal's share below μ − σ


def as_float_image(image: np.ndarray) -> np.ndarray:
    """An image as float32 in [0, 1] (integer images divided by their full scale; a float32
    image is returned as it is, not copied)."""
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"expected a single-channel image, got shape {image.shape}")
    if np.issubdtype(image.dtype, np.integer):
        return (image / float(np.iinfo(image.dtype).max)).astype(np.float32)
    return image.astype(np.float32, copy=False)


def gradient_squared(image: np.ndarray) -> np.ndarray:
    """G² = (∂I/∂x)² + (∂I/∂y)² (1/px², I in full-scale fractions), central differences."""
    image = as_float_image(image)
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    return gx * gx + gy * gy


def difference_noise(differences: np.ndarray, floor: float = 0.0) -> float:
    """Pixel noise σ from neighbour differences: robust (MAD) spread over √2, ≥ ``floor``.

    ``differences``: values I(x+1) − I(x) (any shape) over pixels where the image
    itself is flat; their spread is √2 σ for independent pixel noise σ. An 8-bit image
    whose noise is below one count has a MAD of exactly 0: ``floor`` (e.g. the
    quantisation noise, :func:`quantisation_noise`) keeps σ from vanishing.
    """
    d = np.asarray(differences, dtype=float).ravel()
    if d.size == 0:
        return float(floor)
    mad = float(MAD_TO_SIGMA * np.median(np.abs(d - np.median(d))) / np.sqrt(2.0))
    return max(mad, float(floor))


def censored_noise(values: np.ndarray) -> float:
    """Noise σ of pixel values of which a share is clipped at black or full scale (0 if
    under :data:`CLIPPED_SHARE` or over half of them are).

    Where the noise reaches the background level (a dark field's gaps at σ ≈ its
    background), the camera clips a share of the pixels at 0 and the neighbour
    differences shrink with them (at σ = 2× the background by 30 %). The side of the
    distribution the clip does not reach still shows σ: the distance from the median to
    the 84.13th (clipped at black) or 15.87th (clipped at full scale) percentile.
    """
    v = np.asarray(values, dtype=float).ravel()
    if v.size < 100:
        return 0.0
    low, high = float(np.mean(v <= 0.0)), float(np.mean(v >= 1.0))
    if max(low, high) < CLIPPED_SHARE or max(low, high) >= 0.5:
        return 0.0
    q16, q50, q84 = np.percentile(v, (100 * ONE_SIGMA_LOW, 50.0, 100 * (1 - ONE_SIGMA_LOW)))
    return float(q84 - q50 if low >= high else q50 - q16)


def quantisation_noise(image: np.ndarray) -> float:
    """σ of the rounding to the image's own level step: step/√12 (full-scale fraction).

    The step is one count of an integer image (1/255 for 8 bits); for a float image
    the smallest difference between distinct values among at most about 250 000
    pixels (0 for a continuous one).
    """
    image = np.asarray(image)
    if np.issubdtype(image.dtype, np.integer):
        return float(1.0 / np.iinfo(image.dtype).max / np.sqrt(12.0))
    step = max(1, int(np.sqrt(image.size / 2.5e5)))
    levels = np.unique(image[::step, ::step])
    gaps = np.diff(levels)
    return float(gaps.min() / np.sqrt(12.0)) if gaps.size else 0.0


def _leading_padding(lines: np.ndarray) -> int:
    """How many leading lines (rows of a 2-D array) hold the first line's one value."""
    value = lines[0].flat[0]
    flat = (lines == value).reshape(len(lines), -1).all(axis=1)
    return len(flat) if flat.all() else int(np.argmin(flat))


def content_window(image: np.ndarray) -> tuple[int, int, int, int] | None:
    """(row0, row1, col0, col1) of an image less its padding; None if all of it is one value.

    Padding: whole rows and columns at a border that hold one single value (the
    pure-black frame of a re-framed or scanned photo), judged side by side. Its
    pixels are no data: statistics and edges are judged on the window alone, so a
    padded frame gives the answers of its crop.
    """
    image = np.asarray(image)
    if image.size == 0 or (image == image.flat[0]).all():
        return None
    r0 = _leading_padding(image)
    r1 = image.shape[0] - _leading_padding(image[::-1])
    cols = np.swapaxes(image[r0:r1], 0, 1)
    c0 = _leading_padding(cols)
    c1 = image.shape[1] - _leading_padding(cols[::-1])
    return r0, r1, c0, c1
