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
from photoforce.solve.photometry import Photometry, residual_basis

BLUR_KERNEL_SIGMAS = 3.5  # half width of camera.gaussian_blur's kernel in σ: must match it
WINDOW_MARGIN_PX = 2  # a grain's window reaches this far past the disk and the blur's reach
DEFAULT_BIT_DEPTH = 8  # a float image does not say its depth: the sample data's 8 bits
SATURATION_COUNTS = 0.5  # within half a count of full scale a pixel reads full scale
BLUR_CHUNK = 128  # columns blurred at once by GrainModel.light_many: bounds the patch stack
MIN_GAIN = 1e-3  # fitted gains stay above this (fractions of full scale): a gain is positive
MAX_TILT = 0.5  # the gain varies by at most ±50 % across one disk: positive everywhere on it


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


def quantisation_noise(bit_depth: int | None = None) -> float:
    """Standard deviation (fractions of full scale) of rounding to counts of this bit depth,
    one count over √12 (None: :data:`DEFAULT_BIT_DEPTH`)."""
    bits = DEFAULT_BIT_DEPTH if bit_depth is None else int(bit_depth)
    return 1.0 / ((2**bits - 1) * np.sqrt(12.0))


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
    rows, cols = np.arange(h)[:, None], np.arange(w)[None, :]  # broadcast: no (H, W) grids
    inner = max(r - (opts.rim_px + widen_px), 0.0)
    mask = (rows - cy) ** 2 + (cols - cx) ** 2 < inner**2
    radius = max(opts.contact_px + widen_px, opts.contact_frac * r)
    for bk in np.atleast_1d(beta):
        px, py = cx + r * np.cos(bk), cy + r * np.sin(bk)
        mask &= (rows - py) ** 2 + (cols - px) ** 2 > radius**2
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
        Fringe value, polariscope and pixel size (and the blur, unless ``photometry``
        gives one).
    oversample : int
        Sub-pixel samples per axis.
    frictionless : bool
        θ holds f_n only.
    photometry : Photometry, optional
        Bandwidth, leak, blur, contact width and the residual-birefringence columns
        (:mod:`photoforce.solve.photometry`); default: DESIGN.md §3's model.
    pixel_scale : int
        Image pixels per model pixel along each axis (a patch averaged in blocks, with
        ``scene`` and ``photometry`` in blocks). The blur of such a model, under a
        block, is folded into each block's sub-samples, spread so that their variance
        per axis is the block's (1/12) plus σ²; :meth:`blur_slope` is per image px².

    Notes
    -----
    :meth:`light` returns ``outside + blur(light − outside)`` at the fitted pixels
    (I0 = 1) and, if asked, its Jacobian (1/N; N/m⁻¹ for residual coefficients).
    The basis vector q is θ, then (with ``photometry.residual``) the
    :data:`~photoforce.solve.photometry.RESIDUAL_COLUMNS` coefficients (N/m):
    a = Aq, b = Bq.
    """

    def __init__(self, shape, cx, cy, r_px, beta, sample, *, scene: Scene, oversample: int,
                 frictionless: bool, photometry: Photometry | None = None,
                 pixel_scale: int = 1):
        ph = photometry or Photometry()
        self.shape = shape
        self.pixel_scale = pixel_scale
        self.oversample = oversample
        self.blur_px = ph.blur(scene)
        self.fringe_value = scene.fringe_value
        self.polariscope = scene.polariscope
        self.bandwidth, self.leak = ph.bandwidth, ph.leak
        self.outside = pe.outside_light(scene.polariscope)
        spread = 1.0
        if pixel_scale > 1 and self.blur_px > 0:
            # a model in blocks: the blur (under a block here) folded into each block's
            # samples, spread so that their variance is the block's box plus the blur's
            box = (1.0 - 1.0 / oversample**2) / 12.0  # variance of the samples' offsets
            spread = float(np.sqrt((1.0 / 12.0 + self.blur_px**2) / box)) if box > 0 else 1.0
            self.blur_px = 0.0
        width = blur_half_width(self.blur_px)
        h, w = shape
        rows, cols = np.arange(h)[:, None], np.arange(w)[None, :]
        # pixels whose centre is within half a pixel of the rim: some sub-sample may be inside
        touched = (rows - cy) ** 2 + (cols - cx) ** 2 < (r_px + 0.5) ** 2
        if width:
            kernel = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
            support = cv2.dilate(sample.astype(np.uint8), kernel).astype(bool) & touched
        else:
            support = sample
        self.sample_idx = np.flatnonzero(sample)
        light_idx = np.flatnonzero(support)
        off = ((np.arange(oversample) + 0.5) / oversample - 0.5) * spread
        lr, lc = np.divmod(light_idx, w)
        # The blur runs on the support's bounding box plus the kernel's width of zeros.
        sr, sc = np.divmod(self.sample_idx, w)
        r0, c0 = max(lr.min() - width, 0), max(lc.min() - width, 0)
        self._crop = (min(lr.max() + width + 1, h) - r0, min(lc.max() + width + 1, w) - c0)
        self._light = (lr - r0) * self._crop[1] + (lc - c0)
        self._sample = (sr - r0) * self._crop[1] + (sc - c0)
        #: (u, v) of the fitted pixels relative to the centre, in radii (illumination gradient)
        self.uv = np.column_stack((sc - cx, sr - cy)) / r_px
        sx = np.broadcast_to((lc - cx)[:, None, None] + off[None, None, :],
                             (lr.size, oversample, oversample))
        sy = np.broadcast_to((lr - cy)[:, None, None] + off[None, :, None],
                             (lr.size, oversample, oversample))
        inside = sx**2 + sy**2 < r_px**2
        owner = np.repeat(np.arange(lr.size), oversample**2)[inside.ravel()]
        mpp = scene.meters_per_pixel
        a, b = pe.difference_basis(sx[inside] * mpp, sy[inside] * mpp, beta, r_px * mpp,
                                   half_angle=0.5 * ph.contact_px / r_px)
        if frictionless:
            a, b = a[:, 0::2], b[:, 0::2]
        self.n_forces = a.shape[1]
        if ph.residual:
            poly = residual_basis(sx[inside] / r_px, sy[inside] / r_px)
            zero = np.zeros_like(poly)
            a, b = np.hstack((a, poly, zero)), np.hstack((b, zero, poly))
        # [A; B] stacked once; A and B are its halves (contiguous views, no copies)
        self._ab = np.vstack((a, b))
        self.a, self.b = self._ab[: a.shape[0]], self._ab[a.shape[0]:]
        n_in = owner.size
        weight = 1.0 / oversample**2
        count = np.bincount(owner, minlength=lr.size)
        # owner is sorted (samples in pixel order): the CSR arrays directly, no COO sort
        indptr = np.concatenate(([0], np.cumsum(count)))
        self.average = sp.csr_matrix((np.full(n_in, weight), np.arange(n_in), indptr),
                                     shape=(lr.size, n_in))
        self.fraction = count * weight
        # Jacobian at the pixels = [avg·diag(w_a) | avg·diag(w_b)] @ [A; B]: one sparse
        # product whose values are refilled at each evaluation; in CSC each column (a
        # sub-pixel sample) holds one entry, so its data are w_a then w_b in order.
        self._avg_ab = sp.csc_matrix((np.full(2 * n_in, weight), np.concatenate((owner, owner)),
                                      np.arange(2 * n_in + 1)), shape=(lr.size, 2 * n_in))

    @property
    def n_basis(self) -> int:
        """Length of the basis vector q: forces, then residual coefficients."""
        return self.a.shape[1]

    def blur(self, values: np.ndarray) -> np.ndarray:
        """The camera's blur of values at the light pixels (n_light, C), at the fitted pixels."""
        if not self.blur_px:
            return values
        h, w = self._crop
        patch = np.zeros((h * w, values.shape[1]))
        patch[self._light] = values
        out = gaussian_blur(patch.reshape(h, w, -1), self.blur_px).reshape(h * w, -1)
        return out[self._sample]

    def blur_slope(self, q: np.ndarray) -> np.ndarray:
        """∂(light at the fitted pixels)/∂(σ²) (1/px², image pixels) of a blurred model: by
        the heat equation, ½ ∇² of the blurred light (five-point Laplacian), over
        :attr:`pixel_scale`² for a model in blocks."""
        pixels = self.average @ self._partials(self.a @ q, self.b @ q, False)[0]
        h, w = self._crop
        patch = np.zeros(h * w)
        patch[self._light] = pixels - self.outside * self.fraction
        image = gaussian_blur(patch.reshape(h, w), self.blur_px)
        laplace = cv2.Laplacian(image, cv2.CV_64F, ksize=1, borderType=cv2.BORDER_REFLECT)
        return 0.5 * laplace.ravel()[self._sample] / self.pixel_scale**2

    def _partials(self, a, b, derivatives=True):
        return pe.intensity_partials(a, b, self.fringe_value, self.polariscope, self.bandwidth,
                                     self.leak, derivatives)

    def light(self, q: np.ndarray, jac: bool = True):
        """Light (n,) at the fitted pixels for the basis vector q, and its Jacobian (n, len q)
        or None.

        ``jac`` False: the light alone (cheaper), None for the Jacobian.
        """
        a, b = self.a @ q, self.b @ q
        value, d_a, d_b = self._partials(a, b, jac)
        if jac:
            scale = 1.0 / self.oversample**2
            np.multiply(d_a, scale, out=self._avg_ab.data[: d_a.size])
            np.multiply(d_b, scale, out=self._avg_ab.data[d_a.size:])
            pixels = np.column_stack((self.average @ value, self._avg_ab @ self._ab))
        else:
            pixels = (self.average @ value)[:, None]
        pixels[:, 0] -= self.outside * self.fraction
        out = self.blur(pixels)
        return self.outside + out[:, 0], (out[:, 1:] if jac else None)

    def fringe_frequency(self, q: np.ndarray) -> np.ndarray:
        """Fringe frequency (fringes/px) at each fitted pixel for the basis vector q: the
        spread of the fringe order over the pixel's sub-pixel samples per their spread in
        position (0 with one sample)."""
        if self.oversample == 1:
            return np.zeros(self.sample_idx.size)
        # one more entry: reduceat reads a[start] for a pixel without samples (masked out)
        order = np.append(np.hypot(self.a @ q, 2.0 * (self.b @ q)) / self.fringe_value, 0.0)
        starts = self.average.indptr[:-1]
        filled = np.diff(self.average.indptr) > 0
        spread = np.where(filled, np.maximum.reduceat(order, starts)
                          - np.minimum.reduceat(order, starts), 0.0)
        at = np.searchsorted(self._light, self._sample)
        return spread[at] / (np.sqrt(2.0) * (1.0 - 1.0 / self.oversample))

    def light_many(self, qs: np.ndarray) -> np.ndarray:
        """Light at the fitted pixels (n, L) for L basis vectors, the columns of (k, L).

        A column holds the first k entries of q (k ≤ :attr:`n_basis`; e.g. θ alone,
        k = :attr:`n_forces`), the rest (residual coefficients) taken as zero.
        """
        k = qs.shape[0]
        if k > self.n_basis:
            raise ValueError(f"basis vectors of length {k}, the model has {self.n_basis}")
        a, b = self.a[:, :k] @ qs, self.b[:, :k] @ qs
        pixels = self.average @ self._partials(a, b, False)[0]
        pixels -= self.outside * self.fraction[:, None]
        out = np.concatenate([self.blur(pixels[:, i:i + BLUR_CHUNK])
                              for i in range(0, pixels.shape[1], BLUR_CHUNK)], axis=1)
        return self.outside + out


