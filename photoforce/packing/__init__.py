"""Simulated jammed packings of bidisperse disks: the ground truth for synthetic scenes.

DESIGN.md §6. Disks of two sizes in a periodic square cell or a box of four flat
walls, compressed to a target pressure and relaxed to mechanical stability.

Simulation units (everywhere in this package except :func:`packing_to_scene`):

- length: the small-grain diameter (small radius 0.5, large radius ``size_ratio``/2);
- force: k × (one small diameter), where k is the normal contact stiffness. A contact
  with overlap δ = r_i + r_j − d_ij > 0 carries the normal force f_n = k δ (harmonic
  repulsion, pair energy V = k δ²/2; grain–wall: δ = r − gap, the same law);
- **pressure** = Γ/A = Tr Σ / A, with Σ the whole-packing force-moment tensor
  (DESIGN §2: Σ = −Σ_i Σ_c r_ic ⊗ f_c, compression positive) and A = Lx·Ly. Γ/A is
  in units of k (a dimensionless overlap scale: ⟨δ⟩ ≈ 0.3 Γ/A for bidisperse disks).
  It is twice the 2D mechanical pressure Tr σ / 2.

Modules:

- :mod:`~photoforce.packing.result`: :class:`Packing`, :class:`PackingError`, and the
  force balance of a packing from its tables;
- :mod:`~photoforce.packing.engine`: the DEM engine — grains, neighbour lists, contact
  force laws (harmonic normal, Cundall–Strack tangential springs with history, walls),
  minimiser options and the conversion to tables;
- :mod:`~photoforce.packing.minimise`: FIRE at a target pressure or a fixed box, Newton
  polish on the exact Hessian;
- :mod:`~photoforce.packing.protocols`: the paper's protocols, :func:`jammed_packing`,
  :func:`shear_packing` (constant area or fixed pressure) and
  :func:`shear_to_stress_ratio` (quasi-static shear to a target τ/γ);
- :mod:`~photoforce.packing.scene`: :func:`packing_to_scene`, to metres, pixels, N;
- :mod:`~photoforce.packing.config`: :func:`run_simulation_config`, the TOML runner of
  ``photoforce simulate``.

Friction: Cundall–Strack tangential springs with history keyed by pair (stiffness k_t,
|f_t| ≤ μ f_n, slip by truncating the spring), integrated by the same FIRE dynamics — a
damped MD with rotations — until force and torque balance (1e-7 ⟨f_n⟩). No external DEM
engine: the registries' candidates (LAMMPS' unofficial wheels with gran/hooke/history,
Kratos' DEM application) are large binary dependencies for a few hundred lines of numpy,
and would not give the exact balance (Newton polish) or the table conventions directly.

Rattlers: grains with fewer than 3 (frictionless) or 2 (frictional) contacts with
non-rattlers, removed iteratively; their contacts are dropped from the table and
z counts only non-rattlers.
"""

from photoforce.packing.config import run_simulation_config
from photoforce.packing.protocols import jammed_packing, shear_packing, shear_to_stress_ratio
from photoforce.packing.result import Packing, PackingError
from photoforce.packing.scene import packing_to_scene

__all__ = [
    "Packing",
    "PackingError",
    "jammed_packing",
    "packing_to_scene",
    "run_simulation_config",
    "shear_packing",
    "shear_to_stress_ratio",
]
