"""The DEM engine: disks, neighbour lists and contact force laws; options; output tables.

Simulation units (see :mod:`photoforce.packing`): length in small-grain diameters, force
in k × one small diameter (k = 1, the normal contact stiffness), unit grain mass, so time
is in units of sqrt(m/k).

Force laws: a contact with overlap δ = r_i + r_j − d_ij > 0 carries the normal force
f_n = k δ (harmonic repulsion, pair energy k δ²/2; grain–wall: δ = r − gap, the same law).
Frictional contacts add a Cundall–Strack tangential spring with history: f_t = k_t ξ,
ξ advanced by the relative tangential motion of the contact points (rolling included)
and truncated to the Coulomb cone |f_t| ≤ μ f_n (slip). The minimisers that move a
:class:`Simulation` to balance are in :mod:`photoforce.packing.minimise`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from photoforce.packing.result import (
    DEFAULT_TANGENTIAL_STIFFNESS,
    Packing,
    PackingError,
    force_balance,
)
from photoforce.tables import WALL, WALL_NAMES

HEX_FRACTION = math.pi / math.sqrt(12.0)  # densest disk packing: no start can be denser
REBUILD_FRACTION = 0.8  # rebuild lists when the worst approach reaches this part of the skin
MIN_CONTACTS_FRICTIONLESS = 3  # fewer frictionless contacts cannot hold a disk in 2D
MIN_CONTACTS_FRICTIONAL = 2  # with friction, two contacts can
SIZE_CLASS_TOLERANCE = 1e-9  # relative: radii equal to the smallest up to round-off
WALL_AXIS = np.array([0, 0, 1, 1])  # left, right, top (y=0), bottom (y=Ly)
_WALL_SIGN = np.array([1.0, -1.0, 1.0, -1.0])  # gap = base·L + sign·coordinate
_WALL_BASE = np.array([0.0, 1.0, 0.0, 1.0])
_WALL_NORMAL = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])  # n̂_out
_WALL_TANGENT = np.array([[0.0, -1.0], [0.0, 1.0], [1.0, 0.0], [-1.0, 0.0]])  # t̂ = ẑ × n̂_out


@dataclass
class MinimiserOptions:
    """Minimiser options, the keywords of ``jammed_packing`` and ``shear_packing``.

    Attributes
    ----------
    tolerance : float
        Frictionless: target max net force per grain over ⟨f_n⟩ (dimensionless).
    pressure_tolerance : float
        Largest relative |Σaa − Γ*A/2| at the end of a FIRE run at a target Γ*/A.
    max_steps : int
        FIRE steps allowed in one relaxation.
    skin : float
        Neighbour-list skin, small diameters: pairs within r_i + r_j + skin are listed.
    dt_max : float
        FIRE time step limit, sqrt(m/k) (stable below ~2/ω_max ≈ 0.6).
    tangential_stiffness : float
        k_t / k (frictional only).
    friction_tolerance : float
        Frictional: target max net force and torque/r over ⟨f_n⟩ (dimensionless).
    initial_fraction : float
        Packing fraction of the random start, below :data:`HEX_FRACTION`.
    compression_friction : float
        μ while compressing (frictional packings; capped at their μ).
    """

    tolerance: float = 1e-12  # Newton's round-off floor at Γ/A ≥ 1e-4 (~1e-10 at 1e-5)
    pressure_tolerance: float = 1e-4  # Γ/A to 0.01 %: well inside any figure's resolution
    max_steps: int = 2_000_000  # a bound on a stuck run, far above what relaxations take
    skin: float = 0.3  # ~a third of a diameter: few rebuilds, short candidate lists
    dt_max: float = 0.5  # below the stability limit ~2/ω_max of unit masses with k = 1
    tangential_stiffness: float = DEFAULT_TANGENTIAL_STIFFNESS
    friction_tolerance: float = 1e-7  # damped MD with springs: slower than Newton's floor
    initial_fraction: float = 0.80  # below jamming (~0.84): the pressure sets the density
    compression_friction: float = 0.0  # frictionless compression packs densely

    @classmethod
    def from_keywords(cls, keywords: dict) -> MinimiserOptions:
        """Checked options from keyword arguments.

        Parameters
        ----------
        keywords : dict
            Option names to values; missing ones take the defaults.

        Raises
        ------
        PackingError
            For an unknown name, a non-positive tolerance, skin or stiffness, a negative
            ``compression_friction`` or an impossible ``initial_fraction``.
        """
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(keywords) - known)
        if unknown:
            raise PackingError(
                f"unknown minimiser option {unknown[0]!r} (known: {', '.join(sorted(known))})"
            )
        opts = cls(**keywords)
        if not opts.compression_friction >= 0:
            raise PackingError(f"minimiser option compression_friction must be >= 0, got "
                               f"{opts.compression_friction!r}")
        for name in ("tolerance", "pressure_tolerance", "skin", "dt_max",
                     "tangential_stiffness", "friction_tolerance"):
            if not getattr(opts, name) > 0:
                raise PackingError(f"minimiser option {name} must be > 0, got "
                                   f"{getattr(opts, name)!r}")
        if not 0 < opts.initial_fraction < HEX_FRACTION:
            raise PackingError(
                f"initial_fraction must be in (0, {HEX_FRACTION:.4f}) (hexagonal close "
                f"packing), got {opts.initial_fraction!r}: impossible packing fraction"
            )
        return opts


def history_keys(n: int, pair_i, pair_j, wall_i, wall_k):
    """Keys of tangential springs: i·N + j for pairs (i < j), N² + 4 i + wall for walls.

    Parameters
    ----------
    n : int
        Number of grains.
    pair_i, pair_j : array_like of int
        The pairs' grains.
    wall_i, wall_k : array_like of int
        The wall contacts' grains and wall indices (the order of ``WALL_NAMES``).
    """
    return pair_i * n + pair_j, n * n + len(WALL_NAMES) * wall_i + wall_k


def _coulomb(xi: np.ndarray, fn: np.ndarray, kt: float, mu: float) -> np.ndarray:
    """Springs ξ (length) truncated to the Coulomb cone |k_t ξ| ≤ μ f_n (slip)."""
    cap = mu * fn / kt
    return np.clip(xi, -cap, cap)


def worst_ratio(net, tq, mean_f) -> float:
    """max(|net|, |tq|) over ``mean_f``; 0 (nothing loaded) or inf (forces, no contacts).

    Parameters
    ----------
    net : numpy.ndarray
        (N, 2) net forces, k × small diameter.
    tq : numpy.ndarray or None
        (N,) torques over radii, k × small diameter; None when frictionless.
    mean_f : float
        ⟨f_n⟩, k × small diameter.
    """
    if mean_f == 0:
        return 0.0 if not np.abs(net).max() else np.inf
    worst = np.abs(net).max()
    if tq is not None:
        worst = max(worst, np.abs(tq).max())
    return float(worst / mean_f)


@dataclass
class Simulation:
    """Positions, radii, box and contact history of one packing under relaxation.

    A position is ``ref · box/ref_box + disp``: the reference (set at each neighbour-list
    rebuild) scaled affinely with the box, plus a displacement. Pair separations are
    ``dref · scale + disp_j − disp_i`` with dref the reference separation, so that the
    final Newton steps resolve positions far below the round-off of the coordinates.
    Tangential springs survive rebuilds in a history keyed by :func:`history_keys`.

    Parameters
    ----------
    ref : array_like
        (N, 2) starting positions, small diameters.
    rad : numpy.ndarray
        (N,) radii, small diameters.
    box : array_like
        (2,) Lx, Ly, small diameters.
    periodic : bool
        Periodic cell, or four walls at x = 0, Lx and y = 0, Ly.
    friction : float
        μ; tangential springs only when > 0.
    opts : MinimiserOptions
    """

    ref: np.ndarray
    rad: np.ndarray
    box: np.ndarray
    periodic: bool
    friction: float
    opts: MinimiserOptions

    def __post_init__(self):
        """Zero displacements, rotations and springs; the first neighbour lists."""
        n = len(self.rad)
        self.ref = np.array(self.ref, dtype=float)
        self.box = np.array(self.box, dtype=float)
        self.disp, self.arc = np.zeros((n, 2)), np.zeros(n)  # arc: r θ, cumulative rotation
        self.ref_box = self.box.copy()
        self._last = (self.disp.copy(), self.box.copy(), self.arc.copy())
        self.nl_i = self.nl_j = self.wl_i = self.wl_k = np.zeros(0, dtype=np.intp)
        self.xi, self.xi_w = np.zeros(0), np.zeros(0)  # tangential springs (length)
        self._history: dict[int, float] = {}
        self.rebuild()

    @property
    def n(self) -> int:
        """Number of grains."""
        return len(self.rad)

    @property
    def frictional(self) -> bool:
        """Whether contacts carry tangential springs (μ > 0)."""
        return self.friction > 0

    @property
    def pos(self) -> np.ndarray:
        """(N, 2) current positions, small diameters (unwrapped since the last rebuild)."""
        return self.ref * (self.box / self.ref_box) + self.disp

    # ---- neighbour lists (cKDTree with a skin; tangential history carried by key)

    def _keys(self) -> tuple[np.ndarray, np.ndarray]:
        """History keys (:func:`history_keys`) of the listed pairs and walls."""
        return history_keys(self.n, self.nl_i, self.nl_j, self.wl_i, self.wl_k)

    def set_history(self, keys: np.ndarray, springs: np.ndarray) -> None:
        """Replace the tangential spring history and load it onto the current lists.

        Parameters
        ----------
        keys : numpy.ndarray
            Pair and wall keys (:func:`history_keys`).
        springs : numpy.ndarray
            Spring lengths ξ = f_t / k_t, small diameters, one a key.
        """
        self._history = dict(zip(keys.tolist(), springs.tolist(), strict=True))
        self.load_history()

    def rebuild(self) -> None:
        """New reference positions (wrapped into the cell) and candidate lists."""
        if self.frictional and len(self.xi) + len(self.xi_w):
            self.contacts()  # advance springs to now, with the old lists
            keys = np.concatenate(self._keys())
            vals = np.concatenate((self.xi, self.xi_w))
            self._history = dict(zip(keys[vals != 0].tolist(), vals[vals != 0].tolist(),
                                     strict=True))
        pos = self.pos
        if self.periodic:
            pos -= self.box * np.floor(pos / self.box)
        self.ref, self.ref_box, self.disp = pos, self.box.copy(), np.zeros_like(pos)
        self._last = (self.disp.copy(), self.box.copy(), self.arc.copy())
        self._list_pairs(pos)
        self._list_walls(pos)
        self.load_history()

    def _list_pairs(self, pos: np.ndarray) -> None:
        """Grain pairs closer than r_i + r_j + skin, with their reference separations."""
        skin = self.opts.skin
        tree = cKDTree(pos, boxsize=self.box if self.periodic else None)
        pairs = tree.query_pairs(2 * self.rad.max() + skin, output_type="ndarray")
        i, j = pairs[:, 0], pairs[:, 1]
        d = pos[j] - pos[i]
        if self.periodic:
            d -= self.box * np.rint(d / self.box)
        near = np.einsum("ij,ij->i", d, d) < (self.rad[i] + self.rad[j] + skin) ** 2
        self.nl_i, self.nl_j, self.dref = i[near], j[near], d[near]
        self.sigma = self.rad[self.nl_i] + self.rad[self.nl_j]

    def _list_walls(self, pos: np.ndarray) -> None:
        """Grain–wall candidates with gap < r + skin, and their reference gaps."""
        if self.periodic:
            self.wl_i = self.wl_k = np.zeros(0, dtype=np.intp)
        else:
            gap = _WALL_BASE * self.box[WALL_AXIS] + _WALL_SIGN * pos[:, WALL_AXIS]
            self.wl_i, self.wl_k = np.nonzero(gap < self.rad[:, None] + self.opts.skin)
            self.gap_ref = gap[self.wl_i, self.wl_k]
        self.w_rad, self.w_axis = self.rad[self.wl_i], WALL_AXIS[self.wl_k]
        self.w_sign = _WALL_SIGN[self.wl_k]

    def load_history(self) -> None:
        """Tangential springs of the current candidates from the keyed history."""
        pk, wk = self._keys()
        get = self._history.get
        self.xi = np.array([get(k, 0.0) for k in pk.tolist()])
        self.xi_w = np.array([get(k, 0.0) for k in wk.tolist()])

    def maybe_rebuild(self) -> None:
        """Rebuild when two grains (or a grain and a wall) may have crossed the skin.

        The bound on the approach of a pair since the last rebuild: twice the largest
        displacement, plus the box strain times the listing range 2 r_max + skin.
        """
        strain = np.abs(self.box / self.ref_box - 1.0).max()
        if 2.0 * np.abs(self.disp).max() + strain * (
                2 * self.rad.max() + self.opts.skin) > REBUILD_FRACTION * self.opts.skin:
            self.rebuild()

    # ---- forces

    def contacts(self):
        """Geometry and forces of every candidate contact (zero force where apart).

        Frictional springs are advanced by the motion since the previous call.

        Returns
        -------
        pair : tuple
            n̂ (P, 2) from i to j, distance d, overlap δ = r_i + r_j − d, f_n, and f_t
            (None when frictionless); lengths in small diameters, forces in k × small
            diameter.
        wall : tuple
            overlap, gap (centre to wall), f_n and f_t (or None) of the wall candidates.
        """
        nhat, dist, ov, fn = self._pair_overlaps()
        ov_w, gap, fn_w = self._wall_overlaps()
        if not self.frictional:
            return (nhat, dist, ov, fn, None), (ov_w, gap, fn_w, None)
        ft, ft_w = self._advance_springs(nhat, ov, fn, gap, ov_w, fn_w)
        return (nhat, dist, ov, fn, ft), (ov_w, gap, fn_w, ft_w)

    def _pair_overlaps(self):
        """n̂, distance, overlap and normal force f_n = k δ⁺ of the listed pairs."""
        i, j = self.nl_i, self.nl_j
        scale = self.box / self.ref_box
        d = self.dref * scale + (self.disp[j] - self.disp[i])
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        nhat = d / dist[:, None]
        ov = self.sigma - dist
        return nhat, dist, ov, np.maximum(ov, 0.0)

    def _wall_overlaps(self):
        """Overlap r − gap, gap and normal force of the listed grain–wall candidates."""
        scale = self.box / self.ref_box
        gap = self.gap_ref * scale[self.w_axis] + self.w_sign * self.disp[self.wl_i, self.w_axis] \
            if len(self.wl_i) else np.zeros(0)
        ov_w = self.w_rad - gap
        return ov_w, gap, np.maximum(ov_w, 0.0)

    def _advance_springs(self, nhat, ov, fn, gap, ov_w, fn_w):
        """Cundall–Strack: advance ξ by the tangential slip since the last call; f_t.

        The slip of a contact is the relative tangential motion of the two contact
        points, with lever arms a_i = r_i − δ/2 (pairs) or the gap (walls); open contacts
        lose their springs, and springs past the Coulomb cone slip back onto it.
        """
        i, j = self.nl_i, self.nl_j
        kt, mu = self.opts.tangential_stiffness, self.friction
        last_disp, last_box, last_arc = self._last
        dpos = self.ref * ((self.box - last_box) / self.ref_box) + (self.disp - last_disp)
        darc = (self.arc - last_arc) / self.rad  # Δθ
        self._last = (self.disp.copy(), self.box.copy(), self.arc.copy())
        that = np.column_stack((-nhat[:, 1], nhat[:, 0]))
        ai, aj = self.rad[i] - 0.5 * ov, self.rad[j] - 0.5 * ov
        dxi = np.einsum("ij,ij->i", dpos[j] - dpos[i], that) - ai * darc[i] - aj * darc[j]
        self.xi = _coulomb(np.where(ov > 0, self.xi + dxi, 0.0), fn, kt, mu)
        dxi_w = (-np.einsum("ij,ij->i", dpos[self.wl_i], _WALL_TANGENT[self.wl_k])
                 - gap * darc[self.wl_i])
        self.xi_w = _coulomb(np.where(ov_w > 0, self.xi_w + dxi_w, 0.0), fn_w, kt, mu)
        return kt * self.xi, kt * self.xi_w

    def forces(self):
        """Net forces, torques and the diagonal of Σ.

        Returns
        -------
        net : numpy.ndarray
            (N, 2) net force on each grain, k × small diameter.
        torque : numpy.ndarray or None
            (N,) net torque (k × small diameter²); None when frictionless.
        diag : numpy.ndarray
            (Σxx, Σyy), k × small diameter².
        mean_f : float
            ⟨f_n⟩ over the closed contacts (0 when there are none).
        """
        n = self.n
        (nhat, dist, ov, fn, ft), (ov_w, gap, fn_w, ft_w) = self.contacts()
        i, j, wi, wk = self.nl_i, self.nl_j, self.wl_i, self.wl_k
        fv = nhat * fn[:, None]  # force on j (on i: minus)
        if ft is not None:
            fv -= np.column_stack((-nhat[:, 1], nhat[:, 0])) * ft[:, None]
        net = np.empty((n, 2))
        for c in (0, 1):
            net[:, c] = np.bincount(j, fv[:, c], n) - np.bincount(i, fv[:, c], n)
        wall_f = -_WALL_NORMAL[wk] * fn_w[:, None]
        torque = None
        if ft is not None:
            wall_f += _WALL_TANGENT[wk] * ft_w[:, None]
            ai, aj = self.rad[i] - 0.5 * ov, self.rad[j] - 0.5 * ov
            torque = (np.bincount(i, ai * ft, n) + np.bincount(j, aj * ft, n)
                      + np.bincount(wi, gap * ft_w, n))
        if len(wi):
            for c in (0, 1):
                net[:, c] += np.bincount(wi, wall_f[:, c], n)
        moment = fn * dist  # diagonal of Σ: normal part, and the tangential n_x n_y term
        diag = np.array([moment @ nhat[:, 0] ** 2, moment @ nhat[:, 1] ** 2])
        if ft is not None:
            shear = (ft * dist) @ (nhat[:, 0] * nhat[:, 1])
            diag += (shear, -shear)
        if len(wi):
            diag += np.bincount(self.w_axis, fn_w * gap, 2)
        count = np.count_nonzero(fn) + np.count_nonzero(fn_w)
        mean_f = (fn.sum() + fn_w.sum()) / count if count else 0.0
        return net, torque, diag, mean_f

    # ---- relaxation

    def scale_box(self, factor) -> None:
        """Affine rescaling of box and positions by ``factor`` (scalar or (2,))."""
        self.disp *= factor
        self.box = self.box * factor

    def move(self, dx, darc, deps) -> None:
        """Displace by ``dx``, roll by ``darc`` (r θ) and strain the box by exp(``deps``).

        Parameters
        ----------
        dx : numpy.ndarray or float
            (N, 2) displacements, small diameters.
        darc : numpy.ndarray or float
            (N,) rolled arc lengths r Δθ, small diameters (used when frictional).
        deps : numpy.ndarray or float
            (2,) increments of ln Lx, ln Ly.
        """
        self.disp += dx
        if self.frictional:
            self.arc += darc
        if np.any(deps):
            self.scale_box(np.exp(deps))
        self.maybe_rebuild()

    def residual(self) -> float:
        """The current max net force (and torque/r) over ⟨f_n⟩ (:func:`worst_ratio`)."""
        net, torque, _, mean_f = self.forces()
        return worst_ratio(net, torque / self.rad if torque is not None else None, mean_f)

    def pressure(self) -> float:
        """The current Γ/A = (Σxx + Σyy)/(Lx·Ly), units of k."""
        return self.forces()[2].sum() / (self.box[0] * self.box[1])

    # ---- output

    def rattlers(self, on_i, on_j, on_w) -> np.ndarray:
        """Rattler mask: grains with too few contacts with non-rattlers, iteratively.

        Parameters
        ----------
        on_i, on_j : numpy.ndarray
            Grains of the closed pair contacts.
        on_w : numpy.ndarray
            Grains of the closed wall contacts.

        Returns
        -------
        numpy.ndarray
            (N,) bool: fewer than :data:`MIN_CONTACTS_FRICTIONLESS` (or, frictional,
            :data:`MIN_CONTACTS_FRICTIONAL`) contacts with non-rattlers and walls.
        """
        need = MIN_CONTACTS_FRICTIONAL if self.frictional else MIN_CONTACTS_FRICTIONLESS
        rattler = np.zeros(self.n, dtype=bool)
        while True:
            live = ~rattler[on_i] & ~rattler[on_j]
            count = (np.bincount(on_i[live], minlength=self.n)
                     + np.bincount(on_j[live], minlength=self.n)
                     + np.bincount(on_w, minlength=self.n))
            new = rattler | (count < need)
            if (new == rattler).all():
                return rattler
            rattler = new

    def to_packing(self, strain=0.0) -> Packing:
        """The current state as a :class:`Packing`; rattlers and their contacts dropped.

        Parameters
        ----------
        strain : float
            The accumulated pure-shear strain to record.
        """
        pair, wall = self.contacts()
        on, on_w = pair[2] > 0, wall[0] > 0
        rattler = self.rattlers(self.nl_i[on], self.nl_j[on], self.wl_i[on_w])
        on &= ~rattler[self.nl_i] & ~rattler[self.nl_j]
        on_w &= ~rattler[self.wl_i]
        contacts, stress = self._contact_table(pair, wall, on, on_w)
        z = np.bincount(contacts["i"].to_numpy(), minlength=self.n)
        pos = self.pos % self.box if self.periodic else self.pos
        small = self.rad <= self.rad.min() * (1 + SIZE_CLASS_TOLERANCE)
        grains = pd.DataFrame({
            "id": np.arange(self.n), "x": pos[:, 0], "y": pos[:, 1],
            "r": self.rad, "z": z, "rattler": rattler,
            "size_class": np.where(small, "small", "large"),
        })
        return Packing(
            grains=grains, contacts=contacts, box=(float(self.box[0]), float(self.box[1])),
            periodic=self.periodic, friction=self.friction,
            pressure=float(np.trace(stress) / (self.box[0] * self.box[1])), stress=stress,
            strain=strain, residual=force_balance(grains, contacts, self.box, self.periodic),
            tangential_stiffness=self.opts.tangential_stiffness,
        )

    def _contact_table(self, pair, wall, on, on_w) -> tuple[pd.DataFrame, np.ndarray]:
        """The directed contact table of the contacts in ``on``/``on_w``, and Σ.

        Parameters
        ----------
        pair, wall : tuple
            What :meth:`contacts` returns.
        on, on_w : numpy.ndarray
            Masks of the pair and wall candidates to keep.

        Returns
        -------
        contacts : pandas.DataFrame
            Two rows a pair, one a wall contact, sorted by (i, contact_id); f_n = overlap.
        stress : numpy.ndarray
            (2, 2) Σ = −Σ r ⊗ f over the rows, k × small diameter².
        """
        (nhat, dist, ov, _, ft), (ov_w, gap, _, ft_w) = pair, wall
        i, j, nh, ov, d = self.nl_i[on], self.nl_j[on], nhat[on], ov[on], dist[on]
        ft = ft[on] if ft is not None else np.zeros(len(i))
        wi, wk, ovw, gw = self.wl_i[on_w], self.wl_k[on_w], ov_w[on_w], gap[on_w]
        ftw = ft_w[on_w] if ft_w is not None else np.zeros(len(wi))
        ai = self.rad[i] - 0.5 * ov
        point = self.pos[i] + ai[:, None] * nh
        if self.periodic:
            point %= self.box
        point_w = self.pos[wi] + gw[:, None] * _WALL_NORMAL[wk]
        beta = np.arctan2(nh[:, 1], nh[:, 0])
        beta_rows = np.concatenate((beta, np.arctan2(-nh[:, 1], -nh[:, 0]),
                                    np.arctan2(_WALL_NORMAL[wk, 1], _WALL_NORMAL[wk, 0])))
        n_pair = len(i)
        contacts = pd.DataFrame({
            "contact_id": np.concatenate((np.arange(n_pair), np.arange(n_pair),
                                          n_pair + np.arange(len(wi)))),
            "i": np.concatenate((i, j, wi)),
            "j": np.concatenate((j, i, np.full(len(wi), WALL))),
            "wall": [""] * (2 * n_pair) + [WALL_NAMES[k] for k in wk],
            "beta": beta_rows,
            "f_n": np.concatenate((ov, ov, ovw)),
            "f_t": np.concatenate((ft, ft, ftw)),
            "x": np.concatenate((point[:, 0], point[:, 0], point_w[:, 0])),
            "y": np.concatenate((point[:, 1], point[:, 1], point_w[:, 1])),
            "overlap": np.concatenate((ov, ov, ovw)),
        }).sort_values(["i", "contact_id"], kind="stable", ignore_index=True)
        # Σ = −Σ r ⊗ f per row; r = a n̂_out, f = −f_n n̂_out + f_t t̂
        arm = np.concatenate((ai, d - ai, gw))
        nvec = np.column_stack((np.cos(beta_rows), np.sin(beta_rows)))
        tvec = np.column_stack((-nvec[:, 1], nvec[:, 0]))
        f_n, f_t = np.concatenate((ov, ov, ovw)), np.concatenate((ft, ft, ftw))
        force = -f_n[:, None] * nvec + f_t[:, None] * tvec
        stress = -np.einsum("k,ka,kb->ab", arm, nvec, force)
        return contacts, stress