class GrainProblem:
    """Residual vector and Jacobian of one grain's fit: pixel rows, balance rows, prior rows.

    The parameters p are the model's basis vector q (θ, then any residual-birefringence
    coefficients) followed by the fitted levels: none (``fixed_scale`` given), (gain,
    background), or with ``tilt`` (gain, background, g_x, g_y) — pixel = background +
    (gain + g_x u + g_y v) · light, (u, v) in radii from the centre. Levels are linear
    given q; :meth:`bound` keeps the gain positive on the whole disk.

    Parameters
    ----------
    model : GrainModel
        The grain's camera model.
    data : numpy.ndarray
        Linear image values at the model's fitted pixels (fractions of full scale).
    balance : numpy.ndarray
        Weighted balance rows (rows, m) acting on θ.
    fixed_scale : tuple of float, optional
        Calibrated (gain, background); None: fitted.
    tilt : bool
        Fit the gain's gradient too (needs ``fixed_scale`` None).
    level_prior : tuple of numpy.ndarray, optional
        (mean, weight), each (4,): rows weight·(level − mean) for (gain, background, g_x,
        g_y) (weights in residual units per level unit; 0: no row).
    residual_weight : float
        Rows residual_weight·c on the residual coefficients (0: none).
    min_gain : float
        Lowest fitted gain (fractions of full scale; at least :data:`MIN_GAIN`).
    """

    def __init__(self, model: GrainModel, data, balance, fixed_scale=None, *, tilt=False,
                 level_prior=None, residual_weight=0.0, min_gain=MIN_GAIN):
        self.model, self.data, self.balance = model, data, balance
        self.fixed = fixed_scale
        self.m = balance.shape[1]
        self.n_basis = model.n_basis
        self.n_levels = 0 if fixed_scale is not None else (4 if tilt else 2)
        self.level_prior = level_prior if self.n_levels == 4 else None
        self.residual_weight = residual_weight if self.n_basis > self.m else 0.0
        self.min_gain = max(min_gain, MIN_GAIN)

    @property
    def n_params(self) -> int:
        return self.n_basis + self.n_levels

    def levels(self, p) -> tuple[float, float, float, float]:
        """(gain, background, g_x, g_y) at ``p`` (fractions of full scale)."""
        if self.fixed is not None:
            return self.fixed[0], self.fixed[1], 0.0, 0.0
        lv = p[self.n_basis:]
        return (lv[0], lv[1], lv[2], lv[3]) if lv.size == 4 else (lv[0], lv[1], 0.0, 0.0)

    def scale(self, p):
        """(gain, background) at parameters ``p`` (fractions of full scale)."""
        gain, background, *_ = self.levels(p)
        return gain, background

    def bound(self, p: np.ndarray) -> np.ndarray:
        """``p`` with the gain ≥ ``min_gain`` and its gradient within :data:`MAX_TILT`·gain
        (a new array)."""
        p = p.copy()
        if self.n_levels:
            k = self.n_basis
            p[k] = max(p[k], self.min_gain)
            if self.n_levels == 4:
                tilt = np.hypot(p[k + 2], p[k + 3])
                if tilt > MAX_TILT * p[k]:
                    p[k + 2:k + 4] *= MAX_TILT * p[k] / tilt
        return p

    def misfit(self, run) -> float:
        """RMS pixel residual of an LM run's result (:class:`LMResult`), in units of the gain."""
        r = run.residual
        n = self.data.size
        return float(np.sqrt(r[:n] @ r[:n] / n) / self.scale(run.p)[0])

    def pixels(self, p, jac=True):
        """Model pixels (levels applied) at ``p``, the light and its Jacobian (or None)."""
        gain, background, g_x, g_y = self.levels(p)
        light, j_light = self.model.light(p[: self.n_basis], jac)
        gain_map = (gain + g_x * self.model.uv[:, 0] + g_y * self.model.uv[:, 1]
                    if self.n_levels == 4 else gain)
        return background + gain_map * light, light, gain_map, j_light

    def __call__(self, p, jac=True):
        """Residual (model − image, balance, priors) at ``p`` and its Jacobian (or None)."""
        model, light, gain_map, j_light = self.pixels(p, jac)
        parts = [model - self.data, self.balance @ p[: self.m]]
        if self.residual_weight:
            parts.append(self.residual_weight * p[self.m:self.n_basis])
        if self.level_prior is not None:
            mean, weight = self.level_prior
            parts.append(weight * (np.asarray(self.levels(p)) - mean))
        r = np.concatenate(parts)
        if not jac:
            return r, None
        n, k = self.data.size, self.n_basis
        j = np.zeros((r.size, self.n_params))
        j[:n, :k] = (gain_map[:, None] if self.n_levels == 4 else gain_map) * j_light
        row = n + self.balance.shape[0]
        j[n:row, : self.m] = self.balance
        if self.n_levels:
            j[:n, k] = light
            j[:n, k + 1] = 1.0
        if self.n_levels == 4:
            j[:n, k + 2] = self.model.uv[:, 0] * light
            j[:n, k + 3] = self.model.uv[:, 1] * light
        if self.residual_weight:
            j[row:row + k - self.m, self.m:k] = self.residual_weight * np.eye(k - self.m)
            row += k - self.m
        if self.level_prior is not None:
            j[row:, k:] = np.diag(self.level_prior[1])
        return r, j
