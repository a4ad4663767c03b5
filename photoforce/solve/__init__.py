"""Inverse problem: contact forces from the fringe image (DESIGN.md §4).

Per grain, a bounded Levenberg–Marquardt fit of the vector of pixel residuals
(model − image) with the analytic Jacobian of :mod:`photoforce.photoelastic`; per
frame, calibration on the grains with the most fringes, then reciprocity over the
contact network by a covariance-weighted least-squares step. One concern a module:

- :mod:`~photoforce.solve.options`: :class:`SolveOptions` and the presets;
- :mod:`~photoforce.solve.model`: a grain's camera-model image and Jacobian, its
  window, fitted pixels and saturation;
- :mod:`~photoforce.solve.optimise`: bounded LM (:class:`~.optimise.LMResult`);
- :mod:`~photoforce.solve.start`: the gradient-map start, the scans and the rescue;
- :mod:`~photoforce.solve.patch`: a grain's patch, fitted pixels and binning;
- :mod:`~photoforce.solve.grain`: :func:`solve_grain`, the start, screening and rescue;
- :mod:`~photoforce.solve.result`: :class:`GrainFit`, its errors and flags;
- :mod:`~photoforce.solve.calibrate`: the frame's levels, radius offset and poor-fit
  limit;
- :mod:`~photoforce.solve.network`: balance rows and :func:`reconcile`;
- :mod:`~photoforce.solve.assemble`: the output tables;
- :mod:`~photoforce.solve.frame`: :func:`solve_frame`, the frame's passes in order.
"""

from photoforce.solve.frame import solve_frame
from photoforce.solve.grain import solve_grain
from photoforce.solve.model import GrainModel
from photoforce.solve.network import balance_matrix, reconcile
from photoforce.solve.options import SolveOptions, solve_options
from photoforce.solve.result import GrainFit

__all__ = [
    "GrainFit",
    "GrainModel",
    "SolveOptions",
    "balance_matrix",
    "reconcile",
    "solve_frame",
    "solve_grain",
    "solve_options",
]
