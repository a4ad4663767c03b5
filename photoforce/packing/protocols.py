"""The paper's protocols: jammed packings at a target pressure, and pure shear of them.

DESIGN.md §6. Random disks at packing fraction ``initial_fraction`` are brought by
enthalpy FIRE to Γ/A = :data:`LADDER_TOP` and then down a decade at a time (coarse FIRE at
each) to the target; :func:`~photoforce.packing.minimise.relax` finishes (Newton polish
when frictionless). With Lx and Ly free, an isostatic periodic packing of N' non-rattlers
has 2N' contacts: z = 4. Frictional packings are compressed frictionless (dense), then
friction is switched on and mobilised by a load cycle.

Simulation units (see :mod:`photoforce.packing`).
"""

from __future__ import annotations

import math

import numpy as np

from photoforce.packing.engine import (
    HEX_FRACTION,
    MinimiserOptions,
    Simulation,
    history_keys,
)
from photoforce.packing.minimise import fire, relax
from photoforce.packing.result import Packing, PackingError, check_positive
from photoforce.tables import WALL, WALL_NAMES

PAPER_SIZE_RATIO = 1.4  # the paper's bidisperse packings: large/small diameter...
PAPER_LARGE_FRACTION = 0.5  # ...and half of the grains large
SMALL_RADIUS = 0.5  # the unit of length is the small diameter
LADDER_TOP = 1e-1  # compression starts here; above it overlaps rival the radii
LADDER_ROUNDOFF = 1e-9  # log10 slack: an exact decade below LADDER_TOP adds no rung
LADDER_TOLERANCE = 1e-3  # coarse FIRE on each rung: max|F|/⟨f_n⟩ ...
LADDER_PRESSURE_TOLERANCE = 1e-2  # ... and relative pressure; the final relax is exact
LOAD_CYCLE = 2.0  # frictional: load to this × the target and back, mobilising f_t
MAX_STRAIN = 0.1  # |ε| of one shear call: beyond, a pure shear is no small deformation
SHEAR_STEP = 1e-4  # ε of one quasi-static increment of shear_to_stress_ratio: μ = 0.5 at
# Γ/A = 1e-3 gains Δ(τ/γ) ≈ 0.03 per 1e-4 near τ/γ = 0.3
SHEAR_GIVE_UP = 0.05  # total ε of shear_to_stress_ratio: far past yield (τ/γ saturates
# by ε ≈ 2e-3 at μ = 0.5, Γ/A = 1e-3)


def _check_jammed_inputs(n, pressure, size_ratio, large_fraction, friction) -> float:
    """Raise PackingError for bad arguments of :func:`jammed_packing`; the pressure."""
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 2:
        raise PackingError(f"n must be an integer >= 2, got {n!r}")
    pressure = check_positive("pressure", pressure)
    if pressure > LADDER_TOP:
        raise PackingError(f"pressure must be <= {LADDER_TOP:g} (overlaps comparable to "
                           f"radii), got {pressure!r}")
    if not check_positive("size_ratio", size_ratio) >= 1:
        raise PackingError(f"size_ratio must be >= 1, got {size_ratio!r}")
    if not 0 <= large_fraction <= 1:
        raise PackingError(f"large_fraction must be in [0, 1], got {large_fraction!r}")
    if isinstance(friction, bool) or not isinstance(friction, int | float) or friction < 0:
        raise PackingError(f"friction must be a number >= 0, got {friction!r}")
    return pressure


def _random_start(n, size_ratio, large_fraction, walls, rng, opts: MinimiserOptions):
    """Radii and uniformly random positions in a square box at ``initial_fraction``.

    Returns
    -------
    pos : numpy.ndarray
        (N, 2) positions, small diameters; inside the walls when ``walls``.
    rad : numpy.ndarray
        (N,) radii: ``round(n·large_fraction)`` of them ``size_ratio``/2, the rest 1/2.
    box : numpy.ndarray
        (2,) Lx = Ly, small diameters.

    Raises
    ------
    PackingError
        A periodic cell that would be narrower, even at close packing, than twice the
        interaction range (a grain would meet its own image).
    """
    n_large = int(round(n * large_fraction))
    rad = np.full(n, SMALL_RADIUS)
    rad[rng.permutation(n)[:n_large]] = SMALL_RADIUS * size_ratio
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
    return pos, rad, box


