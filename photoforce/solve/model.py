"""The camera-model image of one grain as a function of its contact forces.

Pixels inside the disk minus a rim band and small discs around the contact points
(the Flamant field is singular there). The light of a pixel is the polariscope
intensity averaged over the renderer's ``oversample²`` sub-pixel grid
(:func:`photoforce.synth.render_light`), then the camera's optics
``background + gain · blur(light)`` (:class:`photoforce.camera.Camera`, the same
Gaussian blur). The design matrices A, B (a = Aθ, b = Bθ) are built once per grain;
one evaluation is two matrix products, a sparse sub-pixel average and a blur of the
Jacobian columns.
"""

from __future__ import annotations

import cv2
import numpy as np
import scipy.sparse as sp

from photoforce import photoelastic as pe
from photoforce.camera import gaussian_blur
from photoforce.config import Scene
from photoforce.solve.options import SolveOptions

BLUR_KERNEL_SIGMAS = 3.5  # half width of camera.gaussian_blur's kernel in σ: must match it
WINDOW_MARGIN_PX = 2  # a grain's window reaches this far past the disk and the blur's reach
DEFAULT_BIT_DEPTH = 8  # a float image does not say its depth: the sample data's 8 bits
SATURATION_COUNTS = 0.5  # within half a count of full scale a pixel reads full scale
BLUR_CHUNK = 128  # columns blurred at once by GrainModel.light_many: bounds the patch stack


def blur_half_width(blur_px: float) -> int:
    """Half width (px) of :func:`photoforce.camera.gaussian_blur`'s kernel for σ = ``blur_px``."""
    return int(np.ceil(BLUR_KERNEL_SIGMAS * blur_px)) if blur_px > 0 else 0


def saturation_threshold(bit_depth: int | None = None) -> float:
    """Lowest value (fraction of full scale) that a saturated pixel of this bit depth has.

    Parameters
    ----------
    bit_depth : int, optional
        Bits per pixel of the camera image; None: :data:`DEFAULT_BIT_DEPTH`.

    Returns
    -------
    float
        1 − ``SATURATION_COUNTS`` / (2^bits − 1): 1 − 0.5/255 for 8 bits.
    """
    bits = DEFAULT_BIT_DEPTH if bit_depth is None else int(bit_depth)
    return 1.0 - SATURATION_COUNTS / (2**bits - 1)


def saturated_pixels(image: np.ndarray, saturated: np.ndarray | None = None,
                     bit_depth: int | None = None) -> np.ndarray:
    """Bool mask of the clipped pixels of ``image`` (fractions of full scale).

    Parameters
    ----------
    image : numpy.ndarray
        Fringe image (or patch), fractions of full scale.
    saturated : numpy.ndarray, optional
        The mask as read with the image (e.g. ``Frame.saturated``); used as it is.
    bit_depth : int, optional
        Without a mask, pixels at or above :func:`saturation_threshold` of this depth.

    Returns
    -------
    numpy.ndarray
        Bool, the shape of ``image``.
    """
    if saturated is not None:
        return np.asarray(saturated, dtype=bool)
    return image >= saturation_threshold(bit_depth)


def one_fringe_force(r_px: float, scene: Scene) -> float:
    """f_1 (N): the diametral force that makes one fringe at the centre of this grain."""
    return pe.force_from_fringes(1.0, 2 * r_px * scene.meters_per_pixel, scene.fringe_value)


def grain_window(cx: float, cy: float, r: float, margin: float, shape):
    """Patch of a disk in an image, and whether the image border cuts it.

    Parameters
    ----------
    cx, cy, r : float
        Disk centre and radius (px, image coordinates).
    margin : float
        Extra pixels around the disk.
    shape : tuple of int
        Image (H, W).

    Returns
    -------
    window : tuple of int
        (r0, r1, c0, c1), clipped to the image.
    clipped : bool
        The border cut the patch.
    """
    h, w = shape
    r0, r1 = int(np.floor(cy - r - margin)), int(np.ceil(cy + r + margin)) + 1
    c0, c1 = int(np.floor(cx - r - margin)), int(np.ceil(cx + r + margin)) + 1
    clipped = r0 < 0 or c0 < 0 or r1 > h or c1 > w
    return (max(r0, 0), min(r1, h), max(c0, 0), min(c1, w)), clipped


