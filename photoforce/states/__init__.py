"""States of an experiment and their pressure correlations S(q)K(γ) (DESIGN.md §5).

A *state* is a set of frames analysed together: one S(q)K(γ), its cuts, C(r)
and theory fits. From solved-force tables, one (grains, contacts) pair a frame:

1. :func:`frame_qc` checks a frame's input and measures its grains' stress:
   rows with f_n ≤ 0, Coulomb violations |f_t| > μ f_n and grains whose net
   contact force is an outlier (|Σf| / Σ|f_n| above ``max_imbalance``) are
   counted, and excluded on request (``exclude``: any of ``"nonpositive"``,
   ``"coulomb"``, ``"imbalance"`` leaves out the grains so flagged). A frame whose total
   Γ is ≤ 0, that has too few measured grains, or whose share of flagged grains
   exceeds ``max_flagged`` is excluded, with the reason.
2. :func:`select_frames` keeps frames by number (``"1:10,15"``, inclusive);
   :func:`group_states` groups them: ``"all"``, ``"step"`` / ``"step:K"`` (each
   strain step, or K consecutive ones) or ``"gamma:N"`` (N bins of equal count
   on the frames' γ).
3. :func:`correlate_prepared` analyses a state inside the region its grains
   fill (:func:`photoforce.windows.fit_region`, or one given), with the taper
   built from that region's boundary and γ, z weighted like S. Geometry
   ``"polar"`` (the default for an annulus) computes S(q) in angular sectors,
   each in its local (radial, azimuthal) frame, removes a radial Γ profile
   first, and takes the principal frame of Σ in those local axes; ``"cartesian"``
   (biax, disk, mask) uses the image axes and the state's Σ. Grains within a
   diameter of the boundary whose net force is an outlier (their wall forces
   are unknown: net force above 0.2 of Σ|f_n|) are left out. Error bars:
   bootstrap over the state's frames and, where a bin holds enough independent
   modes, the spread over its modes. Fits:
   over a stated q range (default q_trust < q < 2/D, below the structure peak),
   with uncertainties and a status that says when a parameter ran into a bound.
4. :func:`write_results` writes every state (CSV, JSON, optional figures).

Units as the input tables (SI: m, N, N·m); D is the small grain's diameter;
angles in rad from +x towards +y (image frame, y down).

One concern a module:

- :mod:`~photoforce.states.qc`: :func:`frame_qc`, :class:`PreparedFrame`,
  :func:`prepare_frames`;
- :mod:`~photoforce.states.select`: :func:`select_frames`, :func:`group_states`
  and the frames' numbers;
- :mod:`~photoforce.states.spectra`: the analysis setup of a state's region and
  one frame's S(q) in it;
- :mod:`~photoforce.states.analysis`: :func:`correlate_prepared` (error bars,
  fits, numbers), :func:`correlate_state`, :func:`correlate_frames`;
- :mod:`~photoforce.states.files`: :func:`load_solved`, :func:`write_results`.
"""

from photoforce.states.analysis import (
    MIN_MODES,
    StateResult,
    correlate_frames,
    correlate_prepared,
    correlate_state,
)
from photoforce.states.files import load_solved, write_results
from photoforce.states.qc import QC_KINDS, PreparedFrame, frame_qc, prepare_frames
from photoforce.states.select import frame_numbers, group_states, parse_numbers, select_frames

__all__ = [
    "MIN_MODES",
    "QC_KINDS",
    "PreparedFrame",
    "StateResult",
    "correlate_frames",
    "correlate_prepared",
    "correlate_state",
    "frame_numbers",
    "frame_qc",
    "group_states",
    "load_solved",
    "parse_numbers",
    "prepare_frames",
    "select_frames",
    "write_results",
]
