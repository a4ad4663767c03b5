"""The entropic (Ginzburg–Landau) theory of stress correlations (DESIGN.md §5).

Predictions (K = K(γ), see :func:`photoforce.correlation.k_factor`, which scales as
1/γ², so K(γ ± τ) = K γ²/(γ ± τ)²)::

    isotropic:   S(q) = K⁻¹ / (1 + ξ² q²)
    pure shear:  S(q) = q⁴ / (K(γ+τ) qx⁴ + K(γ−τ) qy⁴ + 2K′ qx² qy² + K ξ² q⁶)

with x the dilated principal axis, K′ = sqrt(K(γ+τ) K(γ−τ)) by default, and the
small-q cut ratio S(qy=0)/S(qx=0) → ((γ+τ)/(γ−τ))² (≈ 1 + 4τ/γ for τ ≪ γ).

Fits use the Whittle likelihood ν Σ (log S_th + S/S_th) over grid points, exact for
the exponential scatter of a Gaussian field's S(q) and unbiased for frame averages;
ν is the number of independent exponential variates a grid point carries
(:meth:`photoforce.correlation.StructureFactor.modes_per_point`: ½ × the taper's
mode fraction × frames). Every fit takes a stated q range, keeps its parameters
inside bounds that the range can resolve (ξ from 0.05/q_max, where S is flat
over the range, to 100/q_min, where it is a pure power law), and returns its
uncertainties (from the Fisher information of that likelihood) and a
``status``: ``"ok"``, ``"at_bound"`` (a parameter ended within a factor 2 of a
bound: it is not measured, the message says which) or ``"failed"`` (the
minimiser did not converge).
:func:`airy_field` draws known-answer fields: a Gaussian Airy stress function ψ
on a lattice whose Γ = ∇²ψ has a chosen spectrum.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd
from scipy.optimize import minimize

from photoforce.errors import InputError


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
        raise InputError(f"s_pure_shear: need 0 <= tau < gamma, got tau={tau}, gamma={gamma}")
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


def _whittle(model: Callable[[np.ndarray], np.ndarray], s: np.ndarray, start: dict,
             bounds: dict, weight: float) -> dict:
    """Minimise ν Σ (log S_th + S/S_th) over log-parameters inside ``bounds``.

    ``start`` and ``bounds`` map names to values and (low, high); ``model`` takes
    the parameter vector in that order. Returns the parameters, their standard
    errors (inverse Fisher information ν Σ ∂log S_th ∂log S_th), the covariance of
    the log-parameters, and the status and message (see the module docstring).
    """
    names = list(start)
    lo = np.log([bounds[n][0] for n in names])
    hi = np.log([bounds[n][1] for n in names])
    x0 = np.clip(np.log([start[n] for n in names]), lo, hi)

    def cost(log_p):
        th = model(np.exp(log_p))
        return float(np.sum(np.log(th) + s / th))

    result = minimize(cost, x0, method="Nelder-Mead", bounds=list(zip(lo, hi, strict=True)),
                      options={"xatol": 1e-8, "fatol": 1e-10, "maxiter": 4000})
    p = np.exp(result.x)
    step = 1e-4
    grads = []
    for a in range(len(names)):
        up, down = result.x.copy(), result.x.copy()
        up[a] += step
        down[a] -= step
        grads.append((np.log(model(np.exp(up))) - np.log(model(np.exp(down)))) / (2 * step))
    g = np.array(grads)
    with np.errstate(invalid="ignore"):
        cov = np.linalg.pinv(weight * g @ g.T)
    err = p * np.sqrt(np.maximum(np.diag(cov), 0.0))
    hit = [f"{n} = {np.exp(v):.3g} ran into its {'lower' if v - a < b - v else 'upper'} "
           f"bound {np.exp(a if v - a < b - v else b):.3g}"
           for n, v, a, b in zip(names, result.x, lo, hi, strict=True)
           if min(v - a, b - v) < np.log(2)]  # within a factor 2: the likelihood is flat there
    if not result.success:
        status, message = "failed", f"the fit did not converge: {result.message}"
    elif hit:
        status, message = "at_bound", "; ".join(hit) + ": not measured over this q range"
    else:
        status, message = "ok", ""
    out = {n: float(v) for n, v in zip(names, p, strict=True)}
    out.update({f"{n}_err": float(e) for n, e in zip(names, err, strict=True)})
    return {**out, "cov_log": cov, "status": status, "message": message,
            "bounds": {n: [float(b) for b in bounds[n]] for n in names}}


def _in_range(q_range, q: np.ndarray, *arrays):
    """The finite points with q inside ``q_range`` = (low, high), either end None: open."""
    lo, hi = (None, None) if q_range is None else q_range
    ok = np.logical_and.reduce([np.isfinite(a) for a in (q, *arrays)])
    if lo is not None:
        ok &= q >= lo
    if hi is not None:
        ok &= q <= hi
    if ok.sum() < 3:
        raise InputError(f"theory fit: {int(ok.sum())} finite S(q) point(s) in the q range "
                         f"{q_range}, need at least 3")
    return [a[ok] for a in (q, *arrays)]


def _xi_bounds(q: np.ndarray) -> tuple[float, float]:
    """ξ the q range resolves: 0.05/q_max (S flat to 0.25 %) to 100/q_min (S a pure power)."""
    return 0.05 / float(q.max()), 1e2 / float(q.min())


def fit_isotropic(q, s, *, k: float | None = None, q_range=None,
                  modes_per_point: float = 0.5) -> dict:
    """Fit ξ (and K unless given) of the isotropic prediction to S at |q|.

    Parameters
    ----------
    q, s
        |q| (1/length) and S of grid points (any shapes; e.g. a ``StructureFactor``'s
        values with their |q|), not bin means.
    k
        K fixed (1/(unit of Γ)²); None fits it too.
    q_range
        (q_min, q_max) (1/length; either None: open): the points used.
    modes_per_point
        ν of the likelihood (:meth:`~photoforce.correlation.StructureFactor.modes_per_point`).

    Returns
    -------
    dict
        ``k``, ``xi`` (ξ in length) with ``k_err``/``xi_err`` (``k_err`` 0 when K is
        given), ``n`` (points used), ``q_range`` (the q actually spanned),
        ``bounds``, ``status`` and ``message``.
    """
    q, s = _in_range(q_range, np.ravel(np.asarray(q, dtype=float)),
                     np.ravel(np.asarray(s, dtype=float)))
    k0 = 1.0 / np.mean(s[q <= np.quantile(q, 0.1)])
    half = q[np.argmin(np.abs(s * k0 - 0.5))]
    bounds = {"xi": _xi_bounds(q), "k": (k0 * 1e-4, k0 * 1e4)}
    start = {"xi": 1.0 / max(half, np.min(q))}
    if k is None:
        start = {"k": k0, **start}
        fit = _whittle(lambda p: s_isotropic(q, k=p[0], xi=p[1]), s, start, bounds,
                       modes_per_point)
    else:
        fit = _whittle(lambda p: s_isotropic(q, k=k, xi=p[0]), s, start, bounds,
                       modes_per_point)
        fit.update(k=float(k), k_err=0.0)
    fit.pop("cov_log")
    return {**fit, "n": int(q.size), "q_range": [float(q.min()), float(q.max())]}


def fit_pure_shear(qx, qy, s, *, k: float, gamma: float, tau: float,
                   fit_k_prime: bool = False, fit_k_pm: bool = False, q_range=None,
                   modes_per_point: float = 0.5) -> dict:
    """Fit ξ (and K′ with ``fit_k_prime``, K(γ±τ) with ``fit_k_pm``) to grid S.

    qx, qy are principal-frame components (x dilated); ``q_range`` and
    ``modes_per_point`` as in :func:`fit_isotropic` (on |q|). With ``fit_k_pm`` the
    small-q cut ratio follows from the whole grid as K(γ−τ)/K(γ+τ) instead of from
    the two cut lines alone. Returns ``xi``, ``k_prime``, ``k_plus``, ``k_minus``,
    ``ratio``, each fitted one with ``<name>_err`` (and ``ratio_err`` with
    ``fit_k_pm``), ``n``, ``q_range``, ``bounds``, ``status``, ``message``.
    """
    qx, qy, s = (np.ravel(np.asarray(a, dtype=float)) for a in (qx, qy, s))
    q, qx, qy, s = _in_range(q_range, np.hypot(qx, qy), qx, qy, s)
    k_plus, k_minus = k * (gamma / (gamma + tau)) ** 2, k * (gamma / (gamma - tau)) ** 2
    names = ["xi"] + (["k_plus", "k_minus"] if fit_k_pm else []) + (
        ["k_prime"] if fit_k_prime else [])
    fixed = {"xi": 1.0 / np.median(q), "k_plus": k_plus, "k_minus": k_minus,
             "k_prime": np.sqrt(k_plus * k_minus)}
    bounds = {"xi": _xi_bounds(q), **{n: (fixed[n] * 1e-4, fixed[n] * 1e4)
                                      for n in ("k_plus", "k_minus", "k_prime")}}

    def model(p):
        return s_pure_shear(qx, qy, k=k, gamma=gamma, tau=tau, **dict(zip(names, p, strict=True)))

    fit = _whittle(model, s, {n: fixed[n] for n in names}, bounds, modes_per_point)
    cov = fit.pop("cov_log")
    out = {**fixed, "k_prime": None, **{n: fit[n] for n in names}}
    if out["k_prime"] is None:
        out["k_prime"] = np.sqrt(out["k_plus"] * out["k_minus"])
    ratio = float(out["k_minus"] / out["k_plus"])
    result = {**{key: float(v) for key, v in out.items()}, "ratio": ratio,
              **{f"{n}_err": fit[f"{n}_err"] for n in names}}
    if fit_k_pm:
        a, b = names.index("k_minus"), names.index("k_plus")
        result["ratio_err"] = ratio * float(np.sqrt(max(cov[a, a] + cov[b, b] - 2 * cov[a, b],
                                                        0.0)))
    return {**result, "n": int(q.size), "q_range": [float(q.min()), float(q.max())],
            "bounds": fit["bounds"], "status": fit["status"], "message": fit["message"]}


CUT_FORMS = ("quadratic", "flat")  # 1/S = a + b q² along a cut, or 1/S = a (ξq ≪ 1)


def _intercepts(q: np.ndarray, s: np.ndarray, weight: np.ndarray,
                form: str = "quadratic") -> np.ndarray:
    """a of 1/S = a + b q² (or, ``form="flat"``, 1/S = a) per row of ``s`` ((k, n)).

    Quadratic: least squares in relative residual, minimising Σ w² (a S + b q² S − 1)²
    (weights ``weight``) by the normal equations, one 2×2 system per row. Flat: 1/a is
    the w²-weighted mean of S, the maximum-likelihood level of Gamma-distributed bin
    means holding w² grid points each (Whittle), free of the relative residual's
    1/(1 + 1/modes) bias.
    """
    if form == "flat":
        return np.sum(weight ** 2) / (s @ weight ** 2)
    basis = np.stack([np.ones_like(q), q ** 2])  # (2, n)
    ws = weight * s  # (k, n)
    m = np.einsum("kn,in,jn->kij", ws ** 2, basis, basis)
    rhs = np.einsum("kn,in->ki", ws * weight, basis)
    return np.linalg.solve(m, rhs[..., None])[..., 0, 0]


def small_q_cut_ratio(cut_table: pd.DataFrame, *, q_max: float, resampled=None,
                      form: str = "quadratic") -> dict:
    """Measured small-q limit of S(qy=0)/S(qx=0) from a :func:`~photoforce.correlation.cuts` table.

    On each cut, 1/S = a + b q² (the form of both predictions along a cut) is fitted
    to the bins with q <= q_max by least squares in relative residual, weighted by
    bin count; the ratio is a(qx=0)/a(qy=0). ``form="flat"`` drops the b q² term
    (1/S = a, 1/a the count-weighted mean S of the cut): exact when ξ q_max ≪ 1, and
    far less noisy on a few bins of a few modes each, where the free slope lets the
    lowest, noisiest bins set the intercept. ``resampled``: (k, len(cut_table))
    other S columns of the same bins (e.g. bootstrap means over frames); their
    ratios give ``ratio_band`` (their 16th and 84th percentiles: the ratio's spread is
    skewed when a(qy=0) is noisy) and ``ratio_err`` (half that range). Returns
    ``{"ratio", "a_qx0", "a_qy0", "n_bins", "form"[, "ratio_err", "ratio_band"]}``.
    """
    if form not in CUT_FORMS:
        raise InputError(f"small_q_cut_ratio: form must be one of {', '.join(CUT_FORMS)}, "
                         f"got {form!r}")
    a, samples = {}, {}
    n_bins = 0
    for name in ("qx=0", "qy=0"):
        rows = ((cut_table["cut"] == name) & (cut_table["q"] <= q_max)
                & np.isfinite(cut_table["s"]) & (cut_table["s"] > 0)).to_numpy()
        if rows.sum() < 2:
            raise InputError(f"small_q_cut_ratio: {int(rows.sum())} bin(s) on cut {name} with "
                             f"q <= {q_max}, need at least 2")
        w = np.sqrt(cut_table["count"].to_numpy(dtype=float)[rows])
        q = cut_table["q"].to_numpy(dtype=float)[rows]
        a[name] = float(_intercepts(q, cut_table["s"].to_numpy(dtype=float)[rows][None], w,
                                    form)[0])
        if resampled is not None:
            samples[name] = _intercepts(q, np.asarray(resampled, dtype=float)[:, rows], w, form)
        n_bins += int(rows.sum())
    out = {"ratio": a["qx=0"] / a["qy=0"], "a_qx0": a["qx=0"], "a_qy0": a["qy=0"],
           "n_bins": n_bins, "form": form}
    if resampled is not None:
        lo, hi = np.nanpercentile(samples["qx=0"] / samples["qy=0"], [16, 84])
        out["ratio_err"] = float(0.5 * (hi - lo))
        out["ratio_band"] = (float(lo), float(hi))
    return out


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
