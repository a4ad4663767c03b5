"""Fourier-space and real-space pressure correlations (DESIGN.md §5).

Per frame, over the N grains inside the analysed window::

    δΓ_i = Γ_i − ⟨Γ⟩,   S(q) = (1/N) |Σ_i δΓ_i e^{−i q·r_i}|²,   q = 2π (n/Lx, m/Ly)

with q = 0 dropped (NaN). A periodic cell (``box=(Lx, Ly)``) uses the sum as
written. An open window (``window=(x0, y0, x1, y1)``) multiplies δΓ_i by a Hann
taper w_i = sin²(π(x−x0)/Lx) sin²(π(y−y0)/Ly), takes the weighted mean for ⟨Γ⟩
and divides by Σ w_i² instead of N; only |q| > 2π/min(Lx, Ly) is trusted there
(:attr:`StructureFactor.q_trust`).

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
        raise ValueError(f"fourier_sum: method must be auto, nufft or direct, got {method!r}")
    lib = _finufft() if method in ("auto", "nufft") else None
    if method == "nufft" and lib is None:
        raise ImportError("fourier_sum: method='nufft' needs finufft "
                          "(pip install photoforce[fast])")
    # phases in [−π, π): exact for integer modes (the sum is 2π-periodic in each phase)
    tx = np.mod(2 * np.pi * x / lx + np.pi, 2 * np.pi) - np.pi
    ty = np.mod(2 * np.pi * y / ly + np.pi, 2 * np.pi) - np.pi
    if lib is not None:
        return lib.nufft2d1(tx, ty, c, (mx, my), isign=-1, eps=eps)
    nx, ny = mode_numbers(mx), mode_numbers(my)
    batch = c.reshape(-1, len(x)).T
    out = np.empty((mx, my, batch.shape[1]), dtype=complex)
    chunk = max(1, 2_000_000 // max(len(x) * my, 1))
    for start in range(0, mx, chunk):
        rows = nx[start:start + chunk]
        phase = rows[:, None, None] * tx[None, None, :] + ny[None, :, None] * ty[None, None, :]
        out[start:start + chunk] = np.exp(-1j * phase) @ batch
    return np.moveaxis(out, -1, 0).reshape(c.shape[:-1] + (mx, my))


@dataclasses.dataclass(frozen=True)
class StructureFactor:
    """S(q) on the grid q = 2π (n/Lx, m/Ly) of one state (one frame or a frame average).

    ``s[a, b]`` at (``qx[a]``, ``qy[b]``), NaN at q = 0; ``angle`` (rad) is the
    direction of the analysis frame's x′ axis (set by :func:`to_principal`);
    ``q_trust``: only |q| > q_trust is trusted (0 for a periodic cell); ``gamma``
    is γ = ⟨Γ_i⟩ per grain, ``diameter`` D the mean grain diameter.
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

    def q_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """(qx′, qy′): every grid point's components in the analysis frame, (mx, my) each."""
        qx, qy = np.meshgrid(self.qx, self.qy, indexing="ij")
        ca, sa = np.cos(self.angle), np.sin(self.angle)
        return qx * ca + qy * sa, -qx * sa + qy * ca

    def trusted(self) -> np.ndarray:
        """Boolean (mx, my) mask: finite S and |q| > q_trust."""
        qx, qy = np.meshgrid(self.qx, self.qy, indexing="ij")
        return np.isfinite(self.s) & (np.hypot(qx, qy) > self.q_trust)


