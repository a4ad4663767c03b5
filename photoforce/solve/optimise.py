"""Bounded Levenberg–Marquardt: steps projected onto each contact's friction cone.

A *problem* is any callable ``problem(p, jac=True) -> (r, J or None)`` (residual
vector and its Jacobian) with an attribute ``m``, the number of leading entries of
``p`` that are forces θ (N); the entries after them (a grain's gain and background)
are bounded only by the optional ``bound`` of :func:`levenberg_marquardt` (e.g. a
grain's gain kept positive).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DAMPING_START = 1e-3  # first λ (relative to the diagonal): close to a Gauss–Newton step
DAMPING_DOWN = 3.0  # λ ÷ this after an accepted step: trust the quadratic model more
DAMPING_UP = 4.0  # λ × this after a rejected step: leave a poor region faster than entering
DAMPING_MIN = 1e-10  # floor of λ: the damped matrix stays invertible in round-off
DAMPING_MAX = 1e10  # λ past this: the steps are negligible, the run has stalled (converged)
DIAGONAL_FLOOR = 1e-12  # floor of the damping diagonal (× its largest): flat columns damped too


@dataclass(frozen=True)
class LMResult:
    """The end of one LM run.

    Attributes
    ----------
    p : numpy.ndarray
        Parameters (forces θ in N first, then any unbounded ones).
    cost : float
        Σ r² at ``p`` (units of the residual squared).
    residual : numpy.ndarray
        Residual vector r at ``p``.
    jacobian : numpy.ndarray
        Its Jacobian ∂r/∂p.
    converged : bool
        The run ended on its tolerance (or stalled), not on its iteration limit.
    """

    p: np.ndarray
    cost: float
    residual: np.ndarray
    jacobian: np.ndarray
    converged: bool


def project_cone(theta: np.ndarray, mu: float, frictionless: bool) -> np.ndarray:
    """Euclidean projection of θ onto f_n ≥ 0, |f_t| ≤ μ f_n, contact by contact.

    Parameters
    ----------
    theta : numpy.ndarray
        (f_n,0, f_t,0, f_n,1, …) in N, or f_n only when ``frictionless``.
    mu : float
        Friction coefficient μ.
    frictionless : bool
        θ holds normal forces only (then only f_n ≥ 0 is kept).

    Returns
    -------
    numpy.ndarray
        The projected θ (N), a new array.
    """
    if frictionless:
        return np.maximum(theta, 0.0)
    n, t = theta[0::2].copy(), theta[1::2].copy()
    if (np.abs(t) <= mu * n).all():  # inside every cone already (the usual case)
        return theta.copy()
    out = (np.abs(t) > mu * n) & (mu * np.abs(t) > -n)
    s = (n[out] + mu * np.abs(t[out])) / (1.0 + mu * mu)
    n[out], t[out] = s, mu * s * np.sign(t[out])
    dead = mu * np.abs(t) <= -n
    n[dead], t[dead] = 0.0, 0.0
    theta = np.empty_like(theta)
    theta[0::2], theta[1::2] = n, t
    return theta


def levenberg_marquardt(problem, p: np.ndarray, mu: float, frictionless: bool, max_iter: int,
                        ftol: float, bound=None, trial_jacobian: bool = True) -> LMResult:
    """Minimise Σ r² from ``p`` by LM, every trial projected onto the friction cone.

    Parameters
    ----------
    problem : callable
        ``problem(p, jac=True) -> (r, J)``, with attribute ``m`` (see the module).
    p : numpy.ndarray
        Start; its first ``problem.m`` entries are projected before the first step.
    mu : float
        Friction coefficient of the cone.
    frictionless : bool
        The forces are f_n only.
    max_iter : int
        Accepted steps at most.
    ftol : float
        The run ends when the actual or the linear model's decrease of the cost is
        at most ``ftol`` × the cost.
    bound : callable, optional
        ``bound(p) -> p``: the feasible point of the entries after the forces, applied
        to every trial after the cone.
    trial_jacobian : bool
        Evaluate each trial with its Jacobian (one evaluation per step taken: cheaper
        where most trials are taken, as in the grains' pixel fits, 13 % rejected), or
        the residual alone and the Jacobian once a trial is taken (where many are
        rejected and the Jacobian is dear: the gradient map, 31 %).

    Returns
    -------
    LMResult
    """
    m = problem.m

    def project(q):
        q = q.copy()
        q[:m] = project_cone(q[:m], mu, frictionless)
        return q if bound is None else bound(q)

    p = project(p)
    r, j = problem(p)
    cost = r @ r
    lam = DAMPING_START
    for _ in range(max_iter):
        grad = j.T @ r
        hess = j.T @ j
        h_diag = hess.diagonal().copy()
        diag = np.maximum(h_diag, DIAGONAL_FLOOR * max(h_diag.max(), 1e-300))
        while True:
            damped = hess.copy()
            damped.flat[:: hess.shape[0] + 1] = h_diag + lam * diag
            try:
                step = np.linalg.solve(damped, -grad)
            except np.linalg.LinAlgError:
                step = np.zeros_like(p)
            trial = project(p + step)
            step = trial - p
            # the linear model's decrease: below the tolerance, no trial can do better
            if -(2.0 * step @ grad + step @ hess @ step) <= ftol * cost:
                return LMResult(p, cost, r, j, True)
            r_new, j_new = problem(trial, jac=trial_jacobian)
            cost_new = r_new @ r_new
            if cost_new < cost:
                lam = max(lam / DAMPING_DOWN, DAMPING_MIN)
                break
            lam *= DAMPING_UP
            if lam > DAMPING_MAX:
                return LMResult(p, cost, r, j, True)
        decrease = cost - cost_new
        p, cost = trial, cost_new
        r, j = (r_new, j_new) if trial_jacobian else problem(p)
        if decrease <= ftol * cost:
            return LMResult(p, cost, r, j, True)
    return LMResult(p, cost, r, j, False)