def jammed_packing(
    n: int,
    pressure: float,
    *,
    size_ratio: float = PAPER_SIZE_RATIO,
    large_fraction: float = PAPER_LARGE_FRACTION,
    friction: float = 0.0,
    walls: bool = False,
    seed: int = 0,
    **minimiser_options,
) -> Packing:
    """A mechanically stable packing of ``n`` bidisperse disks at Γ/A = ``pressure``.

    Protocol: random positions at packing fraction ``initial_fraction`` (0.80), then
    enthalpy FIRE compresses the cell to Γ/A = 0.1 and decompresses it a decade at a
    time to ``pressure`` with isotropic stress (Lx, Ly adjust independently); Newton
    polish (frictionless). With friction μ > 0 the grains are compressed with friction
    ``compression_friction`` (default 0: a dense packing), then μ is switched on and the
    packing loaded to 2Γ/A and back, which mobilises the tangential forces. Packings
    compressed with full friction are loose: they liquefy (lose all contacts) under
    constant-area shear of ~1e-5…1e-4. Deterministic for a given seed.

    Parameters
    ----------
    n : int
        Number of grains, ≥ 2.
    pressure : float
        Target Γ/A = Tr Σ / A in units of k, in (0, 0.1].
    size_ratio : float
        Large/small diameter, ≥ 1 (the paper's 1.4; the experiment's 1.2).
    large_fraction : float
        ``round(n·large_fraction)`` grains are large (the paper's 0.5; the experiment's
        0.2).
    friction : float
        Coulomb μ ≥ 0; tangential springs only when μ > 0.
    walls : bool
        Four walls at x = 0, Lx and y = 0, Ly instead of periodic images (a biax whose
        walls move to the target stress).
    seed : int
        Seed of the random start.
    **minimiser_options
        Fields of :class:`~photoforce.packing.engine.MinimiserOptions`.

    Returns
    -------
    Packing
        In simulation units (small diameter 1, k = 1).

    Raises
    ------
    PackingError
        Bad arguments, too few grains for a periodic cell, or a relaxation that failed.
    """
    pressure = _check_jammed_inputs(n, pressure, size_ratio, large_fraction, friction)
    opts = MinimiserOptions.from_keywords(minimiser_options)
    rng = np.random.default_rng(seed)
    pos, rad, box = _random_start(n, size_ratio, large_fraction, walls, rng, opts)
    sim = Simulation(pos, rad, box, periodic=not walls,
                     friction=min(float(friction), opts.compression_friction), opts=opts)
    for step_pressure in pressure * 10.0 ** np.arange(
            math.ceil(math.log10(LADDER_TOP / pressure) - LADDER_ROUNDOFF), 0, -1):
        fire(sim, step_pressure, LADDER_TOLERANCE, LADDER_PRESSURE_TOLERANCE)
    relax(sim, target=pressure)
    if friction > sim.friction:  # friction on, then a load cycle to mobilise it
        sim.friction = float(friction)
        sim.rebuild()
        fire(sim, LOAD_CYCLE * pressure, LADDER_TOLERANCE, LADDER_PRESSURE_TOLERANCE)
        relax(sim, target=pressure)
    return sim.to_packing()


def _resume(packing: Packing, opts: MinimiserOptions) -> Simulation:
    """A :class:`Simulation` in the state of ``packing``, tangential springs included.

    Raises
    ------
    PackingError
        When the grain ids are not 0..N-1.
    """
    g = packing.grains.sort_values("id")
    if not (g["id"].to_numpy() == np.arange(len(g))).all():
        raise PackingError("packing grain ids must be 0..N-1")
    sim = Simulation(g[["x", "y"]].to_numpy(dtype=float).copy(), g["r"].to_numpy(dtype=float),
                     np.array(packing.box, dtype=float), packing.periodic, packing.friction,
                     opts)
    if sim.frictional:
        c = packing.contacts
        n = sim.n
        pair = c[(c["j"] != WALL) & (c["i"] < c["j"])]
        wall = c[c["j"] == WALL]
        keys = np.concatenate(history_keys(n, pair["i"], pair["j"], wall["i"],
                                           wall["wall"].map(WALL_NAMES.index)))
        vals = np.concatenate((pair["f_t"], wall["f_t"])) / opts.tangential_stiffness
        sim.set_history(keys, vals)
    return sim


