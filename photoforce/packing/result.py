"""What a packing simulation returns: :class:`Packing`, its force balance, its errors.

Simulation units throughout (see :mod:`photoforce.packing`): length in small-grain
diameters, force in k × one small diameter, pressure Γ/A in units of k.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

DEFAULT_TANGENTIAL_STIFFNESS = 0.5  # k_t/k: a usual DEM choice, softer than the normal spring


class PackingError(ValueError):
    """Bad input to a packing simulation, or a relaxation that failed; one line."""


def check_positive(name: str, value) -> float:
    """``value`` as a float when it is a real number > 0.

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : object
        The argument; ``bool`` is refused although it is an ``int``.

    Returns
    -------
    float

    Raises
    ------
    PackingError
        When ``value`` is not a number > 0.
    """
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise PackingError(f"{name} must be a number > 0, got {value!r}")
    return float(value)


@dataclass
class Packing:
    """A relaxed packing in simulation units.

    Attributes
    ----------
    grains : pandas.DataFrame
        One row a grain: id, x, y, r (small diameters), z (contacts, walls counted),
        rattler (bool), size_class ("small"/"large").
    contacts : pandas.DataFrame
        The directed table of :mod:`photoforce.tables` (contact_id, i, j, wall, beta in
        rad, f_n and f_t in k × small diameter) plus x, y (contact point) and overlap
        (small diameters); rattlers' contacts dropped.
    box : tuple of float
        (Lx, Ly) in small diameters; grains lie in [0, Lx]×[0, Ly], walls (if any) at
        x = 0, Lx and y = 0, Ly.
    periodic : bool
        Periodic cell (True) or four walls (False).
    friction : float
        Coulomb coefficient μ (0: frictionless, no tangential forces).
    pressure : float
        Measured Γ/A = Tr Σ / (Lx·Ly), units of k.
    stress : numpy.ndarray
        (2, 2) whole-packing force-moment tensor Σ = −Σ_i Σ_c r_ic ⊗ f_c, compression
        positive, in k × small diameter².
    strain : float
        Accumulated pure-shear strain ε (Lx = L(1+ε), Ly = L/(1+ε)), dimensionless.
    residual : float
        Max over non-rattlers of |Σ f| and |Σ torque|/r, divided by ⟨f_n⟩
        (dimensionless; see :func:`force_balance`).
    tangential_stiffness : float
        k_t / k of the tangential springs (frictional packings), dimensionless.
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
    tangential_stiffness: float = DEFAULT_TANGENTIAL_STIFFNESS

    @property
    def gamma(self) -> float:
        """Γ = Tr Σ (k × small diameter²)."""
        return float(np.trace(self.stress))

    @property
    def tau(self) -> float:
        """τ = s1 − s2 of Σ = sqrt(Γ² − 4 det Σ) (k × small diameter²)."""
        return float(np.sqrt(max(self.gamma**2 - 4.0 * np.linalg.det(self.stress), 0.0)))

    @property
    def z(self) -> float:
        """Mean contact number of the non-rattlers (walls count as contacts)."""
        live = ~self.grains["rattler"].to_numpy()
        return float(self.grains["z"].to_numpy()[live].mean()) if live.any() else 0.0

    @property
    def n_rattlers(self) -> int:
        """Number of rattlers (grains that carry no force)."""
        return int(self.grains["rattler"].sum())


def force_balance(grains: pd.DataFrame, contacts: pd.DataFrame, box, periodic: bool) -> float:
    """Worst net force and torque of the non-rattlers, from the tables alone.

    Parameters
    ----------
    grains, contacts : pandas.DataFrame
        The tables of a :class:`Packing` (simulation units).
    box : tuple of float
        (Lx, Ly), small diameters; used to unwrap lever arms across periodic images.
    periodic : bool
        Whether the cell is periodic.

    Returns
    -------
    float
        max over non-rattlers of |Σ f_x|, |Σ f_y| and |Σ r×f|/r, divided by the mean
        f_n of the contact rows (dimensionless); 0 when nothing carries force.
    """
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
