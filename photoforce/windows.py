"""Analysis regions, their boundary-distance tapers and the smallest trusted q.

An open (non-periodic) packing is analysed inside the region its grains fill,
not inside a bounding rectangle (DESIGN.md §5): a rectangle around an annular
cell has its largest weights in the empty hole. A :class:`Region` is

- ``annulus``: centre, inner and outer radius (inner radius 0: a disk), and
  optionally an angular sector ``theta`` (rad, from +x towards +y, y down);
- ``polygon``: vertices, given by the user (a rectangle is one);
- ``mask``: a grid of inside/outside found from the grains themselves
  (:func:`grain_mask`: every grain disc, closed over gaps up to a grain
  diameter — an alpha-shape-like concave hull).

Every kind answers the same questions: the signed distance of points to the
boundary (:meth:`Region.distance`, > 0 inside), the narrowest extent
(:meth:`Region.width`, the diameter of the largest inscribed circle), the
area, and a JSON-able description. :func:`taper` turns the distance into
weights w = sin²(π/2 · min(d/d_taper, 1)) (0 outside), :func:`trusted_q` gives
2π / width, and :func:`fit_region` finds the region from grain centres: an
annulus when the grains fill a ring, otherwise the mask.

Units: whatever the positions are in (m in the library); angles in rad.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from photoforce.errors import InputError


@dataclasses.dataclass(frozen=True, eq=False)
class Region:
    """A region of the plane; build one with :func:`annulus`, :func:`polygon` or :func:`grain_mask`.

    ``centre``, ``r_in``, ``r_out`` and ``theta`` (an angular sector (θ0, θ1), rad,
    or None for the whole ring) describe an annulus; ``vertices`` ((k, 2)) a
    polygon; ``origin`` (x0, y0 of cell [0, 0]'s centre), ``spacing`` and
    ``signed`` (the signed distance on the grid) a mask.
    """

    kind: str
    centre: tuple[float, float] | None = None
    r_in: float = 0.0
    r_out: float = 0.0
    theta: tuple[float, float] | None = None
    vertices: np.ndarray | None = None
    origin: tuple[float, float] | None = None
    spacing: float = 0.0
    signed: np.ndarray | None = None

    def distance(self, x, y) -> np.ndarray:
        """Signed distance (length units) of points to the boundary: > 0 inside, < 0 outside."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        if self.kind == "annulus":
            return _annulus_distance(self, x, y)
        if self.kind == "polygon":
            return _polygon_distance(self.vertices, x, y)
        return _grid_value(self, x, y)

    def contains(self, x, y) -> np.ndarray:
        """Boolean array: the point lies inside the region."""
        return self.distance(x, y) > 0

    def width(self) -> float:
        """Narrowest extent: the diameter of the largest circle inside the region (length)."""
        if self.kind == "annulus" and self.theta is None:
            return float(self.r_out - self.r_in) if self.r_in > 0 else 2.0 * float(self.r_out)
        if self.kind == "mask":
            return 2.0 * float(self.signed.max())
        x0, y0, x1, y1 = self.bounds()
        step = max(x1 - x0, y1 - y0) / 400
        gx, gy = np.meshgrid(np.arange(x0, x1 + step, step), np.arange(y0, y1 + step, step))
        return 2.0 * float(self.distance(gx, gy).max())

    def bounds(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1): the bounding rectangle."""
        if self.kind == "annulus":
            if self.theta is None:
                cx, cy = self.centre
                return (cx - self.r_out, cy - self.r_out, cx + self.r_out, cy + self.r_out)
            t = np.linspace(*self.theta, 181)
            rim = np.concatenate([self.r_in * np.exp(1j * t), self.r_out * np.exp(1j * t)])
            rim = rim + complex(*self.centre)
            return (rim.real.min(), rim.imag.min(), rim.real.max(), rim.imag.max())
        if self.kind == "polygon":
            lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
            return (lo[0], lo[1], hi[0], hi[1])
        nx, ny = self.signed.shape
        x0, y0 = self.origin
        return (x0, y0, x0 + (nx - 1) * self.spacing, y0 + (ny - 1) * self.spacing)

    def area(self) -> float:
        """Area (length²)."""
        if self.kind == "annulus":
            full = np.pi * (self.r_out ** 2 - self.r_in ** 2)
            return float(full if self.theta is None
                         else full * (self.theta[1] - self.theta[0]) / (2 * np.pi))
        if self.kind == "polygon":
            x, y = self.vertices[:, 0], self.vertices[:, 1]
            return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
        return float(np.count_nonzero(self.signed > 0) * self.spacing ** 2)

    def sector(self, theta0: float, theta1: float) -> Region:
        """The part of an annulus between the angles θ0 < θ1 (rad)."""
        if self.kind != "annulus":
            raise InputError(f"Region.sector: only an annulus has sectors, not a {self.kind}")
        return dataclasses.replace(self, theta=(float(theta0), float(theta1)))

    def describe(self, scale: float = 1.0) -> dict:
        """The region as plain numbers for JSON (lengths divided by ``scale``)."""
        out = {"kind": self.kind, "width": self.width() / scale, "area": self.area() / scale ** 2}
        if self.kind == "annulus":
            out.update(centre=[c / scale for c in self.centre], r_in=self.r_in / scale,
                       r_out=self.r_out / scale,
                       theta=None if self.theta is None else list(self.theta))
        elif self.kind == "polygon":
            out["vertices"] = (self.vertices / scale).tolist()
        else:
            out.update(bounds=[b / scale for b in self.bounds()], spacing=self.spacing / scale)
        return out


def annulus(centre, r_in: float, r_out: float) -> Region:
    """The ring r_in < |x − centre| < r_out (r_in = 0: a disk)."""
    if not 0 <= r_in < r_out:
        raise InputError(f"annulus: need 0 <= r_in < r_out, got r_in={r_in}, r_out={r_out}")
    cx, cy = (float(v) for v in centre)
    return Region("annulus", centre=(cx, cy), r_in=float(r_in), r_out=float(r_out))


def polygon(vertices) -> Region:
    """A simple polygon from its (k, 2) vertices, in order (either orientation)."""
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3 or not np.isfinite(v).all():
        raise InputError(f"polygon: need at least 3 finite (x, y) vertices, got shape {v.shape}")
    region = Region("polygon", vertices=v)
    if region.area() <= 0:
        raise InputError("polygon: the vertices enclose no area")
    return region


def rectangle(x0: float, y0: float, x1: float, y1: float) -> Region:
    """The rectangle x0 < x < x1, y0 < y < y1 (a polygon)."""
    if not (x1 > x0 and y1 > y0):
        raise InputError(f"rectangle: need x1 > x0 and y1 > y0, got {(x0, y0, x1, y1)}")
    return polygon([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])


def _annulus_distance(region: Region, x, y):
    dx, dy = x - region.centre[0], y - region.centre[1]
    rho = np.hypot(dx, dy)
    d = region.r_out - rho
    if region.r_in > 0:
        d = np.minimum(d, rho - region.r_in)
    if region.theta is None:
        return d
    t0, t1 = region.theta
    mid, half = 0.5 * (t0 + t1), 0.5 * (t1 - t0)
    off = np.abs(np.angle(np.exp(1j * (np.arctan2(dy, dx) - mid))))  # |angle from the mid-line|
    # distance to the nearer radial edge (its half-line from the centre)
    gap = np.where(half - off < np.pi / 2, rho * np.sin(np.clip(half - off, -np.pi / 2, None)),
                   rho)
    return np.minimum(d, gap)


def _polygon_distance(vertices: np.ndarray, x, y):
    """Signed distance to a polygon: nearest edge, sign from the even-odd rule."""
    shape = np.shape(x)
    p = np.column_stack((np.ravel(x), np.ravel(y)))
    a, b = vertices, np.roll(vertices, -1, axis=0)
    best = np.full(len(p), np.inf)
    inside = np.zeros(len(p), dtype=bool)
    for (ax, ay), (bx, by) in zip(a, b, strict=True):
        ex, ey = bx - ax, by - ay
        t = np.clip(((p[:, 0] - ax) * ex + (p[:, 1] - ay) * ey) / (ex * ex + ey * ey), 0, 1)
        best = np.minimum(best, np.hypot(p[:, 0] - ax - t * ex, p[:, 1] - ay - t * ey))
        crosses = (ay > p[:, 1]) != (by > p[:, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            at = ax + (p[:, 1] - ay) * ex / ey
        inside ^= crosses & (p[:, 0] < at)
    return np.where(inside, best, -best).reshape(shape)


def _grid_value(region: Region, x, y):
    """Bilinear interpolation of the mask's signed distance; far outside: the edge value."""
    fx = (x - region.origin[0]) / region.spacing
    fy = (y - region.origin[1]) / region.spacing
    return ndimage.map_coordinates(region.signed, [np.ravel(fx), np.ravel(fy)], order=1,
                                   mode="nearest").reshape(np.shape(x))


def grain_mask(x, y, r, *, spacing: float | None = None, closing: float | None = None) -> Region:
    """The region the grains fill, as a mask: grain discs closed over gaps up to ``closing``.

    Grid cells within r_max + closing of a grain centre are dilated, then eroded by
    ``closing``, so the boundary runs along the outer grains' rims and voids
    narrower than about 2·closing are filled; a larger hole (an annular cell's
    inner wall) stays out.

    Parameters
    ----------
    x, y, r
        Grain centres and radii (length).
    spacing
        Grid spacing (length; default half the median radius).
    closing
        Closing radius (length; default the largest grain diameter).

    Returns
    -------
    Region
        Of kind ``"mask"``, with the signed distance to its boundary on the grid.
    """
    x, y, r = (np.asarray(v, dtype=float) for v in (x, y, r))
    if len(x) < 3:
        raise InputError(f"grain_mask: {len(x)} grain(s), need at least 3")
    r_max = float(r.max())
    closing = 2.0 * r_max if closing is None else float(closing)
    spacing = 0.5 * float(np.median(r)) if spacing is None else float(spacing)
    margin = r_max + closing + 2 * spacing
    x0, y0 = x.min() - margin, y.min() - margin
    nx = int(np.ceil((x.max() + margin - x0) / spacing)) + 1
    ny = int(np.ceil((y.max() + margin - y0) / spacing)) + 1
    gx, gy = np.meshgrid(x0 + spacing * np.arange(nx), y0 + spacing * np.arange(ny),
                         indexing="ij")
    near, _ = cKDTree(np.column_stack((x, y))).query(
        np.column_stack((gx.ravel(), gy.ravel())), distance_upper_bound=r_max + closing)
    dilated = np.isfinite(near).reshape(nx, ny)
    filled = ndimage.distance_transform_edt(dilated) * spacing > closing
    signed = (ndimage.distance_transform_edt(filled)
              - ndimage.distance_transform_edt(~filled)) * spacing
    # a cell centre inside is at least half a cell from the edge: shift to the edge
    signed = signed - np.sign(signed) * 0.5 * spacing
    return Region("mask", origin=(float(x0), float(y0)), spacing=spacing, signed=signed)


def _ring_fit(x, y, centre, sectors: int = 72):
    """Concentric circles through the innermost and outermost centre of each angular sector.

    Linear least squares for x² + y² = 2 cx x + 2 cy y + a (inner) or + b (outer);
    returns (centre, inner indices, outer indices, R_inner, R_outer) or None.
    """
    dx, dy = x - centre[0], y - centre[1]
    rho, angle = np.hypot(dx, dy), np.arctan2(dy, dx)
    k = np.floor((angle + np.pi) / (2 * np.pi) * sectors).astype(int) % sectors
    inner, outer = [], []
    for s in np.unique(k):
        members = np.flatnonzero(k == s)
        inner.append(members[np.argmin(rho[members])])
        outer.append(members[np.argmax(rho[members])])
    if len(inner) < sectors // 2:
        return None
    idx = np.concatenate([inner, outer])
    design = np.column_stack((2 * x[idx], 2 * y[idx], np.r_[np.ones(len(inner)),
                                                           np.zeros(len(outer))],
                              np.r_[np.zeros(len(inner)), np.ones(len(outer))]))
    cx, cy, a, b = np.linalg.lstsq(design, x[idx] ** 2 + y[idx] ** 2, rcond=None)[0]
    r2_in, r2_out = a + cx * cx + cy * cy, b + cx * cx + cy * cy
    if r2_in <= 0 or r2_out <= r2_in:
        return None
    return (cx, cy), np.array(inner), np.array(outer), np.sqrt(r2_in), np.sqrt(r2_out)


def fit_annulus(x, y, r) -> Region | None:
    """An annulus through the rims of the innermost and outermost grains, or None.

    The centre and the two circles of grain centres are fitted together (three
    rounds, re-sectoring about the new centre); the walls lie one median grain
    radius inside the inner circle and outside the outer one. None when the
    centres do not surround a point (fewer than half of 72 sectors hold grains) or
    more than 1 % of them lie outside the ring (a disk has no hole).
    """
    x, y, r = (np.asarray(v, dtype=float) for v in (x, y, r))
    centre = (float(x.mean()), float(y.mean()))
    fit = None
    for _ in range(3):
        fit = _ring_fit(x, y, centre)
        if fit is None:
            return None
        centre = fit[0]
    (cx, cy), inner, outer, r_inner, r_outer = fit
    r_in = r_inner - float(np.median(r[inner]))
    r_out = r_outer + float(np.median(r[outer]))
    if r_in <= 0:
        return None
    ring = annulus((cx, cy), r_in, r_out)
    if np.count_nonzero(ring.distance(x, y) < -float(np.max(r))) > 0.01 * len(x):
        return None  # more than 1 % of the centres outside it (in the hole): not a ring
    return ring


def fit_region(x, y, r, *, kind: str = "auto", spacing: float | None = None) -> Region:
    """The region a packing fills, from its grains.

    Parameters
    ----------
    x, y, r
        Grain centres and radii (length).
    kind
        ``"annulus"`` (:func:`fit_annulus`; a one-line InputError when none fits),
        ``"mask"`` (:func:`grain_mask`) or ``"auto"``: the annulus when the grains
        fill a ring — its hole is real (inner radius above two grain diameters) and
        it agrees with the mask to 90 % (intersection over union) — else the mask.
    spacing
        Grid spacing of the mask (length; default :func:`grain_mask`'s).

    Returns
    -------
    Region
    """
    if kind not in ("auto", "annulus", "mask"):
        raise InputError(f"fit_region: kind must be auto, annulus or mask, got {kind!r}")
    mask = grain_mask(x, y, r, spacing=spacing)
    if kind == "mask":
        return mask
    ring = fit_annulus(x, y, r)
    if kind == "annulus":
        if ring is None:
            raise InputError("region: the grains do not surround a centre (no annulus fits)")
        return ring
    if ring is None or ring.r_in < 4 * float(np.max(r)):
        return mask
    x0, y0, _, _ = mask.bounds()
    nx, ny = mask.signed.shape
    gx, gy = np.meshgrid(x0 + mask.spacing * np.arange(nx), y0 + mask.spacing * np.arange(ny),
                         indexing="ij")
    inside = mask.signed > 0
    both = np.count_nonzero(inside & ring.contains(gx, gy)) * mask.spacing ** 2
    union = np.count_nonzero(inside) * mask.spacing ** 2 + ring.area() - both
    return ring if both >= 0.9 * union else mask


def taper(region: Region, x, y, *, width: float) -> np.ndarray:
    """Weights w = sin²(π/2 · min(d/width, 1)) from the distance d to the boundary; 0 outside.

    Parameters
    ----------
    region
        The region.
    x, y
        Points (length), any shape.
    width
        How far in from the boundary the weights reach 1 (length).

    Returns
    -------
    numpy.ndarray
        w in [0, 1], the shape of ``x``.
    """
    if not width > 0:
        raise InputError(f"taper: width must be > 0, got {width}")
    d = region.distance(x, y)
    return np.where(d > 0, np.sin(0.5 * np.pi * np.minimum(d / width, 1.0)) ** 2, 0.0)


def trusted_q(region: Region) -> float:
    """The smallest trusted |q| (1/length): 2π over the region's narrowest extent."""
    return 2 * np.pi / region.width()


def parse_region(spec: str, *, scale: float = 1.0) -> tuple[Region | None, str]:
    """A region from a command-line spec: (region or None, the kind to fit).

    ``auto``, ``annulus``, ``mask``: fit that kind to the grains (:func:`fit_region`);
    ``annulus:cx,cy,r_in,r_out``, ``disk:cx,cy,r``, ``rect:x0,y0,x1,y1``,
    ``polygon:x1,y1,x2,y2,…``: that region, numbers multiplied by ``scale`` (e.g.
    pixels to metres).
    """
    kind, _, numbers = spec.partition(":")
    if not numbers:
        if kind not in ("auto", "annulus", "mask"):
            raise InputError(f"region: {spec!r} is not auto, annulus, mask or "
                             "KIND:numbers (annulus, disk, rect, polygon)")
        return None, kind
    try:
        v = [float(t) * scale for t in numbers.split(",")]
    except ValueError:
        raise InputError(f"region: {spec!r}: the numbers must be comma-separated") from None
    counts = {"annulus": 4, "disk": 3, "rect": 4}
    if (kind in counts and len(v) != counts[kind]) or (
            kind == "polygon" and (len(v) < 6 or len(v) % 2)) or (
            kind not in counts and kind != "polygon"):
        raise InputError(f"region: {spec!r}: give annulus:cx,cy,r_in,r_out, disk:cx,cy,r, "
                         "rect:x0,y0,x1,y1 or polygon:x1,y1,x2,y2,x3,y3,…")
    build = {"annulus": lambda: annulus(v[:2], v[2], v[3]),
             "disk": lambda: annulus(v[:2], 0.0, v[2]), "rect": lambda: rectangle(*v),
             "polygon": lambda: polygon(np.reshape(v, (-1, 2)))}[kind]
    try:
        return build(), kind
    except ValueError as exc:
        raise InputError(f"region: {spec!r}: {exc}") from None

