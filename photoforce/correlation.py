"""Fourier-space and real-space pressure correlations (DESIGN.md §5).

Per frame, over the N grains inside the analysed window::

    δΓ_i = Γ_i − ⟨Γ⟩,   S(q) = (1/N) |Σ_i δΓ_i e^{−i q·r_i}|²,   q = 2π (n/Lx, m/Ly)

with q = 0 dropped (NaN). A periodic cell (``box=(Lx, Ly)``) uses the sum as
written. An open packing multiplies δΓ_i by a taper w_i and divides by Σ w_i²
instead of N; ⟨Γ⟩ is the w-weighted mean and γ (for K(γ)) the w²-weighted one,
the weights that S itself carries. Two tapers: ``region=`` (a
:class:`photoforce.windows.Region`: w from the distance to the region's own
boundary, only |q| > 2π/(its narrowest extent) trusted) and the older
``window=(x0, y0, x1, y1)`` (the separable Hann taper of a rectangle,
|q| > 2π/min(Lx, Ly) trusted). :attr:`StructureFactor.q_trust` holds the limit.

A taper correlates neighbouring grid points: a point carries only
``mode_fraction`` = A_eff/(Lx·Ly) of an independent mode (A_eff the taper's
effective area, (Σw²)²/Σw⁴ grains), which the error bars of the angle average
and the cuts count (:func:`radial_average`). D, the length that makes q
dimensionless, is the small grain's diameter as in the paper
(:func:`small_diameter`).

The Fourier sum is a type-1 non-uniform FFT (``finufft``, the optional extra
``fast``); without finufft it falls back, with one warning, to the direct sum,
which is also the reference the NUFFT is tested against.

Units: positions in m (or simulation units), q in 1/length, S in (unit of Γ)².
Angles from +x towards +y in the image frame (y down).
"""

from __future__ import annotations

import dataclasses
import importlib
import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from photoforce.errors import InputError
from photoforce.windows import Region, taper, trusted_q

_FINUFFT = None
_WARNED = False


def _finufft():
    """finufft, imported on first use; None (after one warning) when it is not installed."""
    global _FINUFFT, _WARNED
    if _FINUFFT is None:
        try:
            _FINUFFT = importlib.import_module("finufft")
        except ImportError:
            _FINUFFT = False
    if _FINUFFT is False and not _WARNED:
        _WARNED = True
        warnings.warn(
            "finufft is not installed (pip install photoforce[fast]): S(q) uses the direct sum, "
            "which is exact but O(N × modes)", RuntimeWarning, stacklevel=3)
    return _FINUFFT or None


