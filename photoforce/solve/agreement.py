"""Two-sided agreement: a grain whose own fit its neighbours' fits contradict is not trusted.

Every grain–grain contact is fitted twice, once in each grain's own fit, and the two
must agree (reciprocity, :mod:`photoforce.tables`). Disagreement has two sources: the
model's small error in every grain (frame-wide, a few per cent on a frame the model
describes badly, ~0.1 % on one it describes well), and a fit on a wrong branch, whose
forces are off on most of its contacts. A wrong branch can fit its own pixels as well as
its neighbours fit theirs (on the model-mismatch frames of ``pipelines/bench_mismatch.py``
a rescued five-contact fit with the frame's typical misfit carried contacts 7–16 % off,
its neighbours' fits of the same contacts 2–3 % off), so only its neighbours can tell.

A contact is *contested* when the relative disagreement of its two sides,
|Δ(f_n, f_t)| / max(½(|f_i| + |f_j|), :data:`WEAK_LOAD` × the frame's median), exceeds
both the options' ``disagreement`` (5 %) and ``disagreement_spread`` (3) × the frame's
median disagreement (:class:`~photoforce.solve.options.SolveOptions`, ``[solve]`` keys).
A grain with :data:`MIN_CONTESTED` or more contested contacts is blamed (most contested
first; a blamed grain's contacts no longer count against its neighbours); a contested
contact whose two grains are not blamed stays as the network reconciles it (nothing
tells which side is wrong; its error covers the gap, :mod:`photoforce.solve.assemble`).
Blamed grains are flagged ``poor_fit,disagrees``: their contacts take their neighbours'
fits.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from photoforce.quality import two_sided
from photoforce.solve.assemble import MIN_TWO_SIDED, solved_own_fits
from photoforce.solve.calibrate import mark_poor
from photoforce.solve.options import SolveOptions
from photoforce.solve.result import GrainFit

WEAK_LOAD = 0.1  # × the median load of the contacts fitted from both sides: disagreements
# are relative to at least this (a contact near zero load has no relative error)
MIN_CONTESTED = 2  # contested contacts that blame a grain: one tells not which side is wrong


def contested_grains(sides: pd.DataFrame, floor: float, spread: float) -> list[int]:
    """Grain ids whose own fit is contradicted by their neighbours' (most contested first).

    Parameters
    ----------
    sides : pandas.DataFrame
        One row per contact fitted from both sides, as :func:`photoforce.quality.two_sided`
        returns it (``i``, ``j``, ``f_i``, ``f_j`` in N, ``disagreement``).
    floor, spread : float
        A contact is contested beyond ``floor`` and ``spread`` × the frame's median
        relative disagreement (the options' ``disagreement``, ``disagreement_spread``).

    Returns
    -------
    list of int
        The blamed grains (see the module docstring); none with fewer than
        :data:`~photoforce.solve.assemble.MIN_TWO_SIDED` contacts fitted from both sides
        (no typical disagreement to compare with).
    """
    if len(sides) < MIN_TWO_SIDED:
        return []
    load = 0.5 * (sides["f_i"].to_numpy(float) + sides["f_j"].to_numpy(float))
    gap = np.where(load > 0, sides["disagreement"].to_numpy(float) * load, 0.0)  # both 0: agree
    relative = gap / np.maximum(load, WEAK_LOAD * np.median(load))
    top = max(floor, spread * float(np.median(relative)))
    hot = np.flatnonzero(relative > top)
    pairs = sides[["i", "j"]].to_numpy()
    blamed: list[int] = []
    while True:
        votes: dict[int, list[float]] = {}
        for k in hot:
            if pairs[k, 0] in blamed or pairs[k, 1] in blamed:
                continue
            for grain in pairs[k]:
                tally = votes.setdefault(int(grain), [0, 0.0])
                tally[0] += 1
                tally[1] += relative[k]
        if not votes:
            return blamed
        grain, (count, _) = max(votes.items(), key=lambda item: tuple(item[1]))
        if count < MIN_CONTESTED:
            return blamed
        blamed.append(grain)


def flag_contested(fits: list[GrainFit], rows: list[np.ndarray], contacts: pd.DataFrame,
                   grain_ids, opts: SolveOptions) -> list[GrainFit]:
    """The fits with the solved ones that :func:`contested_grains` blames (under ``opts``'
    ``disagreement`` and ``disagreement_spread``) flagged ``poor_fit,disagrees``.

    Parameters
    ----------
    fits : list of GrainFit
        One per grain, in the order of ``grain_ids``.
    rows : list of numpy.ndarray
        Each grain's directed rows of ``contacts`` (positions).
    contacts : pandas.DataFrame
        Directed contact rows (``contact_id``, ``i``, ``j``), index 0…n−1.
    grain_ids : array_like
        The grains' ids, in the order of ``fits``.
    opts : SolveOptions
        The frame's options.
    """
    own = solved_own_fits(fits, rows, len(contacts))
    table = contacts[["contact_id", "i", "j"]].assign(f_n_fit=own[:, 0], f_t_fit=own[:, 1])
    blamed = set(contested_grains(two_sided(table), opts.disagreement,
                                  opts.disagreement_spread))
    return [mark_poor(f, "disagrees") if gid in blamed else f
            for f, gid in zip(fits, grain_ids, strict=True)]