def structure_factor(
    grains: pd.DataFrame,
    *,
    value: str = "gamma",
    box: tuple[float, float] | None = None,
    window: tuple[float, float, float, float] | None = None,
    shape: tuple[int, int] | None = None,
    method: str = "auto",
    eps: float = 1e-10,
) -> StructureFactor:
    """S(q) of one frame from a grain table with ``x, y, r`` and ``value`` (default Γ).

    Give ``box=(Lx, Ly)`` for a periodic cell or ``window=(x0, y0, x1, y1)`` for an
    open window (grains with centres inside it are used, Hann taper). ``shape``
    defaults to ``2·ceil(L/D)`` modes per axis (|q|D up to about 2π). Raises
    ValueError (one line) for fewer than 2 grains or non-finite values.
    """
    if (box is None) == (window is None):
        raise ValueError("structure_factor: give exactly one of box (periodic) or window (open)")
    missing = [col for col in ("x", "y", "r", value) if col not in grains.columns]
    if missing:
        raise ValueError(f"structure_factor: grain table lacks column(s) {', '.join(missing)}")
    x, y = grains["x"].to_numpy(dtype=float), grains["y"].to_numpy(dtype=float)
    if window is not None:
        x0, y0, x1, y1 = (float(v) for v in window)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"structure_factor: window {window} must have x1 > x0 and y1 > y0")
        inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        grains, x, y = grains[inside], x[inside] - x0, y[inside] - y0
        lx, ly = x1 - x0, y1 - y0
        weight = np.sin(np.pi * x / lx) ** 2 * np.sin(np.pi * y / ly) ** 2
        q_trust = 2 * np.pi / min(lx, ly)
    else:
        lx, ly = (float(v) for v in box)
        weight, q_trust = np.ones(len(x)), 0.0
    if len(grains) < 2:
        raise ValueError(f"structure_factor: {len(grains)} grain(s) in the window, need at least 2")
    values = grains[value].to_numpy(dtype=float)
    if not np.isfinite(values).all() or not np.isfinite(x).all() or not np.isfinite(y).all():
        raise ValueError(f"structure_factor: non-finite x, y or {value!r} in the grain table")
    diameter = 2.0 * float(grains["r"].mean())
    if shape is None:
        shape = tuple(2 * int(np.ceil(length / diameter)) for length in (lx, ly))
    mean = np.sum(weight * values) / np.sum(weight)
    f = fourier_sum(x, y, weight * (values - mean), lengths=(lx, ly), shape=shape,
                    method=method, eps=eps)
    s = np.abs(f) ** 2 / np.sum(weight ** 2)
    qx, qy = 2 * np.pi * mode_numbers(shape[0]) / lx, 2 * np.pi * mode_numbers(shape[1]) / ly
    s[shape[0] // 2, shape[1] // 2] = np.nan
    return StructureFactor(qx=qx, qy=qy, s=s, n_grains=float(len(grains)), n_frames=1,
                           gamma=float(values.mean()), diameter=diameter, q_trust=q_trust)


def average_frames(factors: Sequence[StructureFactor], *, rtol: float = 0.02) -> StructureFactor:
    """Average S(q) over frames of one state, index by index on the q grid.

    The grids must have the same shape and agree to ``rtol`` (relative); q, γ, N
    and D are averaged with the frames' weights (``n_frames``).
    """
    if not factors:
        raise ValueError("average_frames: no frames given")
    first = factors[0]
    for f in factors[1:]:
        if f.s.shape != first.s.shape:
            raise ValueError(f"average_frames: q grid shapes differ ({f.s.shape} vs "
                             f"{first.s.shape})")
        for q, q0 in ((f.qx, first.qx), (f.qy, first.qy)):
            if np.ptp(q0) > 0 and abs(np.ptp(q) / np.ptp(q0) - 1) > rtol:
                raise ValueError(f"average_frames: box sizes differ by more than rtol={rtol}")
    w = np.array([f.n_frames for f in factors], dtype=float)

    def mean(values):
        return np.tensordot(w, np.asarray(values, dtype=float), axes=1) / w.sum()

    return StructureFactor(
        qx=mean([f.qx for f in factors]), qy=mean([f.qy for f in factors]),
        s=mean([f.s for f in factors]), n_grains=float(mean([f.n_grains for f in factors])),
        n_frames=int(w.sum()), gamma=float(mean([f.gamma for f in factors])),
        diameter=float(mean([f.diameter for f in factors])),
        q_trust=max(f.q_trust for f in factors), angle=first.angle)


def z_iso(friction: float) -> float:
    """Isostatic contact number in 2D: 4 for frictionless disks, 3 with friction."""
    return 4.0 if friction == 0 else 3.0


def k_factor(gamma, *, z: float, z_iso: float, c: float = 2.0):
    """K(γ) = (z_iso/2 + c (z − z_iso)²) / γ²  (1/(unit of Γ)²); γ may be an array."""
    return (z_iso / 2 + c * (z - z_iso) ** 2) / np.asarray(gamma, dtype=float) ** 2


def scaled(factor: StructureFactor, *, z: float, z_iso: float, c: float = 2.0) -> StructureFactor:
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


def _binned(q: np.ndarray, s: np.ndarray, width: float) -> pd.DataFrame:
    """Bin values s by round(q / width) > 0: mean q, mean s, its error, count."""
    k = np.rint(q / width).astype(int)
    keep = k > 0
    frame = pd.DataFrame({"k": k[keep], "q": q[keep], "s": s[keep]})
    g = frame.groupby("k")
    out = pd.DataFrame({"q": g["q"].mean(), "s": g["s"].mean(), "count": g["s"].size()})
    # S(q) = S(−q): only half the points of a bin are independent
    spread = g["s"].std(ddof=0).fillna(0.0)
    out["s_err"] = spread / np.sqrt(np.maximum(out["count"] / 2, 1))
    return out.reset_index(drop=True)


def radial_average(
    factor: StructureFactor | Sequence[StructureFactor],
    *,
    bin_width: float | None = None,
) -> pd.DataFrame:
    """Angle-averaged S over trusted q: ``q`` (1/length), ``qD``, ``s``, ``s_err``, ``count``.

    Bins of width ``bin_width`` (default: the finer grid spacing) centred on k·width.
    A list of factors (frames of one state whose boxes differ, so that their grids
    cannot be averaged index by index) is pooled point by point; ``qD`` then uses
    their mean D.
    """
    factors = [factor] if isinstance(factor, StructureFactor) else list(factor)
    width = bin_width or min(np.diff(factors[0].qx[:2])[0], np.diff(factors[0].qy[:2])[0])
    q, s = [], []
    for f in factors:
        qx, qy = np.meshgrid(f.qx, f.qy, indexing="ij")
        mask = f.trusted()
        q.append(np.hypot(qx, qy)[mask])
        s.append(f.s[mask])
    out = _binned(np.concatenate(q), np.concatenate(s), width)
    out.insert(1, "qD", out["q"] * np.mean([f.diameter for f in factors]))
    return out[["q", "qD", "s", "s_err", "count"]]


def cuts(
    factor: StructureFactor,
    *,
    width: float | None = None,
    bin_width: float | None = None,
) -> pd.DataFrame:
    """S along the cuts qx′ = 0 and qy′ = 0 of the analysis frame (see :func:`to_principal`).

    A grid point is on the cut qx′ = 0 when |qx′| <= width/2 and is binned by |qy′|
    (and the other way round). ``width`` defaults to the finer grid spacing — in an
    axis-aligned frame exactly one grid line. Columns: ``cut`` ("qx=0" or "qy=0"),
    ``q`` (1/length, along the cut), ``qD``, ``s``, ``s_err``, ``count``; the width
    used is in ``attrs["width"]``.
    """
    step = min(np.diff(factor.qx[:2])[0], np.diff(factor.qy[:2])[0])
    width = width or step
    bin_width = bin_width or step
    qxp, qyp = factor.q_frame()
    mask = factor.trusted()
    parts = []
    for name, perp, along in (("qx=0", qxp, qyp), ("qy=0", qyp, qxp)):
        on = mask & (np.abs(perp) <= width / 2)
        part = _binned(np.abs(along[on]), factor.s[on], bin_width)
        part.insert(0, "cut", name)
        parts.append(part)
    out = pd.concat(parts, ignore_index=True)
    out.insert(2, "qD", out["q"] * factor.diameter)
    out.attrs["width"] = float(width)
    return out[["cut", "q", "qD", "s", "s_err", "count"]]


def real_space_correlation(
    frames: Sequence[pd.DataFrame],
    *,
    value: str = "gamma",
    box: tuple[float, float] | Sequence[tuple[float, float]] | None = None,
    window: tuple[float, float, float, float] | None = None,
    angle: float = 0.0,
    r_max: float | None = None,
    width: float | None = None,
    bin_width: float | None = None,
) -> pd.DataFrame:
    """⟨δΓ(r) δΓ(0)⟩ / ⟨δΓ²⟩ along the axes x′ (at ``angle``, rad) and y′ = x′ + 90°.

    Pairs of grains (minimum image with ``box``, one (Lx, Ly) for all frames or one
    per frame; only grains inside ``window`` otherwise) whose separation's
    perpendicular component is <= width/2 are binned by |parallel component| in bins
    of ``bin_width`` centred on k·bin_width (bin 0 holds each grain with itself).
    δΓ is taken from each frame's mean; ⟨δΓ²⟩ is pooled over frames. Defaults:
    width = D, bin_width = D/2, r_max = 10 D (D the mean diameter). Columns:
    ``axis`` ("x'" or "y'"), ``r``, ``rD`` (= r/D), ``c``, ``count``.
    """
    if (box is None) == (window is None):
        raise ValueError("real_space_correlation: give exactly one of box or window")
    d = 2.0 * float(np.mean([f["r"].mean() for f in frames]))
    width, bin_width, r_max = width or d, bin_width or d / 2, r_max or 10 * d
    axes = np.array([[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]])
    nbin = int(np.floor(r_max / bin_width + 0.5)) + 1
    total, count = np.zeros((2, nbin)), np.zeros((2, nbin))
    var_sum, var_n = 0.0, 0
    boxes = [box] * len(frames) if box is None or np.ndim(box) == 1 else list(box)
    if len(boxes) != len(frames):
        raise ValueError(f"real_space_correlation: {len(boxes)} boxes for {len(frames)} frames")
    for table, box in zip(frames, boxes, strict=True):
        pos = table[["x", "y"]].to_numpy(dtype=float)
        g = table[value].to_numpy(dtype=float)
        if window is not None:
            x0, y0, x1, y1 = window
            inside = (pos[:, 0] >= x0) & (pos[:, 0] < x1) & (pos[:, 1] >= y0) & (pos[:, 1] < y1)
            pos, g = pos[inside], g[inside]
        if len(g) < 2:
            raise ValueError(f"real_space_correlation: {len(g)} grain(s) in a frame, need >= 2")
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
        product = dg[pairs[:, 0]] * dg[pairs[:, 1]]
        for a in (0, 1):
            along, perp = np.abs(sep @ axes[a]), np.abs(sep @ axes[1 - a])
            k = np.rint(along / bin_width).astype(int)
            use = (perp <= width / 2) & (k < nbin)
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