def sample_mask(shape, cx, cy, r, beta, opts: SolveOptions, excluded=None, *,
                every_pixel: bool = False, widen_px: float = 0.0) -> np.ndarray:
    """Fitted pixels: inside r − rim, outside the contact discs, on the stride grid.

    Parameters
    ----------
    shape : tuple of int
        Patch (H, W).
    cx, cy, r : float
        Disk in patch pixel coordinates (px).
    beta : array_like
        Contact angles (rad).
    opts : SolveOptions
        ``rim_px``, ``contact_px``, ``contact_frac``, ``stride``, ``max_pixels``.
    excluded : numpy.ndarray, optional
        Bool (H, W) of pixels never fitted (saturated).
    every_pixel : bool
        Every pixel of the mask: no stride, no ``max_pixels`` cap.
    widen_px : float
        Added to the rim band and to the contact discs' minimum radius (px).

    Returns
    -------
    numpy.ndarray
        Bool (H, W); the stride grows until at most ``max_pixels`` are left.
    """
    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w]
    mask = np.hypot(rows - cy, cols - cx) < r - (opts.rim_px + widen_px)
    radius = max(opts.contact_px + widen_px, opts.contact_frac * r)
    for bk in np.atleast_1d(beta):
        px, py = cx + r * np.cos(bk), cy + r * np.sin(bk)
        mask &= np.hypot(rows - py, cols - px) > radius
    if excluded is not None:
        mask &= ~excluded
    if every_pixel:
        return mask
    stride = max(opts.stride, 1)
    while True:
        grid = mask & (rows % stride == 0) & (cols % stride == 0)
        if grid.sum() <= opts.max_pixels:
            return grid
        stride += 1


class GrainModel:
    """The camera-model image of one grain at its fitted pixels, as a function of θ.

    Parameters
    ----------
    shape : tuple of int
        The patch (H, W).
    cx, cy, r_px : float
        Disk in patch pixel coordinates (pixel centres at integers; px).
    beta : numpy.ndarray
        Contact angles (rad).
    sample : numpy.ndarray
        Bool (H, W) of the fitted pixels.
    scene : Scene
        Blur, fringe value, polariscope and pixel size.
    oversample : int
        Sub-pixel samples per axis.
    frictionless : bool
        θ holds f_n only.

    Notes
    -----
    :meth:`light` returns ``outside + blur(light − outside)`` at the fitted pixels
    (I0 = 1) and, if asked, its Jacobian (1/N).
    """

    def __init__(self, shape, cx, cy, r_px, beta, sample, *, scene: Scene, oversample: int,
                 frictionless: bool):
        self.shape = shape
        self.oversample = oversample
        self.blur_px = scene.blur_px
        self.fringe_value = scene.fringe_value
        self.polariscope = scene.polariscope
        self.outside = 0.0 if scene.polariscope == "dark" else 1.0
        width = blur_half_width(scene.blur_px)
        h, w = shape
        rows, cols = np.mgrid[0:h, 0:w]
        # pixels whose centre is within half a pixel of the rim: some sub-sample may be inside
        touched = np.hypot(rows - cy, cols - cx) < r_px + 0.5
        if width:
            kernel = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
            support = cv2.dilate(sample.astype(np.uint8), kernel).astype(bool) & touched
        else:
            support = sample
        self.sample_idx = np.flatnonzero(sample)
        light_idx = np.flatnonzero(support)
        off = (np.arange(oversample) + 0.5) / oversample - 0.5
        lr, lc = np.divmod(light_idx, w)
        # The blur runs on the support's bounding box plus the kernel's width of zeros.
        sr, sc = np.divmod(self.sample_idx, w)
        r0, c0 = max(lr.min() - width, 0), max(lc.min() - width, 0)
        self._crop = (min(lr.max() + width + 1, h) - r0, min(lc.max() + width + 1, w) - c0)
        self._light = (lr - r0) * self._crop[1] + (lc - c0)
        self._sample = (sr - r0) * self._crop[1] + (sc - c0)
        sx = np.broadcast_to((lc - cx)[:, None, None] + off[None, None, :],
                             (lr.size, oversample, oversample))
        sy = np.broadcast_to((lr - cy)[:, None, None] + off[None, :, None],
                             (lr.size, oversample, oversample))
        inside = sx**2 + sy**2 < r_px**2
        owner = np.repeat(np.arange(lr.size), oversample**2)[inside.ravel()]
        mpp = scene.meters_per_pixel
        a, b = pe.difference_basis(sx[inside] * mpp, sy[inside] * mpp, beta, r_px * mpp)
        if frictionless:
            a, b = a[:, 0::2], b[:, 0::2]
        self.a, self.b = np.ascontiguousarray(a), np.ascontiguousarray(b)
        n_in = owner.size
        self.average = sp.csr_matrix(
            (np.full(n_in, 1.0 / oversample**2), (owner, np.arange(n_in))), shape=(lr.size, n_in)
        )
        self.fraction = np.asarray(self.average.sum(axis=1)).ravel()
        # Jacobian at the pixels = [avg·diag(w_a) | avg·diag(w_b)] @ [A; B]: one sparse
        # product whose values are refilled at each evaluation; in CSC each column (a
        # sub-pixel sample) holds one entry, so its data are w_a then w_b in order.
        self._ab = np.ascontiguousarray(np.vstack((self.a, self.b)))
        self._avg_ab = sp.hstack((self.average, self.average), format="csc")
        self._avg_ab.sort_indices()

    def blur(self, values: np.ndarray) -> np.ndarray:
        """The camera's blur of values at the light pixels (n_light, C), at the fitted pixels."""
        if not self.blur_px:
            return values
        h, w = self._crop
        patch = np.zeros((h * w, values.shape[1]))
        patch[self._light] = values
        out = gaussian_blur(patch.reshape(h, w, -1), self.blur_px).reshape(h * w, -1)
        return out[self._sample]

    def order(self, theta: np.ndarray) -> np.ndarray:
        """Fringe order at the model's sub-pixel samples for forces θ (N)."""
        return np.hypot(self.a @ theta, 2.0 * (self.b @ theta)) / self.fringe_value

    def light(self, theta: np.ndarray, jac: bool = True):
        """Light (n,) at the fitted pixels for forces θ (N), and its Jacobian (n, m) (1/N) or None.

        ``jac`` False: the light alone (cheaper), None for the Jacobian.
        """
        if jac:
            # pe.intensity_jacobian: ∂I/∂θ = w (a A + 4 b B), w = ±π sin(2πN) / (Δ f_σ).
            a, b = self.a @ theta, self.b @ theta
            delta = np.hypot(a, 2.0 * b)
            phase = np.pi * delta / self.fringe_value
            light = np.sin(phase) ** 2
            value = light if self.polariscope == "dark" else 1.0 - light
            sign = np.pi if self.polariscope == "dark" else -np.pi
            # sin 2πN vanishes with Δ: the guard only avoids 0/0
            w = (sign / (self.fringe_value * self.oversample**2)) * np.sin(2.0 * phase) / (
                np.maximum(delta, 1e-300))
            np.multiply(w, a, out=self._avg_ab.data[: w.size])
            np.multiply(w, 4.0 * b, out=self._avg_ab.data[w.size:])
            pixels = np.column_stack((self.average @ value, self._avg_ab @ self._ab))
        else:
            stacked = pe.intensity_from_order(self.order(theta), self.polariscope)[:, None]
            pixels = self.average @ stacked
        pixels[:, 0] -= self.outside * self.fraction
        out = self.blur(pixels)
        return self.outside + out[:, 0], (out[:, 1:] if jac else None)

    def light_many(self, thetas: np.ndarray) -> np.ndarray:
        """Light at the fitted pixels (n, L) for L force vectors, the columns of (m, L) (N)."""
        order = np.hypot(self.a @ thetas, 2.0 * (self.b @ thetas)) / self.fringe_value
        pixels = self.average @ pe.intensity_from_order(order, self.polariscope)
        pixels -= self.outside * self.fraction[:, None]
        out = np.concatenate([self.blur(pixels[:, i:i + BLUR_CHUNK])
                              for i in range(0, pixels.shape[1], BLUR_CHUNK)], axis=1)
        return self.outside + out


