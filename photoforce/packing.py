"""Simulated jammed packings of bidisperse disks: the ground truth for synthetic scenes.

DESIGN.md §6. Disks of two sizes in a periodic square cell or a box of four flat
walls, compressed to a target pressure and relaxed to mechanical stability.

Simulation units (everywhere in this module except :func:`packing_to_scene`):

- length: the small-grain diameter (small radius 0.5, large radius ``size_ratio``/2);
- force: k × (one small diameter), where k is the normal contact stiffness. A contact
  with overlap δ = r_i + r_j − d_ij > 0 carries the normal force f_n = k δ (harmonic
  repulsion, pair energy V = k δ²/2; grain–wall: δ = r − gap, the same law);
- **pressure** = Γ/A = Tr Σ / A, with Σ the whole-packing force-moment tensor
  (DESIGN §2: Σ = −Σ_i Σ_c r_ic ⊗ f_c, compression positive) and A = Lx·Ly. Γ/A is
  in units of k (a dimensionless overlap scale: ⟨δ⟩ ≈ 0.3 Γ/A for bidisperse disks).
  It is twice the 2D mechanical pressure Tr σ / 2.

Protocol: random positions at packing fraction 0.80, then FIRE (Bitzek et al. 2006, with
the FIRE 2.0 backstep of Guénolé et al. 2020) on the positions and on ln Lx, ln Ly:
it minimises the enthalpy U + (Γ*/2)·A, whose stationary points have Σxx = Σyy = Γ*A/2
(isotropic stress, Γ/A = Γ* exactly; no bisection on the packing fraction). The cell is
first brought to Γ/A = 0.1 and then down a decade at a time (coarse FIRE at each) to the
target. Frictionless packings are then polished by Newton steps on the exact sparse
Hessian at fixed box, to a net force per grain of
~1e-12 ⟨f_n⟩ (round-off floor ~1e-10 at Γ/A = 1e-5). With Lx and Ly free, an isostatic
periodic packing of N' non-rattlers has 2N' contacts: z = 4.

Friction: Cundall–Strack tangential springs with history keyed by pair (stiffness k_t,
|f_t| ≤ μ f_n, slip by truncating the spring), integrated by the same FIRE dynamics — a
damped MD with rotations — until force and torque balance (1e-7 ⟨f_n⟩). Frictional
packings are compressed frictionless (dense), then friction is switched on and mobilised
by a load cycle (see :func:`jammed_packing`). No external DEM engine: the registries'
candidates (LAMMPS' unofficial wheels with gran/hooke/history, Kratos' DEM application)
are large binary dependencies for a few hundred lines of numpy, and would not give the
exact balance (Newton polish) or the table conventions directly.

Rattlers: grains with fewer than 3 (frictionless) or 2 (frictional) contacts with
non-rattlers, removed iteratively; their contacts are dropped from the table and
z counts only non-rattlers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from photoforce.config import ConfigError, TableReader, load_toml
from photoforce.io import write_csv, write_json
from photoforce.photoelastic import fringe_number
from photoforce.tables import WALL, WALL_NAMES

HEX_FRACTION = math.pi / math.sqrt(12.0)  # densest disk packing
ACCEPT_RESIDUAL = 1e-9  # frictionless: largest max|Σf|/⟨f_n⟩ accepted (round-off floor)
LADDER_TOP = 1e-1  # pressures below are reached from here, one decade at a time
FIRE_PARAMETERS = (5, 0.1, 0.99, 1.1, 0.5)  # N_delay, α_start, f_α, f_inc, f_dec
_WALL_AXIS = np.array([0, 0, 1, 1])  # left, right, top (y=0), bottom (y=Ly)
_WALL_SIGN = np.array([1.0, -1.0, 1.0, -1.0])  # gap = base·L + sign·coordinate
_WALL_BASE = np.array([0.0, 1.0, 0.0, 1.0])
_WALL_NORMAL = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])  # n̂_out
_WALL_TANGENT = np.array([[0.0, -1.0], [0.0, 1.0], [1.0, 0.0], [-1.0, 0.0]])  # t̂ = ẑ × n̂_out


class PackingError(ValueError):
    """Bad input to a packing simulation, or a relaxation that failed; one line."""


@dataclass
class Packing:
    """A relaxed packing in simulation units (see the module docstring).

    grains: id, x, y, r, z (contacts), rattler (bool), size_class ("small"/"large").
    contacts: the directed table of ``photoforce.tables`` (contact_id, i, j, wall,
    beta, f_n, f_t) plus x, y (contact point) and overlap; rattlers' contacts dropped.
    box: (Lx, Ly); grains in [0, Lx]×[0, Ly]; walls (if any) at x=0, Lx and y=0, Ly.
    pressure: measured Γ/A. stress: the 2×2 whole-packing force-moment tensor Σ.
    strain: accumulated pure-shear strain ε (Lx = L(1+ε), Ly = L/(1+ε)).
    residual: max over non-rattlers of |Σ f| (and |Σ torque|/r) divided by ⟨f_n⟩.
    """

    grains: pd.DataFrame
    contacts: pd.DataFrame
    box: tuple[float, float]
    periodic: bool
    friction: float
    pressure: float
    stress: np.ndarray
    strain: float = 0.0
    residual: float = 0.0
    tangential_stiffness: float = 0.5

    @property
    def gamma(self) -> float:
        """Γ = Tr Σ (force × length)."""
        return float(np.trace(self.stress))

    @property
    def tau(self) -> float:
        """τ = s1 − s2 of Σ = sqrt(Γ² − 4 det Σ)."""
        return float(np.sqrt(max(self.gamma**2 - 4.0 * np.linalg.det(self.stress), 0.0)))

    @property
    def z(self) -> float:
        """Mean contact number of the non-rattlers (walls count as contacts)."""
        live = ~self.grains["rattler"].to_numpy()
        return float(self.grains["z"].to_numpy()[live].mean()) if live.any() else 0.0

    @property
    def n_rattlers(self) -> int:
        return int(self.grains["rattler"].sum())


# --------------------------------------------------------------------------------------
# the simulation state


@dataclass
class _Options:
    """Minimiser options (simulation units); keywords of jammed_packing/shear_packing."""

    tolerance: float = 1e-12  # target max net force per grain / ⟨f_n⟩
    pressure_tolerance: float = 1e-4  # relative |Γ/A − target| at the end of FIRE
    max_steps: int = 2_000_000  # FIRE steps in one relaxation
    skin: float = 0.3  # neighbour-list skin (small diameters)
    dt_max: float = 0.5  # FIRE time step limit (unit mass, k = 1)
    tangential_stiffness: float = 0.5  # k_t / k (frictional only)
    friction_tolerance: float = 1e-7  # frictional: max net force and torque/r over ⟨f_n⟩
    initial_fraction: float = 0.80  # packing fraction of the random start
    compression_friction: float = 0.0  # μ while compressing (frictional packings; ≤ μ)

    @classmethod
    def from_keywords(cls, keywords: dict) -> _Options:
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


@dataclass
class _Sim:
    """Positions, radii, box and contact history of one packing under relaxation.

    A position is ``ref · box/ref_box + disp``: the reference (set at each neighbour-list
    rebuild) scaled affinely with the box, plus a displacement. Pair separations are
    ``dref · scale + disp_j − disp_i`` with dref the reference separation, so that the
    final Newton steps resolve positions far below the round-off of the coordinates.
    """

    ref: np.ndarray  # (N, 2) positions at the last rebuild
    rad: np.ndarray  # (N,)
    box: np.ndarray  # (2,) Lx, Ly
    periodic: bool
    friction: float
    opts: _Options

    def __post_init__(self):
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
        return len(self.rad)

    @property
    def frictional(self) -> bool:
        return self.friction > 0

    @property
    def pos(self) -> np.ndarray:
        return self.ref * (self.box / self.ref_box) + self.disp

    # ---- neighbour lists (cKDTree with a skin; tangential history carried by key)

    def _keys(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.n
        return self.nl_i * n + self.nl_j, n * n + 4 * self.wl_i + self.wl_k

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
        if self.periodic:
            self.wl_i = self.wl_k = np.zeros(0, dtype=np.intp)
        else:
            gap = _WALL_BASE * self.box[_WALL_AXIS] + _WALL_SIGN * pos[:, _WALL_AXIS]
            self.wl_i, self.wl_k = np.nonzero(gap < self.rad[:, None] + skin)
            self.gap_ref = gap[self.wl_i, self.wl_k]
        self.w_rad, self.w_axis = self.rad[self.wl_i], _WALL_AXIS[self.wl_k]
        self.w_sign = _WALL_SIGN[self.wl_k]
        self.load_history()

    def load_history(self) -> None:
        """Tangential springs of the current candidates from the keyed history."""
        pk, wk = self._keys()
        get = self._history.get
        self.xi = np.array([get(k, 0.0) for k in pk.tolist()])
        self.xi_w = np.array([get(k, 0.0) for k in wk.tolist()])

    def maybe_rebuild(self) -> None:
        strain = np.abs(self.box / self.ref_box - 1.0).max()
        if 2.0 * np.abs(self.disp).max() + strain * (
                2 * self.rad.max() + self.opts.skin) > 0.8 * self.opts.skin:
            self.rebuild()

    # ---- forces

    def contacts(self):
        """Geometry and forces of every candidate contact (zero force where apart).

        Returns (pair: n̂ (P,2), dist, overlap, f_n, f_t) and (wall: overlap, gap, f_n, f_t).
        Frictional springs are advanced by the motion since the previous call.
        """
        i, j = self.nl_i, self.nl_j
        scale = self.box / self.ref_box
        d = self.dref * scale + (self.disp[j] - self.disp[i])
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        nhat = d / dist[:, None]
        ov = self.sigma - dist
        fn = np.maximum(ov, 0.0)
        gap = self.gap_ref * scale[self.w_axis] + self.w_sign * self.disp[self.wl_i, self.w_axis] \
            if len(self.wl_i) else np.zeros(0)
        ov_w = self.w_rad - gap
        fn_w = np.maximum(ov_w, 0.0)
        if not self.frictional:
            return (nhat, dist, ov, fn, None), (ov_w, gap, fn_w, None)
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
        return (nhat, dist, ov, fn, kt * self.xi), (ov_w, gap, fn_w, kt * self.xi_w)

    def forces(self):
        """Net force (N,2), torque (N,) or None, (Σxx, Σyy), and mean contact force ⟨f_n⟩."""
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

    def fire(self, target=None, tolerance=1e-6, pressure_tolerance=None) -> float:
        """FIRE until max|F|/⟨f⟩ < tolerance (and Σ = (target·A/2)·𝟙); returns residual.

        With ``target`` (Γ/A), ln Lx and ln Ly are degrees of freedom (mass N each) with
        generalised forces Σxx − PA and Σyy − PA, P = target/2: FIRE minimises the
        enthalpy U + PA and ends at an isotropic stress Σxx = Σyy, Γ/A = target.
        """
        o = self.opts
        ptol = o.pressure_tolerance if pressure_tolerance is None else pressure_tolerance
        n = self.n
        delay, a0, f_alpha, f_inc, f_dec = FIRE_PARAMETERS
        dt, dt_min, alpha, n_pos = 0.1, 0.002, a0, 0
        mass = math.sqrt(n)
        v, w, ve, zero = np.zeros((n, 2)), np.zeros(n), np.zeros(2), np.zeros(2)
        net, torque, diag, mean_f = self.forces()
        start_f = mean_f
        for step in range(o.max_steps):
            area = self.box[0] * self.box[1]
            fe = (diag - 0.5 * target * area) / mass if target is not None else zero
            tq = torque / self.rad if torque is not None else None
            if step % 10 == 0:
                if target is None and not mean_f > 1e-6 * start_f:
                    raise PackingError("the packing unjammed (its contact forces fell below "
                                       "1e-6 of their start); use a smaller strain step")
                res = self._residual(net, tq, mean_f)
                if res < tolerance and (target is None or np.abs(
                        fe).max() * mass < 0.5 * ptol * target * area):
                    return res
            power = np.vdot(net, v) + fe @ ve + (np.dot(tq, w) if tq is not None else 0.0)
            if power > 0:
                n_pos += 1
                if n_pos > delay:
                    dt, alpha = min(dt * f_inc, o.dt_max), alpha * f_alpha
            else:
                n_pos, alpha = 0, a0
                dt = max(dt * f_dec, dt_min)
                self._move(-0.5 * dt * v, -0.5 * dt * w, -0.5 * dt * ve / mass)
                v[:], w[:], ve[:] = 0.0, 0.0, 0.0
            v += dt * net
            ve += dt * fe
            vv, ff = np.vdot(v, v) + ve @ ve, np.vdot(net, net) + fe @ fe
            if tq is not None:
                w += dt * tq
                vv, ff = vv + np.dot(w, w), ff + np.dot(tq, tq)
            if ff > 0:
                mix = alpha * math.sqrt(vv / ff)
                v = (1 - alpha) * v + mix * net
                ve = (1 - alpha) * ve + mix * fe
                if tq is not None:
                    w = (1 - alpha) * w + mix * tq
            self._move(dt * v, dt * w, dt * ve / mass)
            net, torque, diag, mean_f = self.forces()
        raise PackingError(
            f"FIRE did not converge in {o.max_steps} steps (residual "
            f"{self._residual(net, tq, mean_f):.2e}); raise max_steps"
        )

    def _move(self, dx, darc, deps) -> None:
        self.disp += dx
        if self.frictional:
            self.arc += darc
        if np.any(deps):
            self.scale_box(np.exp(deps))
        self.maybe_rebuild()

    @staticmethod
    def _residual(net, tq, mean_f) -> float:
        if mean_f == 0:
            return 0.0 if not np.abs(net).max() else np.inf
        worst = np.abs(net).max()
        if tq is not None:
            worst = max(worst, np.abs(tq).max())
        return float(worst / mean_f)

    def residual(self) -> float:
        net, torque, _, mean_f = self.forces()
        return self._residual(net, torque / self.rad if torque is not None else None, mean_f)

    def newton(self, tolerance, max_iter=30) -> float:
        """Newton steps on the exact Hessian at fixed box (frictionless); returns residual.

        Backtracks to the largest of 1, 1/2, 1/4, 1/8 of the step that lowers the residual;
        stops at ``tolerance`` or at the round-off floor (no step, or two steps in a row,
        halve it).
        """
        n, stalls = self.n, 0
        res = self.residual()
        for _ in range(max_iter):
            if res < tolerance:
                break
            (nhat, dist, ov, fn, _), (ov_w, _, fn_w, _) = self.contacts()
            on, on_w = ov > 0, ov_w > 0
            i, j, nh = self.nl_i[on], self.nl_j[on], nhat[on]
            rattler = self.rattlers(i, j, self.wl_i[on_w])
            # geometric (−f/d) term only between non-rattlers: a rattler's contacts then
            # stiffen it along n̂ only, and Newton pushes it out of contact
            k = (fn[on] / dist[on] * ~(rattler[i] | rattler[j]))[:, None, None]
            block = (1.0 + k) * nh[:, :, None] * nh[:, None, :] - k * np.eye(2)
            rows = np.concatenate([_dof(u, 1) for u in (i, j, i, j)], axis=None)
            cols = np.concatenate([_dof(u, 2) for u in (i, j, j, i)], axis=None)
            vals = np.concatenate([block, block, -block, -block], axis=None)
            wdof = 2 * self.wl_i[on_w] + _WALL_AXIS[self.wl_k[on_w]]
            rows = np.concatenate((rows, wdof, np.arange(2 * n)))
            cols = np.concatenate((cols, wdof, np.arange(2 * n)))
            vals = np.concatenate((vals, np.ones(len(wdof)), np.full(2 * n, 1e-12)))
            hess = sp.csc_matrix((vals, (rows, cols)), shape=(2 * n, 2 * n))
            step = spsolve(hess, self.forces()[0].ravel()).reshape(n, 2)
            for frac in (1.0, 0.5, 0.25, 0.125):
                self._move(frac * step, 0.0, 0.0)
                new = self.residual()
                if new < res:
                    break
                self._move(-frac * step, 0.0, 0.0)
            else:
                break  # no step lowers the residual: round-off floor (or not a minimum)
            stalls = stalls + 1 if new > 0.5 * res else 0
            res = new
            if stalls == 2:
                break
        return res

    def relax(self, target=None) -> float:
        """Relax to mechanical stability (at Γ/A = target when given); returns residual."""
        o = self.opts
        if self.frictional:
            return self.fire(target, o.friction_tolerance)
        if target is None and self.newton(o.tolerance) < max(ACCEPT_RESIDUAL, o.tolerance):
            return self.residual()  # the nearest minimum (e.g. linear response to a strain)
        fire_tol = 1e-5
        for _ in range(6):
            self.fire(target, fire_tol)
            res = self.newton(o.tolerance)
            if target is None or abs(self.pressure() / target - 1) < 3 * o.pressure_tolerance:
                if res < max(ACCEPT_RESIDUAL, o.tolerance):
                    return res
            fire_tol *= 0.1
        raise PackingError(f"relaxation stalled at residual {res:.2e}, pressure "
                           f"{self.pressure():.4g} (target {target})")

    def pressure(self) -> float:
        return self.forces()[2].sum() / (self.box[0] * self.box[1])

    # ---- output

    def rattlers(self, on_i, on_j, on_w) -> np.ndarray:
        """Iteratively: grains with < 3 (frictionless) or < 2 (frictional) live contacts."""
        need = 2 if self.frictional else 3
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
        (nhat, dist, ov, fn, ft), (ov_w, gap, fn_w, ft_w) = self.contacts()
        on, on_w = ov > 0, ov_w > 0
        rattler = self.rattlers(self.nl_i[on], self.nl_j[on], self.wl_i[on_w])
        on &= ~rattler[self.nl_i] & ~rattler[self.nl_j]
        on_w &= ~rattler[self.wl_i]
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
        z = np.bincount(contacts["i"].to_numpy(), minlength=self.n)
        pos = self.pos % self.box if self.periodic else self.pos
        small = self.rad <= self.rad.min() * (1 + 1e-9)
        grains = pd.DataFrame({
            "id": np.arange(self.n), "x": pos[:, 0], "y": pos[:, 1],
            "r": self.rad, "z": z, "rattler": rattler,
            "size_class": np.where(small, "small", "large"),
        })
        return Packing(
            grains=grains, contacts=contacts, box=(float(self.box[0]), float(self.box[1])),
            periodic=self.periodic, friction=self.friction,
            pressure=float(np.trace(stress) / (self.box[0] * self.box[1])), stress=stress,
            strain=strain, residual=_balance(grains, contacts, self.box, self.periodic),
            tangential_stiffness=self.opts.tangential_stiffness,
        )


def _dof(grain, axis) -> np.ndarray:
    """(P, 2, 2) degree-of-freedom indices 2·grain + a, varying along ``axis`` (1 or 2)."""
    a = np.arange(2).reshape((1, 2, 1) if axis == 1 else (1, 1, 2))
    return np.broadcast_to(2 * grain[:, None, None] + a, (len(grain), 2, 2))


def _coulomb(xi, fn, kt, mu):
    """Truncate tangential springs to the Coulomb cone |k_t ξ| ≤ μ f_n (slip)."""
    cap = mu * fn / kt
    return np.clip(xi, -cap, cap)


def _balance(grains, contacts, box, periodic) -> float:
    """max over non-rattlers of |Σ f| and |Σ r×f|/r, over ⟨f_n⟩, from the tables alone."""
    live = ~grains["rattler"].to_numpy()
    if not live.any() or contacts.empty:
        return 0.0
    n = len(grains)
    i = contacts["i"].to_numpy()
    beta = contacts["beta"].to_numpy()
    f_n, f_t = contacts["f_n"].to_numpy(), contacts["f_t"].to_numpy()
    c, s = np.cos(beta), np.sin(beta)
    fx, fy = -f_n * c - f_t * s, -f_n * s + f_t * c
    arm = contacts[["x", "y"]].to_numpy() - grains[["x", "y"]].to_numpy()[i]
    if periodic:
        arm -= np.asarray(box) * np.rint(arm / np.asarray(box))
    torque = arm[:, 0] * fy - arm[:, 1] * fx
    r = grains["r"].to_numpy()
    worst = np.max(np.abs(np.concatenate((
        np.bincount(i, fx, n)[live], np.bincount(i, fy, n)[live],
        np.bincount(i, torque, n)[live] / r[live]))))
    return float(worst / f_n.mean())


# --------------------------------------------------------------------------------------
# public API


def _check_positive(name, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise PackingError(f"{name} must be a number > 0, got {value!r}")
    return float(value)


def jammed_packing(
    n: int,
    pressure: float,
    *,
    size_ratio: float = 1.4,
    large_fraction: float = 0.5,
    friction: float = 0.0,
    walls: bool = False,
    seed: int = 0,
    **minimiser_options,
) -> Packing:
    """A mechanically stable packing of ``n`` bidisperse disks at Γ/A = ``pressure``.

    ``round(n·large_fraction)`` disks have diameter ``size_ratio`` (the others 1);
    the paper's packings: size_ratio 1.4, large_fraction 0.5; the experiment's: 1.2, 0.2.
    Protocol: random positions at packing fraction ``initial_fraction`` (0.80), then
    enthalpy FIRE compresses the cell to Γ/A = 0.1 and decompresses it a decade at a
    time to ``pressure`` with isotropic stress (Lx, Ly adjust independently); Newton
    polish (frictionless). ``friction`` μ ≥ 0 (tangential springs only when μ > 0):
    the grains are compressed with friction ``compression_friction`` (default 0: a
    dense packing), then μ is switched on and the packing loaded to 2Γ/A and back, which
    mobilises the tangential forces. Packings compressed with full friction are loose:
    they liquefy (lose all contacts) under constant-area shear of ~1e-5…1e-4.
    ``walls``: four walls at x=0, Lx, y=0, Ly instead of periodic images (a biax whose
    walls move to the target stress). Pressure ≤ 0.1. Minimiser options: ``_Options``.
    Deterministic for a given seed. Units: module docstring.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 2:
        raise PackingError(f"n must be an integer >= 2, got {n!r}")
    pressure = _check_positive("pressure", pressure)
    if pressure > 0.1:
        raise PackingError(f"pressure must be <= 0.1 (overlaps comparable to radii), "
                           f"got {pressure!r}")
    if not _check_positive("size_ratio", size_ratio) >= 1:
        raise PackingError(f"size_ratio must be >= 1, got {size_ratio!r}")
    if not 0 <= large_fraction <= 1:
        raise PackingError(f"large_fraction must be in [0, 1], got {large_fraction!r}")
    if isinstance(friction, bool) or not isinstance(friction, int | float) or friction < 0:
        raise PackingError(f"friction must be a number >= 0, got {friction!r}")
    opts = _Options.from_keywords(minimiser_options)
    rng = np.random.default_rng(seed)
    n_large = int(round(n * large_fraction))
    rad = np.full(n, 0.5)
    rad[rng.permutation(n)[:n_large]] = 0.5 * size_ratio
    side = math.sqrt(np.pi * np.sum(rad**2) / opts.initial_fraction)
    box = np.array([side, side])
    cutoff = 2 * rad.max() + opts.skin
    if not walls and math.sqrt(np.pi * np.sum(rad**2) / HEX_FRACTION) < 2 * cutoff:
        raise PackingError(f"n={n} is too few grains for a periodic cell (its side must "
                           f"exceed twice the interaction range {cutoff:g}); use more grains "
                           "or walls")
    if walls:
        pos = rad[:, None] + rng.random((n, 2)) * (box - 2 * rad[:, None])
    else:
        pos = rng.random((n, 2)) * box
    sim = _Sim(pos, rad, box, periodic=not walls,
               friction=min(float(friction), opts.compression_friction), opts=opts)
    for step_pressure in pressure * 10.0 ** np.arange(
            math.ceil(math.log10(LADDER_TOP / pressure) - 1e-9), 0, -1):
        sim.fire(step_pressure, 1e-3, 1e-2)
    sim.relax(target=pressure)
    if friction > sim.friction:  # friction on, then a load cycle to mobilise it
        sim.friction = float(friction)
        sim.rebuild()
        sim.fire(2 * pressure, 1e-3, 1e-2)
        sim.relax(target=pressure)
    return sim.to_packing()