def mode_numbers(m: int) -> np.ndarray:
    """Integer mode numbers −m//2 … (m−1)//2, the order of :func:`fourier_sum`'s axes."""
    return np.arange(-(m // 2), (m - 1) // 2 + 1)


def fourier_sum(
    x: np.ndarray,
    y: np.ndarray,
    c: np.ndarray,
    *,
    lengths: tuple[float, float],
    shape: tuple[int, int],
    method: str = "auto",
    eps: float = 1e-10,
) -> np.ndarray:
    """F[a, b] = Σ_i c_i exp(−i (qx_a x_i + qy_b y_i)) on q = 2π (n/Lx, m/Ly).

    ``shape = (mx, my)`` modes, n = :func:`mode_numbers`. ``c`` is (N,) or (k, N)
    (k strength vectors at the same points, e.g. frames on one lattice). ``method``:
    ``"nufft"`` (finufft, relative tolerance ``eps``), ``"direct"`` (the sum as
    written, chunked) or ``"auto"`` (nufft when installed). Returns a complex
    (mx, my) or (k, mx, my) array.
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    c = np.asarray(c, dtype=complex)
    lx, ly = (float(v) for v in lengths)
    mx, my = (int(v) for v in shape)
    if method not in ("auto", "nufft", "direct"):
        raise InputError(f"fourier_sum: method must be auto, nufft or direct, got {method!r}")
    lib = _finufft() if method in ("auto", "nufft") else None
    if method == "nufft" and lib is None:
        raise ImportError("fourier_sum: method='nufft' needs finufft "
                          "(pip install photoforce[fast])")
    # phases in [−π, π): exact for integer modes (the sum is 2π-periodic in each phase)
    tx = np.mod(2 * np.pi * x / lx + np.pi, 2 * np.pi) - np.pi
    ty = np.mod(2 * np.pi * y / ly + np.pi, 2 * np.pi) - np.pi
    if lib is not None:
        # below ~10⁵ points finufft's threads cost more than they save
        threads = {"nthreads": 1} if len(x) < 100_000 else {}
        return lib.nufft2d1(tx, ty, c, (mx, my), isign=-1, eps=eps, **threads)
    nx, ny = mode_numbers(mx), mode_numbers(my)
    batch = c.reshape(-1, len(x)).T
    out = np.empty((mx, my, batch.shape[1]), dtype=complex)
    chunk = max(1, 2_000_000 // max(len(x) * my, 1))
    for start in range(0, mx, chunk):
        rows = nx[start:start + chunk]
        phase = rows[:, None, None] * tx[None, None, :] + ny[None, :, None] * ty[None, None, :]
        out[start:start + chunk] = np.exp(-1j * phase) @ batch
    return np.moveaxis(out, -1, 0).reshape(c.shape[:-1] + (mx, my))


def small_diameter(r) -> float:
    """D: the small grains' diameter, 2 × their median radius (length).

    The radii are split in two classes where the within-class variance is least
    (Otsu); when the class means lie more than 4 pooled standard deviations apart
    (a bi- or polydisperse packing with distinct sizes) the small class is used,
    otherwise every grain (one size, radii scattered by detection).
    """
    r = np.sort(np.asarray(r, dtype=float))
    n = len(r)
    if n < 4 or r[-1] == r[0]:
        return 2.0 * float(np.median(r))
    k = np.arange(1, n)
    s1, s2 = np.cumsum(r)[:-1], np.sum(r) - np.cumsum(r)[:-1]
    q1, q2 = np.cumsum(r * r)[:-1], np.sum(r * r) - np.cumsum(r * r)[:-1]
    within = (q1 - s1 ** 2 / k) + (q2 - s2 ** 2 / (n - k))
    split = int(np.argmin(within)) + 1
    gap = s2[split - 1] / (n - split) - s1[split - 1] / split
    spread = np.sqrt(max(within[split - 1], 0.0) / n)
    return 2.0 * float(np.median(r[:split] if gap > 4 * spread else r))


@dataclasses.dataclass(frozen=True)
class StructureFactor:
    """S(q) on the grid q = 2π (n/Lx, m/Ly) of one state (one frame or a frame average).

    ``s[a, b]`` at (``qx[a]``, ``qy[b]``), NaN at q = 0; ``angle`` (rad) is the
    direction of the analysis frame's x′ axis (set by :func:`to_principal`);
    ``q_trust``: only |q| > q_trust is trusted (0 for a periodic cell); ``gamma``
    is γ = ⟨Γ_i⟩ per grain (w²-weighted under a taper); ``diameter`` D, the small
    grain's diameter (:func:`small_diameter`); ``n_grains`` the grains with w > 0;
    ``mode_fraction`` the independent modes per grid point (1 for a periodic cell,
    A_eff/(Lx·Ly) under a taper).
    """

    qx: np.ndarray
    qy: np.ndarray
    s: np.ndarray
    n_grains: float
    n_frames: int
    gamma: float
    diameter: float
    q_trust: float = 0.0
    angle: float = 0.0
    mode_fraction: float = 1.0

    def q_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """(qx′, qy′): every grid point's components in the analysis frame, (mx, my) each."""
        qx, qy = np.meshgrid(self.qx, self.qy, indexing="ij")
        ca, sa = np.cos(self.angle), np.sin(self.angle)
        return qx * ca + qy * sa, -qx * sa + qy * ca

    def trusted(self) -> np.ndarray:
        """Boolean (mx, my) mask: finite S and |q| > q_trust."""
        qx, qy = np.meshgrid(self.qx, self.qy, indexing="ij")
        return np.isfinite(self.s) & (np.hypot(qx, qy) > self.q_trust)

    def modes_per_point(self) -> float:
        """Independent exponential variates a grid point of ``s`` carries in a fit.

        0.5 (q and −q are one mode) × ``mode_fraction`` × ``n_frames`` (a frame average
        of Gaussian-field periodograms is Gamma-distributed with that many).
        """
        return 0.5 * self.mode_fraction * self.n_frames


def tapered_structure_factor(
    x: np.ndarray,
    y: np.ndarray,
    values: np.ndarray,
    weights: np.ndarray,
    *,
    lengths: tuple[float, float],
    shape: tuple[int, int],
    diameter: float,
    q_trust: float,
    area: float,
    background: np.ndarray | None = None,
    method: str = "auto",
    eps: float = 1e-10,
) -> StructureFactor:
    """S(q) = |Σ w_i δΓ_i e^{−iq·r_i}|² / Σ w_i² of one frame, from arrays.

    ``x, y`` relative to the grid's origin (length) of the grains inside the window,
    ``values`` their Γ_i, ``weights`` w_i >= 0, ``lengths`` (Lx, Ly) and ``shape``
    the q grid, ``area`` the region the grains sample (length², for the mode
    fraction). δΓ_i = Γ_i − ``background`` (per grain, e.g. a fitted radial
    profile) or, by default, − the w-weighted mean; γ is the w²-weighted mean of Γ
    either way.
    """
    w = np.asarray(weights, dtype=float)
    x, y, values = (np.asarray(v, dtype=float) for v in (x, y, values))
    if len(values) < 2:
        raise InputError(f"structure_factor: {len(values)} grain(s) in the window, "
                         "need at least 2")
    if not (np.isfinite(values).all() and np.isfinite(x).all() and np.isfinite(y).all()):
        raise InputError("structure_factor: non-finite x, y or value in the grain table")
    w2 = np.sum(w ** 2)
    if not w2 > 0:
        raise InputError(f"structure_factor: the taper gives all {len(w)} grains weight 0")
    lx, ly = (float(v) for v in lengths)
    base = np.sum(w * values) / np.sum(w) if background is None else (
        np.asarray(background, dtype=float))
    f = fourier_sum(x, y, w * (values - base), lengths=(lx, ly), shape=shape, method=method,
                    eps=eps)
    s = np.abs(f) ** 2 / w2
    s[shape[0] // 2, shape[1] // 2] = np.nan
    effective = w2 ** 2 / np.sum(w ** 4)  # grains
    mode_fraction = min(1.0, effective / len(w) * area / (lx * ly))
    return StructureFactor(
        qx=2 * np.pi * mode_numbers(shape[0]) / lx, qy=2 * np.pi * mode_numbers(shape[1]) / ly,
        s=s, n_grains=float(len(w)), n_frames=1, gamma=float(np.sum(w ** 2 * values) / w2),
        diameter=float(diameter), q_trust=float(q_trust), mode_fraction=float(mode_fraction))


def default_shape(lengths, diameter: float) -> tuple[int, int]:
    """2·ceil(L/D) modes per axis: |q|D up to about 2π."""
    return tuple(2 * int(np.ceil(float(length) / diameter)) for length in lengths)


def structure_factor(
    grains: pd.DataFrame,
    *,
    value: str = "gamma",
    box: tuple[float, float] | None = None,
    window: tuple[float, float, float, float] | None = None,
    region: Region | None = None,
    taper_width: float | None = None,
    background: str | None = None,
    shape: tuple[int, int] | None = None,
    method: str = "auto",
    eps: float = 1e-10,
) -> StructureFactor:
    """S(q) of one frame from a grain table.

    Parameters
    ----------
    grains
        Table with ``x, y, r`` (length) and ``value``.
    value
        The column correlated (default Γ, ``gamma``).
    box
        (Lx, Ly): a periodic cell.
    window
        (x0, y0, x1, y1): an open rectangle with the separable Hann taper.
    region
        A :class:`~photoforce.windows.Region`: taper from the distance to its
        boundary, grid over its bounding rectangle. Give exactly one of the three.
    taper_width
        Where the region's taper reaches 1 (length; default 3 D, at most a quarter
        of the region's width).
    background
        A column subtracted from ``value`` instead of the weighted mean (e.g. a
        fitted radial profile).
    shape
        Modes per axis (default :func:`default_shape`).
    method, eps
        See :func:`fourier_sum`.

    Returns
    -------
    StructureFactor
        S in (unit of value)², q in 1/length. Raises ValueError (one line) for fewer
        than 2 grains or non-finite values.
    """
    if sum(v is not None for v in (box, window, region)) != 1:
        raise InputError("structure_factor: give exactly one of box (periodic), window or "
                         "region (open)")
    missing = [col for col in ("x", "y", "r", value) if col not in grains.columns]
    if missing:
        raise InputError(f"structure_factor: grain table lacks column(s) {', '.join(missing)}")
    x, y = grains["x"].to_numpy(dtype=float), grains["y"].to_numpy(dtype=float)
    diameter = small_diameter(grains["r"].to_numpy(dtype=float))
    if box is not None:
        lx, ly = (float(v) for v in box)
        x0 = y0 = 0.0
        inside = np.ones(len(x), dtype=bool)
        weight, q_trust, area = np.ones(len(x)), 0.0, lx * ly
    elif window is not None:
        x0, y0, x1, y1 = (float(v) for v in window)
        if not (x1 > x0 and y1 > y0):
            raise InputError(f"structure_factor: window {window} must have x1 > x0 and y1 > y0")
        lx, ly = x1 - x0, y1 - y0
        inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        weight = np.sin(np.pi * (x - x0) / lx) ** 2 * np.sin(np.pi * (y - y0) / ly) ** 2
        q_trust, area = 2 * np.pi / min(lx, ly), lx * ly
    else:
        x0, y0, x1, y1 = region.bounds()
        lx, ly = x1 - x0, y1 - y0
        width = taper_width or min(3.0 * diameter, region.width() / 4)
        weight = taper(region, x, y, width=width)
        inside = weight > 0
        q_trust, area = trusted_q(region), region.area()
    base = None if background is None else grains[background].to_numpy(dtype=float)[inside]
    return tapered_structure_factor(
        x[inside] - x0, y[inside] - y0, grains[value].to_numpy(dtype=float)[inside],
        weight[inside], lengths=(lx, ly), shape=shape or default_shape((lx, ly), diameter),
        diameter=diameter, q_trust=q_trust, area=area, background=base, method=method, eps=eps)


def average_frames(factors: Sequence[StructureFactor], *, rtol: float = 0.02) -> StructureFactor:
    """Average S(q) over frames of one state, index by index on the q grid.

    The grids must have the same shape and agree to ``rtol`` (relative); q, γ, N,
    D and the mode fraction are averaged with the frames' weights (``n_frames``).
    """
    if not factors:
        raise InputError("average_frames: no frames given")
    first = factors[0]
    for f in factors[1:]:
        if f.s.shape != first.s.shape:
            raise InputError(f"average_frames: q grid shapes differ ({f.s.shape} vs "
                             f"{first.s.shape})")
        for q, q0 in ((f.qx, first.qx), (f.qy, first.qy)):
            if np.ptp(q0) > 0 and abs(np.ptp(q) / np.ptp(q0) - 1) > rtol:
                raise InputError(f"average_frames: box sizes differ by more than rtol={rtol}")
    w = np.array([f.n_frames for f in factors], dtype=float)

    def mean(values):
        return np.tensordot(w, np.asarray(values, dtype=float), axes=1) / w.sum()

    return StructureFactor(
        qx=mean([f.qx for f in factors]), qy=mean([f.qy for f in factors]),
        s=mean([f.s for f in factors]), n_grains=float(mean([f.n_grains for f in factors])),
        n_frames=int(w.sum()), gamma=float(mean([f.gamma for f in factors])),
        diameter=float(mean([f.diameter for f in factors])),
        q_trust=max(f.q_trust for f in factors), angle=first.angle,
        mode_fraction=float(mean([f.mode_fraction for f in factors])))


def z_iso(friction: float) -> float:
    """Isostatic contact number in 2D: 4 for frictionless disks, 3 with friction."""
    return 4.0 if friction == 0 else 3.0


C_DEFAULT = 2.8  # c of K(γ): the paper's Fig. 1 caption (DESIGN.md §5)


def k_factor(gamma, *, z: float, z_iso: float, c: float = C_DEFAULT):
    """K(γ) = (z_iso/2 + c (z − z_iso)²) / γ²  (1/(unit of Γ)²); γ may be an array."""
    return (z_iso / 2 + c * (z - z_iso) ** 2) / np.asarray(gamma, dtype=float) ** 2


def scaled(factor: StructureFactor, *, z: float, z_iso: float,
           c: float = C_DEFAULT) -> StructureFactor:
    """S(q) K(γ) (dimensionless) with γ = ``factor.gamma``; see :func:`k_factor`."""
    k = k_factor(factor.gamma, z=z, z_iso=z_iso, c=c)
    return dataclasses.replace(factor, s=factor.s * k)


def principal_angle(sigma) -> float:
    """Direction (rad, in (−π/2, π/2]) of the principal axis of Σ with the smaller eigenvalue.

    With compression positive this is the dilated direction, the x′ axis of the
    paper's pure-shear analysis. ``sigma`` is a 2×2 array (its symmetric part is used).
    """
    s = np.asarray(sigma, dtype=float)
    sxy = 0.5 * (s[0, 1] + s[1, 0])
    angle = 0.5 * np.arctan2(2 * sxy, s[0, 0] - s[1, 1]) + np.pi / 2
    return float(angle - np.pi if angle > np.pi / 2 else angle)


def to_principal(factor: StructureFactor, sigma) -> StructureFactor:
    """The same S(q) seen in Σ's principal frame: x′ along the dilated axis."""
    return dataclasses.replace(factor, angle=principal_angle(sigma))


def _binned(q: np.ndarray, s: np.ndarray, width: float, modes_per_point: float) -> pd.DataFrame:
    """Bin values s by round(q / width) > 0: mean q, mean s, its error, count, modes.

    ``n_modes`` = count × ``modes_per_point`` independent modes (S(q) = S(−q) halves
    them, a taper correlates neighbours); ``s_err`` = spread / sqrt(max(n_modes, 1)).
    """
    k = np.rint(q / width).astype(int)
    keep = k > 0
    frame = pd.DataFrame({"k": k[keep], "q": q[keep], "s": s[keep]})
    g = frame.groupby("k")
    out = pd.DataFrame({"q": g["q"].mean(), "s": g["s"].mean(), "count": g["s"].size()})
    out["n_modes"] = out["count"] * modes_per_point
    spread = g["s"].std(ddof=0).fillna(0.0)
    out["s_err"] = spread / np.sqrt(np.maximum(out["n_modes"], 1))
    return out.reset_index(drop=True)


def grid_step(factor: StructureFactor) -> float:
    """The finer q grid spacing of a factor (1/length): the default bin and cut width."""
    return float(min(np.diff(factor.qx[:2])[0], np.diff(factor.qy[:2])[0]))


def radial_average(
    factor: StructureFactor | Sequence[StructureFactor],
    *,
    bin_width: float | None = None,
) -> pd.DataFrame:
    """Angle-averaged S over trusted q.

    Columns: ``q`` (1/length, bin mean), ``qD``, ``s``, ``s_err`` (spread over the
    bin's modes / sqrt(``n_modes``)), ``count`` (grid points), ``n_modes``
    (independent modes: count × ½ × the taper's mode fraction). Bins of width
    ``bin_width`` (default :func:`grid_step`) centred on k·width. A list of factors
    (frames of one state whose boxes differ, so that their grids cannot be averaged
    index by index) is pooled point by point; ``qD`` then uses their mean D.
    """
    factors = [factor] if isinstance(factor, StructureFactor) else list(factor)
    width = bin_width or grid_step(factors[0])
    q, s = [], []
    for f in factors:
        qx, qy = np.meshgrid(f.qx, f.qy, indexing="ij")
        mask = f.trusted()
        q.append(np.hypot(qx, qy)[mask])
        s.append(f.s[mask])
    modes = 0.5 * float(np.mean([f.mode_fraction for f in factors]))
    out = _binned(np.concatenate(q), np.concatenate(s), width, modes)
    out.insert(1, "qD", out["q"] * np.mean([f.diameter for f in factors]))
    return out[["q", "qD", "s", "s_err", "count", "n_modes"]]


def cuts(
    factor: StructureFactor,
    *,
    width: float | None = None,
    bin_width: float | None = None,
) -> pd.DataFrame:
    """S along the cuts qx′ = 0 and qy′ = 0 of the analysis frame (see :func:`to_principal`).

    A grid point is on the cut qx′ = 0 when |qx′| <= width/2 and is binned by |qy′|
    (and the other way round). ``width`` defaults to :func:`grid_step` — in an
    axis-aligned frame exactly one grid line. Columns: ``cut`` ("qx=0" or "qy=0"),
    ``q`` (1/length, along the cut), ``qD``, ``s``, ``s_err``, ``count``, ``n_modes``
    (as in :func:`radial_average`); the width used is in ``attrs["width"]``.
    """
    step = grid_step(factor)
    width = width or step
    bin_width = bin_width or step
    qxp, qyp = factor.q_frame()
    mask = factor.trusted()
    parts = []
    for name, perp, along in (("qx=0", qxp, qyp), ("qy=0", qyp, qxp)):
        on = mask & (np.abs(perp) <= width / 2)
        part = _binned(np.abs(along[on]), factor.s[on], bin_width, 0.5 * factor.mode_fraction)
        part.insert(0, "cut", name)
        parts.append(part)
    out = pd.concat(parts, ignore_index=True)
    out.insert(2, "qD", out["q"] * factor.diameter)
    out.attrs["width"] = float(width)
    return out[["cut", "q", "qD", "s", "s_err", "count", "n_modes"]]


def real_space_correlation(
    frames: Sequence[pd.DataFrame],
    *,
    value: str = "gamma",
    box: tuple[float, float] | Sequence[tuple[float, float]] | None = None,
    window: tuple[float, float, float, float] | None = None,
    region: Region | None = None,
    centre: tuple[float, float] | None = None,
    angle: float = 0.0,
    r_max: float | None = None,
    width: float | None = None,
    bin_width: float | None = None,
) -> pd.DataFrame:
    """⟨δΓ(r) δΓ(0)⟩ / ⟨δΓ²⟩ along the axes x′ (at ``angle``, rad) and y′ = x′ + 90°.

    Pairs of grains (minimum image with ``box``, one (Lx, Ly) for all frames or one
    per frame; only grains inside ``window`` (x0, y0, x1, y1) or ``region``
    otherwise) whose separation's perpendicular component is <= width/2 are binned
    by |parallel component| in bins of ``bin_width`` centred on k·bin_width (bin 0
    holds each grain with itself). With ``centre`` the axes are local: x′ at
    ``angle`` from the radial direction at each pair's midpoint (polar frames of an
    annular cell). δΓ is taken from each frame's mean; ⟨δΓ²⟩ is pooled over frames.
    Defaults: width = D, bin_width = D/2, r_max = 10 D (D :func:`small_diameter`).
    Columns: ``axis`` ("x'" or "y'"), ``r``, ``rD`` (= r/D), ``c``, ``count``.
    """
    if sum(v is not None for v in (box, window, region)) != 1:
        raise InputError("real_space_correlation: give exactly one of box, window or region")
    d = small_diameter(np.concatenate([f["r"].to_numpy(dtype=float) for f in frames]))
    width, bin_width, r_max = width or d, bin_width or d / 2, r_max or 10 * d
    nbin = int(np.floor(r_max / bin_width + 0.5)) + 1
    total, count = np.zeros((2, nbin)), np.zeros((2, nbin))
    var_sum, var_n = 0.0, 0
    boxes = [box] * len(frames) if box is None or np.ndim(box) == 1 else list(box)
    if len(boxes) != len(frames):
        raise InputError(f"real_space_correlation: {len(boxes)} boxes for {len(frames)} frames")
    for table, box in zip(frames, boxes, strict=True):
        pos = table[["x", "y"]].to_numpy(dtype=float)
        g = table[value].to_numpy(dtype=float)
        if window is not None:
            x0, y0, x1, y1 = window
            inside = (pos[:, 0] >= x0) & (pos[:, 0] < x1) & (pos[:, 1] >= y0) & (pos[:, 1] < y1)
            pos, g = pos[inside], g[inside]
        elif region is not None:
            inside = region.contains(pos[:, 0], pos[:, 1])
            pos, g = pos[inside], g[inside]
        if len(g) < 2:
            raise InputError(f"real_space_correlation: {len(g)} grain(s) in a frame, need >= 2")
        dg = g - g.mean()
        var_sum, var_n = var_sum + np.sum(dg ** 2), var_n + len(dg)
        lengths = None if box is None else np.asarray(box, dtype=float)
        if lengths is None:
            tree = cKDTree(pos)
        else:
            wrapped = np.mod(pos, lengths)
            tree = cKDTree(np.where(wrapped >= lengths, 0.0, wrapped), boxsize=lengths)
        pairs = tree.query_pairs(r_max + bin_width + width, output_type="ndarray")
        sep = pos[pairs[:, 1]] - pos[pairs[:, 0]]
        if lengths is not None:
            sep -= lengths * np.round(sep / lengths)
        if centre is None:
            theta = np.full(len(sep), float(angle))
        else:
            mid = pos[pairs[:, 0]] + 0.5 * sep - np.asarray(centre, dtype=float)
            theta = np.arctan2(mid[:, 1], mid[:, 0]) + angle
        along_x = sep[:, 0] * np.cos(theta) + sep[:, 1] * np.sin(theta)
        along_y = -sep[:, 0] * np.sin(theta) + sep[:, 1] * np.cos(theta)
        product = dg[pairs[:, 0]] * dg[pairs[:, 1]]
        for a, (along, perp) in enumerate(((along_x, along_y), (along_y, along_x))):
            k = np.rint(np.abs(along) / bin_width).astype(int)
            use = (np.abs(perp) <= width / 2) & (k < nbin)
            total[a] += np.bincount(k[use], weights=product[use], minlength=nbin)
            count[a] += np.bincount(k[use], minlength=nbin)
            total[a, 0] += np.sum(dg ** 2)  # each grain with itself
            count[a, 0] += len(dg)
    variance = var_sum / var_n
    rows = []
    for a, name in ((0, "x'"), (1, "y'")):
        for k in np.flatnonzero(count[a]):
            rows.append({"axis": name, "r": k * bin_width, "rD": k * bin_width / d,
                         "c": total[a, k] / count[a, k] / variance, "count": int(count[a, k])})
    return pd.DataFrame(rows, columns=["axis", "r", "rD", "c", "count"])
