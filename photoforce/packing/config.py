"""The simulation TOML runner behind ``photoforce simulate``: config in, tables out.

Simulation units in and out (see :mod:`photoforce.packing`).
"""

from __future__ import annotations

from pathlib import Path

from photoforce.config import ConfigError, TableReader, load_toml
from photoforce.io import write_csv, write_json
from photoforce.packing.engine import MinimiserOptions
from photoforce.packing.protocols import (
    MAX_STRAIN,
    PAPER_LARGE_FRACTION,
    PAPER_SIZE_RATIO,
    SHEAR_GIVE_UP,
    SHEAR_STEP,
    jammed_packing,
    shear_packing,
    shear_to_stress_ratio,
)
from photoforce.packing.result import PackingError

UNITS = "length: small diameter; force: k x small diameter; pressure: Gamma/A in k"


def _read_simulation_config(path: Path) -> tuple[dict, dict, dict]:
    """The keywords of ``jammed_packing``, the minimiser options and the shear after
    jamming: {"strain": ε} (constant area), {"ratio": τ/γ, "step": ε} (the paper's
    protocol, :func:`~photoforce.packing.protocols.shear_to_stress_ratio` at the
    jamming pressure) or {} (none).

    Raises
    ------
    ConfigError
        One line naming the file and the key: an unknown table or key, a missing
        ``[simulation]``, ``n`` or ``pressure``, or a value out of range.
    """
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
    kwargs["size_ratio"] = s.positive("size_ratio", PAPER_SIZE_RATIO)
    if kwargs["size_ratio"] < 1:
        raise s.fail("size_ratio", f"must be >= 1, got {kwargs['size_ratio']!r}")
    kwargs["large_fraction"] = s.get("large_fraction", float, PAPER_LARGE_FRACTION)
    if not 0 <= kwargs["large_fraction"] <= 1:
        raise s.fail("large_fraction", f"must be in [0, 1], got {kwargs['large_fraction']!r}")
    kwargs["friction"] = s.get("friction", float, 0.0)
    if kwargs["friction"] < 0:
        raise s.fail("friction", f"must be >= 0, got {kwargs['friction']!r}")
    kwargs["walls"] = s.get("walls", bool, False)
    kwargs["seed"] = s.get("seed", int, 0)
    strain = s.get("shear_strain", float, 0.0)
    if not abs(strain) < MAX_STRAIN:
        raise s.fail("shear_strain", f"must have |value| < {MAX_STRAIN:g}, got {strain!r}")
    ratio = s.get("shear_to_stress_ratio", float, None)
    step = s.get("shear_step", float, None)
    s.no_unknown()
    if ratio is not None and strain:
        raise s.fail("shear_to_stress_ratio", "and shear_strain are two shear protocols: "
                     "give one")
    if step is not None and ratio is None:
        raise s.fail("shear_step", "needs shear_to_stress_ratio")
    if ratio is not None and not 0 < ratio < 1:
        raise s.fail("shear_to_stress_ratio", f"must be in (0, 1), got {ratio!r}")
    if step is not None and not 0 < step <= SHEAR_GIVE_UP:
        raise s.fail("shear_step", f"must be in (0, {SHEAR_GIVE_UP:g}], got {step!r}")
    shear = ({"ratio": ratio, "step": SHEAR_STEP if step is None else step} if ratio is not None
             else {"strain": strain} if strain else {})
    m = TableReader(doc.get("minimiser", {}), "minimiser", source)
    options = {}
    for key, kind in MinimiserOptions.__annotations__.items():
        value = m.get(key, int if kind == "int" else float, None)
        if value is not None:
            options[key] = value
    m.no_unknown()
    try:
        MinimiserOptions.from_keywords(options)
    except PackingError as exc:
        raise ConfigError(f"{source}: [minimiser] {exc}") from None
    return kwargs, options, shear


def run_simulation_config(path: str | Path, out_dir: str | Path) -> list[Path]:
    """Run the simulation a TOML file describes; write its tables and summary.

    Config::

        [simulation]
        n = 120               # grains
        pressure = 1e-3       # target Γ/A, units of k (photoforce.packing)
        size_ratio = 1.4      # large/small diameter
        large_fraction = 0.5
        friction = 0.0        # μ; tangential springs only when > 0
        walls = false         # true: four walls (biax) instead of a periodic cell
        seed = 0
        shear_strain = 0.0    # optional pure shear ε after jamming (constant area), or
        shear_to_stress_ratio = 0.3  # the paper's protocol: quasi-static pure shear at the
        shear_step = 1e-4     # jamming pressure in steps of ε until τ/γ reaches the ratio

        [minimiser]           # optional; fields of photoforce.packing.engine.MinimiserOptions
        max_steps = 2000000

    Parameters
    ----------
    path : str or Path
        The TOML file.
    out_dir : str or Path
        Folder for the outputs (created).

    Returns
    -------
    list of Path
        ``grains.csv``, ``contacts.csv`` and ``packing.json`` (box, periodic, friction,
        pressure, stress, gamma, tau, z, rattlers, strain, residual, units and the
        config), each written atomically, in simulation units.

    Raises
    ------
    ConfigError
        A bad config (one line naming the file and key).
    PackingError
        A relaxation that failed.
    """
    path = Path(path)
    kwargs, options, shear = _read_simulation_config(path)
    packing = jammed_packing(**kwargs, **options)
    if "strain" in shear:
        packing = shear_packing(packing, shear["strain"], **options)
    elif "ratio" in shear:
        packing = shear_to_stress_ratio(packing, shear["ratio"], step=shear["step"],
                                        pressure=kwargs["pressure"], **options)
    out_dir = Path(out_dir)
    summary = {
        "config": str(path),
        "simulation": {**kwargs, **{f"shear_{k}": v for k, v in shear.items()}},
        "minimiser": options,
        "units": UNITS,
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
