"""The entropic (Ginzburg–Landau) theory of stress correlations (DESIGN.md §5).

Predictions (K = K(γ), see :func:`photoforce.correlation.k_factor`, which scales as
1/γ², so K(γ ± τ) = K γ²/(γ ± τ)²)::

    isotropic:   S(q) = K⁻¹ / (1 + ξ² q²)
    pure shear:  S(q) = q⁴ / (K(γ+τ) qx⁴ + K(γ−τ) qy⁴ + 2K′ qx² qy² + K ξ² q⁶)

with x the dilated principal axis, K′ = sqrt(K(γ+τ) K(γ−τ)) by default, and the
small-q cut ratio S(qy=0)/S(qx=0) → ((γ+τ)/(γ−τ))² (≈ 1 + 4τ/γ for τ ≪ γ).

Fits use the Whittle likelihood Σ (log S_th + S/S_th) over grid points, exact for
the exponential scatter of a Gaussian field's S(q) and unbiased for frame averages.
:func:`airy_field` draws known-answer fields: a Gaussian Airy stress function ψ
on a lattice whose Γ = ∇²ψ has a chosen spectrum.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd
from scipy.optimize import minimize


def s_isotropic(q, *, k: float, xi: float):
    """Isotropic prediction K⁻¹/(1 + ξ²q²); q in 1/length, ξ in length."""
    q = np.asarray(q, dtype=float)
    return 1.0 / (k * (1.0 + (xi * q) ** 2))


def s_pure_shear(qx, qy, *, k: float, gamma: float, tau: float, xi: float,
                 k_prime: float | None = None, k_plus: float | None = None,
                 k_minus: float | None = None):
    """Pure-shear prediction at (qx, qy) in the principal frame; NaN at q = 0.

    ``k`` = K(γ); ``gamma`` = γ and ``tau`` = τ of Σ/N (same units). ``k_plus`` =
    K(γ+τ) and ``k_minus`` = K(γ−τ) default to K γ²/(γ±τ)²; ``k_prime`` to
    sqrt(K(γ+τ) K(γ−τ)).
    """
    if not 0 <= tau < gamma:
        raise ValueError(f"s_pure_shear: need 0 <= tau < gamma, got tau={tau}, gamma={gamma}")
    qx, qy = np.asarray(qx, dtype=float), np.asarray(qy, dtype=float)
    kp_ = k * (gamma / (gamma + tau)) ** 2 if k_plus is None else k_plus
    km_ = k * (gamma / (gamma - tau)) ** 2 if k_minus is None else k_minus
    kp = np.sqrt(kp_ * km_) if k_prime is None else k_prime
    q2 = qx ** 2 + qy ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return q2 ** 2 / (kp_ * qx ** 4 + km_ * qy ** 4 + 2 * kp * qx ** 2 * qy ** 2
                          + k * xi ** 2 * q2 ** 3)


def cut_ratio(gamma: float, tau: float) -> float:
    """Small-q limit of S(qy=0)/S(qx=0): ((γ+τ)/(γ−τ))²."""
    return ((gamma + tau) / (gamma - tau)) ** 2


def cut_ratio_linear(gamma: float, tau: float) -> float:
    """The linearised form 1 + 4τ/γ of :func:`cut_ratio` (valid only for τ ≪ γ)."""
    return 1.0 + 4.0 * tau / gamma


def _whittle(model: Callable[[np.ndarray], np.ndarray], s: np.ndarray, start: np.ndarray):
    """Minimise Σ (log S_th + S/S_th) over log-parameters; returns the parameters."""
    def cost(log_p):
        th = model(np.exp(log_p))
        return float(np.sum(np.log(th) + s / th))

    result = minimize(cost, np.log(start), method="Nelder-Mead",
                      options={"xatol": 1e-8, "fatol": 1e-10, "maxiter": 4000})
    if not result.success:
        raise RuntimeError(f"theory fit did not converge: {result.message}")
    return np.exp(result.x)


def _finite(*arrays):
    ok = np.logical_and.reduce([np.isfinite(a) for a in arrays])
    if ok.sum() < 3:
        raise ValueError(f"theory fit: {int(ok.sum())} finite S(q) point(s), need at least 3")
    return [a[ok] for a in arrays]


def fit_isotropic(q, s, *, k: float | None = None) -> dict:
    """Fit ξ (and K unless given) of the isotropic prediction to S at |q| (any shapes).

    Pass grid points (e.g. ``StructureFactor`` values with their |q|), not bin means.
    Returns ``{"k", "xi", "n"}`` (K in 1/(unit of Γ)², ξ in length, n points used).
    """
    q, s = _finite(np.ravel(np.asarray(q, dtype=float)), np.ravel(np.asarray(s, dtype=float)))
    k0 = 1.0 / np.mean(s[q <= np.quantile(q, 0.1)])
    half = q[np.argmin(np.abs(s * k0 - 0.5))]
    xi0 = 1.0 / max(half, np.min(q))
    if k is None:
        k_fit, xi = _whittle(lambda p: s_isotropic(q, k=p[0], xi=p[1]), s, np.array([k0, xi0]))
    else:
        k_fit, xi = k, _whittle(lambda p: s_isotropic(q, k=k, xi=p[0]), s, np.array([xi0]))[0]
    return {"k": float(k_fit), "xi": float(xi), "n": int(q.size)}


def fit_pure_shear(qx, qy, s, *, k: float, gamma: float, tau: float,
                   fit_k_prime: bool = False, fit_k_pm: bool = False) -> dict:
    """Fit ξ (and K′ with ``fit_k_prime``, K(γ±τ) with ``fit_k_pm``) to grid S.

    qx, qy are principal-frame components (x dilated). With ``fit_k_pm`` the small-q
    cut ratio follows from the whole grid as K(γ−τ)/K(γ+τ) instead of from the two
    cut lines alone. Returns ``{"xi", "k_prime", "k_plus", "k_minus", "ratio", "n"}``.
    """
    qx, qy, s = _finite(*(np.ravel(np.asarray(a, dtype=float)) for a in (qx, qy, s)))
    k_plus, k_minus = k * (gamma / (gamma + tau)) ** 2, k * (gamma / (gamma - tau)) ** 2
    names = ["xi"] + (["k_plus", "k_minus"] if fit_k_pm else []) + (
        ["k_prime"] if fit_k_prime else [])
    start = {"xi": 1.0 / np.median(np.hypot(qx, qy)), "k_plus": k_plus, "k_minus": k_minus,
             "k_prime": np.sqrt(k_plus * k_minus)}

    def model(p):
        return s_pure_shear(qx, qy, k=k, gamma=gamma, tau=tau, **dict(zip(names, p, strict=True)))

    values = dict(zip(names, _whittle(model, s, np.array([start[n] for n in names])),
                      strict=True))
    out = {**start, "k_prime": None, **values}
    if out["k_prime"] is None:
        out["k_prime"] = np.sqrt(out["k_plus"] * out["k_minus"])
    return {**{key: float(v) for key, v in out.items()},
            "ratio": float(out["k_minus"] / out["k_plus"]), "n": int(qx.size)}


def small_q_cut_ratio(cut_table: pd.DataFrame, *, q_max: float) -> dict:
    """Measured small-q limit of S(qy=0)/S(qx=0) from a :func:`~photoforce.correlation.cuts` table.

    On each cut, 1/S = a + b q² (the form of both predictions along a cut) is fitted
    to the bins with q <= q_max by least squares in relative residual, weighted by
    bin count; the ratio is a(qx=0)/a(qy=0). Returns ``{"ratio", "a_qx0", "a_qy0",
    "n_bins"}``.
    """
    a = {}
    n_bins = 0
    for name in ("qx=0", "qy=0"):
        part = cut_table[(cut_table["cut"] == name) & (cut_table["q"] <= q_max)]
        part = part[np.isfinite(part["s"]) & (part["s"] > 0)]
        if len(part) < 2:
            raise ValueError(f"small_q_cut_ratio: {len(part)} bin(s) on cut {name} with "
                             f"q <= {q_max}, need at least 2")
        w = np.sqrt(part["count"].to_numpy(dtype=float))
        s, q = part["s"].to_numpy(dtype=float), part["q"].to_numpy(dtype=float)
        design = (w * s)[:, None] * np.column_stack((np.ones_like(q), q ** 2))
        a[name] = float(np.linalg.lstsq(design, w, rcond=None)[0][0])
        n_bins += len(part)
    return {"ratio": a["qx=0"] / a["qy=0"], "a_qx0": a["qx=0"], "a_qy0": a["qy=0"],
            "n_bins": n_bins}


def airy_field(shape: tuple[int, int], *, spacing: float, spectrum: Callable, seed: int,
               mean: float = 0.0, frames: int = 1) -> pd.DataFrame:
    """Gaussian random Airy stress functions ψ on a periodic lattice; Γ = ∇²ψ (spectral).

    ``spectrum(qx, qy)`` is the target S(q) of Γ (any units², q in 1/length). The
    lattice has ``shape = (nx, ny)`` sites of ``spacing``; its box is
    (nx·spacing, ny·spacing), and S(q) of the returned Γ on that box's q grid has
    exactly this expectation. Returns a grain-like table: ``id, x, y, r``
    (r = spacing/2), ``psi``, ``gamma`` (= mean + ∇²ψ); with ``frames`` > 1, that
    many independent fields, frame-major, with a ``frame`` column (0, 1, …).
    """
    nx, ny = shape
    rng = np.random.default_rng(seed)
    qx = 2 * np.pi * np.fft.fftfreq(nx, d=spacing)
    qy = 2 * np.pi * np.fft.fftfreq(ny, d=spacing)
    qxx, qyy = np.meshgrid(qx, qy, indexing="ij")
    q2 = qxx ** 2 + qyy ** 2
    q2[0, 0] = 1.0
    amplitude = np.sqrt(np.asarray(spectrum(qxx, qyy), dtype=float))
    amplitude[0, 0] = 0.0
    psi_hat = -np.fft.fft2(rng.standard_normal((frames, nx, ny))) * amplitude / q2
    psi = np.fft.ifft2(psi_hat).real
    gamma = np.fft.ifft2(-q2 * np.fft.fft2(psi)).real
    x, y = np.meshgrid(np.arange(nx) * spacing, np.arange(ny) * spacing, indexing="ij")
    table = pd.DataFrame({"id": np.tile(np.arange(nx * ny), frames),
                          "x": np.tile(x.ravel(), frames), "y": np.tile(y.ravel(), frames),
                          "r": spacing / 2, "psi": psi.ravel(), "gamma": mean + gamma.ravel()})
    if frames > 1:
        table.insert(0, "frame", np.repeat(np.arange(frames), nx * ny))
    return table
