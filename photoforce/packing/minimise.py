"""Minimisers that bring a :class:`~photoforce.packing.engine.Simulation` to balance.

FIRE (Bitzek et al. 2006, with the FIRE 2.0 backstep of Guénolé et al. 2020) on the
positions, the rotations (frictional) and, at a target pressure, on ln Lx, ln Ly: it then
minimises the enthalpy U + (Γ*/2)·A, whose stationary points have Σxx = Σyy = Γ*A/2
(isotropic stress, Γ/A = Γ* exactly; no bisection on the packing fraction). Frictionless
packings are polished by Newton steps on the exact sparse Hessian at fixed box, to a net
force per grain of ~1e-12 ⟨f_n⟩ (round-off floor ~1e-10 at Γ/A = 1e-5). Frictional ones
are a damped MD with rotations, run until force and torque balance.

Simulation units (see :mod:`photoforce.packing`); time in sqrt(m/k), unit grain mass.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from photoforce.packing.engine import WALL_AXIS, Simulation, worst_ratio
from photoforce.packing.result import PackingError

ACCEPT_RESIDUAL = 1e-9  # frictionless: largest max|Σf|/⟨f_n⟩ accepted (round-off floor)
FIRE_PARAMETERS = (5, 0.1, 0.99, 1.1, 0.5)  # N_delay, α_start, f_α, f_inc, f_dec (Bitzek)
FIRE_DT_START = 0.1  # first FIRE time step: cautious; FIRE grows it up to dt_max downhill
FIRE_DT_MIN = 0.002  # floor of the FIRE time step after uphill moves, so it never stalls
FIRE_CHECK_EVERY = 10  # FIRE steps between convergence checks (a check is a full pass)
UNJAM_FRACTION = 1e-6  # fixed box: ⟨f_n⟩ below this fraction of its start means unjammed
NEWTON_MAX_ITER = 30  # Newton converges in a handful of steps; this bounds a stuck polish
NEWTON_BACKTRACK = (1.0, 0.5, 0.25, 0.125)  # fractions of the Newton step tried, in order
NEWTON_STALL = 0.5  # a step that does not halve the residual is a stall...
NEWTON_STALLS = 2  # ...and two in a row mean the round-off floor
HESSIAN_SHIFT = 1e-12  # diagonal shift: makes rattlers and global translations regular
POLISH_FIRE_START = 1e-5  # first FIRE tolerance before Newton: coarse, Newton does the rest
POLISH_TIGHTEN = 0.1  # each further round's FIRE tolerance, relative to the last one
POLISH_ROUNDS = 6  # FIRE + Newton rounds before giving up (FIRE down to 1e-10)
PRESSURE_SLACK = 3  # Newton at fixed box moves Γ/A: accept 3× the FIRE pressure tolerance


def fire(sim: Simulation, target: float | None, tolerance: float,
         pressure_tolerance: float | None = None, *, keep_shape: bool = False) -> float:
    """FIRE until max|F|/⟨f⟩ < tolerance (and Σ = (target·A/2)·𝟙).

    With ``target`` (Γ/A), ln Lx and ln Ly are degrees of freedom of inertia N with
    generalised forces Σxx − PA and Σyy − PA, P = target/2 (carried in FIRE's velocity
    and force vectors scaled by 1/√N, so that they weigh like a grain's): FIRE minimises
    the enthalpy U + PA and ends at an isotropic stress Σxx = Σyy, Γ/A = target. With
    ``keep_shape`` both get the mean force (Σxx + Σyy)/2 − PA: the box scales as a whole
    at a fixed Lx/Ly and ends at Γ/A = target with Σxx ≠ Σyy allowed (pure shear at fixed
    pressure). Without ``target`` the box is fixed, and a packing whose ⟨f_n⟩ falls
    below :data:`UNJAM_FRACTION` of its start is an error. One loop (~50 lines): FIRE's
    state (v, α, dt, the count of downhill steps) is shared by every line of it.

    Parameters
    ----------
    sim : Simulation
        Moved in place.
    target : float, optional
        Γ/A to reach (units of k); None: fixed box.
    tolerance : float
        Max net force (and torque/r) over ⟨f_n⟩ to stop at.
    pressure_tolerance : float, optional
        Largest relative error of Σxx and Σyy (with ``keep_shape``: of their mean)
        against PA; default the options'.
    keep_shape : bool
        With ``target``: scale Lx and Ly together (fixed aspect ratio).

    Returns
    -------
    float
        The residual max|F|/⟨f_n⟩ reached.

    Raises
    ------
    PackingError
        When the packing unjams (fixed box) or ``max_steps`` run out.
    """
    o = sim.opts
    ptol = o.pressure_tolerance if pressure_tolerance is None else pressure_tolerance
    n = sim.n
    delay, a0, f_alpha, f_inc, f_dec = FIRE_PARAMETERS
    dt, dt_min, alpha, n_pos = FIRE_DT_START, FIRE_DT_MIN, a0, 0
    mass = math.sqrt(n)
    v, w, ve, zero = np.zeros((n, 2)), np.zeros(n), np.zeros(2), np.zeros(2)
    net, torque, diag, mean_f = sim.forces()
    start_f = mean_f
    for step in range(o.max_steps):
        area = sim.box[0] * sim.box[1]
        if target is None:
            fe = zero
        else:
            fe = ((np.full(2, diag.mean()) if keep_shape else diag)
                  - 0.5 * target * area) / mass
        tq = torque / sim.rad if torque is not None else None
        if step % FIRE_CHECK_EVERY == 0:
            if target is None and not mean_f > UNJAM_FRACTION * start_f:
                raise PackingError("the packing unjammed (its contact forces fell below "
                                   "1e-6 of their start); use a smaller strain step")
            res = worst_ratio(net, tq, mean_f)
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
            # FIRE 2.0: half a step back, then stop
            sim.move(-0.5 * dt * v, -0.5 * dt * w, -0.5 * dt * ve / mass)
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
        sim.move(dt * v, dt * w, dt * ve / mass)
        net, torque, diag, mean_f = sim.forces()
    raise PackingError(
        f"FIRE did not converge in {o.max_steps} steps (residual "
        f"{worst_ratio(net, tq, mean_f):.2e}); raise max_steps"
    )


def _dof(grain: np.ndarray, axis: int) -> np.ndarray:
    """(P, 2, 2) degree-of-freedom indices 2·grain + a, varying along ``axis`` (1 or 2)."""
    a = np.arange(2).reshape((1, 2, 1) if axis == 1 else (1, 1, 2))
    return np.broadcast_to(2 * grain[:, None, None] + a, (len(grain), 2, 2))


def hessian(sim: Simulation) -> sp.csc_matrix:
    """The exact (2N, 2N) Hessian of the harmonic energy at fixed box (frictionless).

    Per closed pair: k n̂n̂ᵀ plus the geometric term (f_n/d)(n̂n̂ᵀ − 𝟙); per closed wall
    contact k along the wall's axis; :data:`HESSIAN_SHIFT` on the diagonal. Units: k.
    """
    n = sim.n
    (nhat, dist, ov, fn, _), (ov_w, _, fn_w, _) = sim.contacts()
    on, on_w = ov > 0, ov_w > 0
    i, j, nh = sim.nl_i[on], sim.nl_j[on], nhat[on]
    rattler = sim.rattlers(i, j, sim.wl_i[on_w])
    # geometric (−f/d) term only between non-rattlers: a rattler's contacts then
    # stiffen it along n̂ only, and Newton pushes it out of contact
    k = (fn[on] / dist[on] * ~(rattler[i] | rattler[j]))[:, None, None]
    block = (1.0 + k) * nh[:, :, None] * nh[:, None, :] - k * np.eye(2)
    rows = np.concatenate([_dof(u, 1) for u in (i, j, i, j)], axis=None)
    cols = np.concatenate([_dof(u, 2) for u in (i, j, j, i)], axis=None)
    vals = np.concatenate([block, block, -block, -block], axis=None)
    wdof = 2 * sim.wl_i[on_w] + WALL_AXIS[sim.wl_k[on_w]]
    rows = np.concatenate((rows, wdof, np.arange(2 * n)))
    cols = np.concatenate((cols, wdof, np.arange(2 * n)))
    vals = np.concatenate((vals, np.ones(len(wdof)), np.full(2 * n, HESSIAN_SHIFT)))
    return sp.csc_matrix((vals, (rows, cols)), shape=(2 * n, 2 * n))


def newton(sim: Simulation, tolerance: float, max_iter: int = NEWTON_MAX_ITER) -> float:
    """Newton steps on the exact Hessian at fixed box (frictionless).

    Backtracks to the largest of :data:`NEWTON_BACKTRACK` of the step that lowers the
    residual; stops at ``tolerance`` or at the round-off floor (no step lowers it, or
    :data:`NEWTON_STALLS` steps in a row fail to halve it).

    Parameters
    ----------
    sim : Simulation
        Moved in place.
    tolerance : float
        Max net force over ⟨f_n⟩ to stop at.
    max_iter : int
        Newton steps at most.

    Returns
    -------
    float
        The residual reached.
    """
    n, stalls = sim.n, 0
    res = sim.residual()
    for _ in range(max_iter):
        if res < tolerance:
            break
        hess = hessian(sim)
        step = spsolve(hess, sim.forces()[0].ravel()).reshape(n, 2)
        for frac in NEWTON_BACKTRACK:
            sim.move(frac * step, 0.0, 0.0)
            new = sim.residual()
            if new < res:
                break
            sim.move(-frac * step, 0.0, 0.0)
        else:
            break  # no step lowers the residual: round-off floor (or not a minimum)
        stalls = stalls + 1 if new > NEWTON_STALL * res else 0
        res = new
        if stalls == NEWTON_STALLS:
            break
    return res


def relax(sim: Simulation, target=None, *, keep_shape: bool = False) -> float:
    """Relax to mechanical stability (at Γ/A = ``target`` when given).

    Frictional: one FIRE run to ``friction_tolerance``. Frictionless: Newton alone at a
    fixed box when that reaches the nearest minimum (e.g. the linear response to a
    strain); else rounds of FIRE, each 10× tighter, each polished by Newton, until the
    residual and the pressure are both accepted.

    Parameters
    ----------
    sim : Simulation
        Moved in place.
    target : float, optional
        Γ/A (units of k); None: fixed box.
    keep_shape : bool
        With ``target``: the box scales at a fixed Lx/Ly (see :func:`fire`).

    Returns
    -------
    float
        The residual reached.

    Raises
    ------
    PackingError
        When the rounds run out.
    """
    o = sim.opts
    if sim.frictional:
        return fire(sim, target, o.friction_tolerance, keep_shape=keep_shape)
    if target is None and newton(sim, o.tolerance) < max(ACCEPT_RESIDUAL, o.tolerance):
        return sim.residual()  # the nearest minimum (e.g. linear response to a strain)
    fire_tol = POLISH_FIRE_START
    for _ in range(POLISH_ROUNDS):
        fire(sim, target, fire_tol, keep_shape=keep_shape)
        res = newton(sim, o.tolerance)
        if target is None or abs(
                sim.pressure() / target - 1) < PRESSURE_SLACK * o.pressure_tolerance:
            if res < max(ACCEPT_RESIDUAL, o.tolerance):
                return res
        fire_tol *= POLISH_TIGHTEN
    raise PackingError(f"relaxation stalled at residual {res:.2e}, pressure "
                       f"{sim.pressure():.4g} (target {target})")