def _sim_from_packing(packing: Packing, opts: _Options) -> _Sim:
    g = packing.grains.sort_values("id")
    if not (g["id"].to_numpy() == np.arange(len(g))).all():
        raise PackingError("packing grain ids must be 0..N-1")
    sim = _Sim(g[["x", "y"]].to_numpy(dtype=float).copy(), g["r"].to_numpy(dtype=float),
               np.array(packing.box, dtype=float), packing.periodic, packing.friction, opts)
    if sim.frictional:
        c = packing.contacts
        n = sim.n
        pair = c[(c["j"] != WALL) & (c["i"] < c["j"])]
        wall = c[c["j"] == WALL]
        keys = np.concatenate((pair["i"] * n + pair["j"], n * n + 4 * wall["i"] + wall[
            "wall"].map(WALL_NAMES.index)))
        vals = np.concatenate((pair["f_t"], wall["f_t"])) / opts.tangential_stiffness
        sim._history = dict(zip(keys.tolist(), vals.tolist(), strict=True))
        sim.load_history()
    return sim


def shear_packing(packing: Packing, strain: float, *, steps: int = 1,
                  **minimiser_options) -> Packing:
    """Pure shear at constant area: Lx → Lx(1+ε), Ly → Ly/(1+ε), affine, re-minimise.

    ``strain`` ε = δL/L (the paper's range 1e-5…1e-3; |ε| < 0.1), applied in ``steps``
    equal increments (each a factor (1+ε)^(1/steps)), relaxing after each: steps > 1 is
    quasi-static shear. The box is held fixed, so Γ changes (dilatancy); read
    ``pressure``, ``gamma``, ``tau``. Frictional packings keep their tangential spring
    history (f_t / k_t). ``packing.strain`` accumulates.
    """
    if isinstance(strain, bool) or not isinstance(strain, int | float) or not abs(
            strain) < 0.1:
        raise PackingError(f"strain must be a number with |strain| < 0.1, got {strain!r}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise PackingError(f"steps must be an integer >= 1, got {steps!r}")
    minimiser_options.setdefault("tangential_stiffness", packing.tangential_stiffness)
    opts = _Options.from_keywords(minimiser_options)
    sim = _sim_from_packing(packing, opts)
    sim.forces()  # springs at the starting state
    factor = (1.0 + strain) ** (1.0 / steps)
    for _ in range(steps):
        sim.scale_box(np.array([factor, 1.0 / factor]))
        sim.maybe_rebuild()
        sim.relax(target=None)
    return sim.to_packing(strain=(1 + packing.strain) * (1 + strain) - 1)


def packing_to_scene(
    packing: Packing,
    *,
    radius_px_small: float,
    meters_per_pixel: float,
    fringe_value: float,
    mean_fringes: float = 1.0,
    margin_px: float | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """A packing as a synthetic scene: grain and contact tables in metres, pixels and N.

    One simulation length (the small diameter) becomes 2·radius_px_small pixels;
    pixel = margin_px + simulation coordinate (x = column, y = row; β unchanged).
    Forces are scaled so that the mean over directed contact rows with f_n > 0 of the
    fringe number N = 8 f_n/(π D_i f_σ) (D_i the diameter of grain i) is
    ``mean_fringes``. margin_px defaults to radius_px_small. The dict has width_px,
    height_px, meters_per_pixel, force_scale (N per simulation force unit),
    length_scale (m per simulation length), and for walled packings walls_px
    {left, right, top, bottom} (the walls' inner faces).
    """
    radius_px_small = _check_positive("radius_px_small", radius_px_small)
    meters_per_pixel = _check_positive("meters_per_pixel", meters_per_pixel)
    fringe_value = _check_positive("fringe_value", fringe_value)
    mean_fringes = _check_positive("mean_fringes", mean_fringes)
    margin = radius_px_small if margin_px is None else float(margin_px)
    if margin < 0:
        raise PackingError(f"margin_px must be >= 0, got {margin_px!r}")
    px = 2.0 * radius_px_small  # pixels per simulation length
    length = px * meters_per_pixel
    g = packing.grains.copy()
    c = packing.contacts.copy()
    for table, cols in ((g, ("x", "y", "r")), (c, ("x", "y"))):
        for col in cols:
            offset = margin if col in ("x", "y") else 0.0
            table[f"{col}_px"] = offset + table[col] * px
            table[col] = table[f"{col}_px"] * meters_per_pixel
    c["overlap"] *= length
    diameter = 2.0 * g.set_index("id").loc[c["i"], "r"].to_numpy()
    loaded = c["f_n"].to_numpy() > 0
    unit = fringe_number(c["f_n"].to_numpy()[loaded], diameter[loaded], fringe_value).mean()
    force_scale = mean_fringes / unit if loaded.any() else 0.0
    c["f_n"] *= force_scale
    c["f_t"] *= force_scale
    meta = {
        "width_px": int(math.ceil(packing.box[0] * px + 2 * margin)),
        "height_px": int(math.ceil(packing.box[1] * px + 2 * margin)),
        "meters_per_pixel": meters_per_pixel,
        "force_scale": force_scale,
        "length_scale": length,
    }
    if not packing.periodic:
        meta["walls_px"] = {"left": margin, "right": margin + packing.box[0] * px,
                            "top": margin, "bottom": margin + packing.box[1] * px}
    return g, c, meta


# --------------------------------------------------------------------------------------
# config files


def _read_simulation_config(path: Path) -> tuple[dict, dict, float]:
    doc = load_toml(path)
    source = str(path)
    unknown = sorted(set(doc) - {"simulation", "minimiser"})
    if unknown:
        raise ConfigError(f"{source}: [{unknown[0]}] is not a known table")
    if "simulation" not in doc:
        raise ConfigError(f"{source}: [simulation] is missing")
    s = TableReader(doc["simulation"], "simulation", source)
    n = s.get("n", int)
    if n < 2:
        raise s.fail("n", f"must be an integer >= 2, got {n!r}")
    kwargs = {"n": n, "pressure": s.positive("pressure")}
    kwargs["size_ratio"] = s.positive("size_ratio", 1.4)
    if kwargs["size_ratio"] < 1:
        raise s.fail("size_ratio", f"must be >= 1, got {kwargs['size_ratio']!r}")
    kwargs["large_fraction"] = s.get("large_fraction", float, 0.5)
    if not 0 <= kwargs["large_fraction"] <= 1:
        raise s.fail("large_fraction", f"must be in [0, 1], got {kwargs['large_fraction']!r}")
    kwargs["friction"] = s.get("friction", float, 0.0)
    if kwargs["friction"] < 0:
        raise s.fail("friction", f"must be >= 0, got {kwargs['friction']!r}")
    kwargs["walls"] = s.get("walls", bool, False)
    kwargs["seed"] = s.get("seed", int, 0)
    strain = s.get("shear_strain", float, 0.0)
    if not abs(strain) < 0.1:
        raise s.fail("shear_strain", f"must have |value| < 0.1, got {strain!r}")
    s.no_unknown()
    m = TableReader(doc.get("minimiser", {}), "minimiser", source)
    options = {}
    for key, kind in _Options.__annotations__.items():
        value = m.get(key, int if kind == "int" else float, None)
        if value is not None:
            options[key] = value
    m.no_unknown()
    try:
        _Options.from_keywords(options)
    except PackingError as exc:
        raise ConfigError(f"{source}: [minimiser] {exc}") from None
    return kwargs, options, strain


def run_simulation_config(path: str | Path, out_dir: str | Path) -> list[Path]:
    """Run the simulation a TOML file describes; write its tables and summary.

    Config::

        [simulation]
        n = 120               # grains
        pressure = 1e-3       # target Γ/A, units of k (module docstring)
        size_ratio = 1.4      # large/small diameter
        large_fraction = 0.5
        friction = 0.0        # μ; tangential springs only when > 0
        walls = false         # true: four walls (biax) instead of a periodic cell
        seed = 0
        shear_strain = 0.0    # optional pure shear ε after jamming

        [minimiser]           # optional; keys of photoforce.packing._Options
        max_steps = 2000000

    Writes ``grains.csv``, ``contacts.csv`` and ``packing.json`` (box, periodic,
    friction, pressure, stress, gamma, tau, z, rattlers, strain, residual, units and
    the config) into ``out_dir``, each atomically; returns their paths.
    """
    path = Path(path)
    kwargs, options, strain = _read_simulation_config(path)
    packing = jammed_packing(**kwargs, **options)
    if strain:
        packing = shear_packing(packing, strain, **options)
    out_dir = Path(out_dir)
    summary = {
        "config": str(path),
        "simulation": {**kwargs, "shear_strain": strain},
        "minimiser": options,
        "units": "length: small diameter; force: k x small diameter; pressure: Gamma/A in k",
        "box": list(packing.box),
        "periodic": packing.periodic,
        "friction": packing.friction,
        "pressure": packing.pressure,
        "stress": packing.stress,
        "gamma": packing.gamma,
        "tau": packing.tau,
        "z": packing.z,
        "n_rattlers": packing.n_rattlers,
        "strain": packing.strain,
        "residual": packing.residual,
        "tangential_stiffness": packing.tangential_stiffness,
    }
    return [
        write_csv(out_dir / "grains.csv", packing.grains),
        write_csv(out_dir / "contacts.csv", packing.contacts),
        write_json(out_dir / "packing.json", summary),
    ]