def shear_packing(packing: Packing, strain: float, *, steps: int = 1,
                  pressure: float | None = None, **minimiser_options) -> Packing:
    """Pure shear: Lx/Ly → (1+ε)² Lx/Ly in ``steps`` affine increments, re-minimised.

    At constant area (``pressure`` None) Lx → Lx(1+ε), Ly → Ly/(1+ε) and the box is held
    fixed while relaxing, so Γ changes (dilatancy: a dense frictional packing at
    Γ/A = 1e-3 sheared by 6 % ends at ~20× its pressure). At fixed pressure the aspect ratio is
    imposed and the box scales as a whole while relaxing, to Γ/A = ``pressure``: the
    quasi-static pure shear of a biax whose walls hold the pressure. Read ``pressure``,
    ``gamma``, ``tau`` of the result. Frictional packings keep their tangential spring
    history (f_t / k_t).

    Parameters
    ----------
    packing : Packing
        The packing to shear (simulation units); not modified.
    strain : float
        ε = δL/L of the aspect ratio, |ε| < 0.1 a call (1e-5…1e-3: linear response;
        frictional packings reach their yield stress by a few 1e-3, in small steps).
    steps : int
        Equal increments, each a factor (1+ε)^(1/steps), relaxing after each: steps > 1
        is quasi-static shear.
    pressure : float, optional
        Γ/A (units of k) held while relaxing; None: constant area.
    **minimiser_options
        Fields of :class:`~photoforce.packing.engine.MinimiserOptions`;
        ``tangential_stiffness`` defaults to the packing's.

    Returns
    -------
    Packing
        The sheared packing; its ``strain`` is (1 + packing.strain)(1 + ε) − 1.

    Raises
    ------
    PackingError
        Bad arguments, or a relaxation that failed (e.g. the packing unjammed).
    """
    if isinstance(strain, bool) or not isinstance(strain, int | float) or not abs(
            strain) < MAX_STRAIN:
        raise PackingError(f"strain must be a number with |strain| < {MAX_STRAIN:g}, got "
                           f"{strain!r}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise PackingError(f"steps must be an integer >= 1, got {steps!r}")
    if pressure is not None:
        pressure = check_positive("pressure", pressure)
    minimiser_options.setdefault("tangential_stiffness", packing.tangential_stiffness)
    opts = MinimiserOptions.from_keywords(minimiser_options)
    sim = _resume(packing, opts)
    sim.forces()  # springs at the starting state
    factor = (1.0 + strain) ** (1.0 / steps)
    for _ in range(steps):
        sim.scale_box(np.array([factor, 1.0 / factor]))
        sim.maybe_rebuild()
        relax(sim, target=pressure, keep_shape=True)
    return sim.to_packing(strain=(1 + packing.strain) * (1 + strain) - 1)


def shear_to_stress_ratio(packing: Packing, ratio: float, *, step: float = SHEAR_STEP,
                          pressure: float | None = None, max_strain: float = SHEAR_GIVE_UP,
                          **minimiser_options) -> Packing:
    """Quasi-static pure shear in increments of ``step`` until τ/γ ≥ ``ratio``.

    Each increment is :func:`shear_packing` (``pressure`` None: constant area; a number:
    at that Γ/A). The first packing whose whole-packing τ/γ = (s1 − s2)/(s1 + s2) reaches
    ``ratio`` is returned: the paper's sheared states sit at τ/γ ≈ 0.3, which frictional
    packings (μ = 0.5) reach at ε ≈ 5e-4 at Γ/A = 1e-3 and keep (τ/γ ≈ 0.4 at yield);
    frictionless ones yield below it (τ/γ ≈ 0.1).

    Parameters
    ----------
    packing : Packing
        The packing to shear (simulation units); not modified.
    ratio : float
        Target τ/γ, in (0, 1).
    step : float
        ε of one increment, in (0, ``max_strain``]; τ/γ overshoots ``ratio`` by at most
        one increment's rise.
    pressure : float, optional
        Γ/A (units of k) held while relaxing; None: constant area.
    max_strain : float
        Total ε at which to give up, > 0.
    **minimiser_options
        Fields of :class:`~photoforce.packing.engine.MinimiserOptions`.

    Returns
    -------
    Packing
        The first sheared packing with τ/γ ≥ ``ratio``; its ``strain`` accumulates.

    Raises
    ------
    PackingError
        Bad arguments, a failed relaxation, or τ/γ still below ``ratio`` at
        ``max_strain`` (e.g. a frictionless packing, which yields first).
    """
    if isinstance(ratio, bool) or not isinstance(ratio, int | float) or not 0 < ratio < 1:
        raise PackingError(f"ratio must be a number in (0, 1), got {ratio!r}")
    max_strain = check_positive("max_strain", max_strain)
    if isinstance(step, bool) or not isinstance(step, int | float) or not (
            0 < step <= min(max_strain, MAX_STRAIN)):
        raise PackingError(f"step must be a number in (0, {min(max_strain, MAX_STRAIN):g}] "
                           f"(max_strain and one shear call), got {step!r}")
    sheared, strain = packing, 1.0
    while sheared.tau < ratio * sheared.gamma:
        if strain * (1 + step) - 1 > max_strain * (1 + 1e-9):
            raise PackingError(f"τ/γ reached only {sheared.tau / sheared.gamma:.3f} < {ratio:g} "
                               f"by strain {strain - 1:.3g} (max_strain {max_strain:g})")
        sheared = shear_packing(sheared, step, pressure=pressure, **minimiser_options)
        strain *= 1 + step
    return sheared