class GrainProblem:
    """Residual vector and Jacobian of one grain's fit: pixel rows, then balance rows.

    Parameters
    ----------
    model : GrainModel
        The grain's camera model.
    data : numpy.ndarray
        Image values at the model's fitted pixels (fractions of full scale).
    balance : numpy.ndarray
        Weighted balance rows (rows, m) acting on θ.
    fixed_scale : tuple of float, optional
        Calibrated (gain, background); None: both are fitted, the last two entries of p.
    """

    def __init__(self, model: GrainModel, data, balance, fixed_scale):
        self.model, self.data, self.balance = model, data, balance
        self.fixed = fixed_scale
        self.m = balance.shape[1]

    def scale(self, p):
        """(gain, background) at parameters ``p`` (fractions of full scale)."""
        return self.fixed if self.fixed is not None else (p[self.m], p[self.m + 1])

    def misfit(self, run) -> float:
        """RMS pixel residual of an LM run's result (:class:`LMResult`), in units of the gain."""
        r = run.residual
        n = self.data.size
        return float(np.sqrt(r[:n] @ r[:n] / n) / self.scale(run.p)[0])

    def __call__(self, p, jac=True):
        """Residual (model − image, then balance) at ``p`` and its Jacobian (or None)."""
        theta = p[: self.m]
        gain, background = self.scale(p)
        light, j_light = self.model.light(theta, jac)
        r = np.concatenate((background + gain * light - self.data, self.balance @ theta))
        if not jac:
            return r, None
        n = self.data.size
        cols = self.m + (0 if self.fixed is not None else 2)
        j = np.zeros((r.size, cols))
        j[:n, : self.m] = gain * j_light
        j[n:, : self.m] = self.balance
        if self.fixed is None:
            j[:n, self.m] = light
            j[:n, self.m + 1] = 1.0
        return r, j
