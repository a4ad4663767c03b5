"""Tracking grains across the frames of a folder: stable ``track_id`` per grain.

Frame-to-frame linking as in trackpy's ``link`` (nearest-neighbour assignment
within a search radius), solved exactly: the candidate links of two frames
(KD-tree, within ``max_displacement_px``) form a bipartite graph, each connected
piece of which is a small assignment problem (Hungarian, scipy's
``linear_sum_assignment``) minimising the summed squared displacement. Grains of
different ``size_class`` are never linked. A grain without a partner starts a
new track. scipy is enough here; trackpy would be one more dependency for the
same result.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


def _link_pair(prev: np.ndarray, cur: np.ndarray, prev_cls, cur_cls, reach: float):
    """Index pairs (a in prev, b in cur) of the optimal one-to-one links within reach."""
    if len(prev) == 0 or len(cur) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    links = cKDTree(prev).sparse_distance_matrix(cKDTree(cur), reach, output_type="ndarray")
    a, b, d = links["i"], links["j"], links["v"]
    same = prev_cls[a] == cur_cls[b]
    a, b, d = a[same], b[same], d[same]
    n_p = len(prev)
    graph = coo_matrix((np.ones(a.size), (a, n_p + b)), shape=(n_p + len(cur),) * 2)
    _, label = connected_components(graph, directed=False)
    out_a, out_b = [], []
    piece = label[a]
    order = np.argsort(piece, kind="stable")
    bounds = np.flatnonzero(np.diff(piece[order])) + 1
    for group in np.split(order, bounds):
        if group.size == 0:
            continue
        ua, ia = np.unique(a[group], return_inverse=True)
        ub, ib = np.unique(b[group], return_inverse=True)
        cost = np.full((ua.size, ub.size), 1e6 * reach**2)
        cost[ia, ib] = d[group] ** 2
        ra, rb = linear_sum_assignment(cost)
        real = cost[ra, rb] < 1e6 * reach**2
        out_a.append(ua[ra[real]])
        out_b.append(ub[rb[real]])
    if not out_a:
        return np.zeros(0, int), np.zeros(0, int)
    return np.concatenate(out_a), np.concatenate(out_b)


def link_frames(grain_tables: list[pd.DataFrame], *, max_displacement_px: float | None = None
                ) -> list[pd.DataFrame]:
    """Copies of the per-frame grain tables with a ``track_id`` column (int).

    A grain keeps the track_id of the grain it is linked to in the previous frame;
    unlinked grains get new ids. ``max_displacement_px`` (px) defaults to half the
    smallest median radius of a size class in the first table (neighbours' centres
    are at least a diameter apart, so half a radius is unambiguous). Positions:
    x_px, y_px.
    """
    tables = [t.copy() for t in grain_tables]
    if not tables:
        return []
    if max_displacement_px is None:
        first = tables[0]
        key = first["size_class"] if "size_class" in first else np.zeros(len(first))
        max_displacement_px = 0.5 * float(first.groupby(key)["r_px"].median().min())
    next_id = 0
    prev_pos = prev_cls = prev_ids = None
    for table in tables:
        pos = table[["x_px", "y_px"]].to_numpy(dtype=float)
        cls = (table["size_class"].astype(str).to_numpy() if "size_class" in table
               else np.zeros(len(table), dtype=str))
        ids = np.full(len(table), -1, dtype=np.int64)
        if prev_pos is not None:
            a, b = _link_pair(prev_pos, pos, prev_cls, cls, max_displacement_px)
            ids[b] = prev_ids[a]
        new = ids < 0
        ids[new] = next_id + np.arange(new.sum())
        next_id += int(new.sum())
        table["track_id"] = ids
        prev_pos, prev_cls, prev_ids = pos, cls, ids
    return tables
