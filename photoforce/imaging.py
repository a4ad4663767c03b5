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


def as_float_image(image: np.ndarray) -> np.ndarray:
    """An image as float32 in [0, 1] (integer images divided by their full scale)."""
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"expected a single-channel image, got shape {image.shape}")
    if np.issubdtype(image.dtype, np.integer):
        return (image / float(np.iinfo(image.dtype).max)).astype(np.float32)
    return image.astype(np.float32)


def gradient_squared(image: np.ndarray) -> np.ndarray:
    """G² = (∂I/∂x)² + (∂I/∂y)² (1/px², I in full-scale fractions), central differences."""
    image = as_float_image(image)
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    return gx * gx + gy * gy


def difference_noise(differences: np.ndarray) -> float:
    """Pixel noise σ from neighbour differences: robust (MAD) spread over √2.

    ``differences``: values I(x+1) − I(x) (any shape) over pixels where the image
    itself is flat; their spread is √2 σ for independent pixel noise σ.
    """
    d = np.asarray(differences, dtype=float).ravel()
    return float(MAD_TO_SIGMA * np.median(np.abs(d - np.median(d))) / np.sqrt(2.0))
